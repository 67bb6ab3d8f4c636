"""JSON for rMuscle's files and replies: numpy values converted in one place, files written atomically.
(Standard library and numpy only: the CLI imports it for --json.)"""

from __future__ import annotations

import json
from pathlib import Path


def json_default(o):
    """`json.dumps(..., default=json_default)`: numpy scalars and arrays as Python values."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def plain(obj):
    """`obj` with numpy values (and tuple keys' containers) made plain Python, for JSON schemas."""
    return json.loads(json.dumps(obj, default=json_default))


def check_writable(path, what: str = "output", directory: bool = False, replaced_whole: bool = False) -> Path:
    """Before any compute: `path` (a file, or a directory with `directory`) can be written → the path.
    Makes the missing parent directories; refuses an empty path, or a place that cannot be written.
    `replaced_whole`: `path` is written beside itself and swapped in (a pack), so a directory there is no error."""
    import os
    import tempfile

    from runtime.errors import BadInputError

    if not str(path).strip():
        raise BadInputError(f"the {what} path is empty; give one")
    path = Path(path)
    place = path if directory else path.parent
    try:
        place.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=place, prefix=".rmuscle-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise BadInputError(f"cannot write the {what} {path} ({exc.strerror or type(exc).__name__}); "
                            "choose a writable place") from None
    if not directory and not replaced_whole and path.is_dir():
        raise BadInputError(f"the {what} {path} is a directory; give a file path")
    return path


def write_json_atomic(path: Path, obj, indent: int = 2) -> Path:
    """Write JSON beside `path` and rename it into place: readers see the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=indent, default=json_default))
    tmp.replace(path)
    return path
