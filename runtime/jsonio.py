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


def write_json_atomic(path: Path, obj, indent: int = 2) -> Path:
    """Write JSON beside `path` and rename it into place: readers see the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=indent, default=json_default))
    tmp.replace(path)
    return path
