"""What a `--model` names, checked from its files alone: no torch, no transformers, so a command given a
model that cannot load is refused before the seconds those imports take.

`"embedded"`, `"embedded-xvla"`, `"embedded-metaworld"` and `"embedded-groot"` are the policies shipped in the
package; anything else is a LeRobot checkpoint directory (`config.json` + `model.safetensors`, as `save_pretrained`
writes it) of type `pi05` or `xvla`, or an Isaac-GR00T N1.6 one (`model_type` `Gr00tN1d6`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from runtime.errors import BadInputError, CheckpointError

EMBEDDED = "embedded"
EMBEDDED_XVLA = "embedded-xvla"  # the embedded X-VLA (runtime/assets/embedded_xvla)
EMBEDDED_METAWORLD = "embedded-metaworld"  # the π0.5 trained on Meta-World's MT10 (runtime/assets/embedded_metaworld)
EMBEDDED_GROOT = "embedded-groot"  # the embedded GR00T N1.6 (runtime/assets/embedded_groot)
EMBEDDED_NAMES = (EMBEDDED, EMBEDDED_XVLA, EMBEDDED_METAWORLD, EMBEDDED_GROOT)
EMBEDDED_CAMERAS = ("cam_high", "cam_wrist")  # the workstation's cameras the embedded models see
CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"


def location(source: str | Path) -> str:
    """A model or tokenizer as a later command finds it from any directory: an embedded name, or an absolute path."""
    return str(source) if str(source) in EMBEDDED_NAMES else str(Path(source).resolve())


def read_config(path: Path) -> dict[str, Any]:
    """A LeRobot checkpoint directory's `config.json`, of any policy type."""
    f = Path(path) / CONFIG_FILE
    if not f.is_file():
        raise CheckpointError(f"{f} is missing: a LeRobot checkpoint directory holds {CONFIG_FILE} and "
                              f"{WEIGHTS_FILE} (LeRobot's save_pretrained writes both; `rmuscle new-checkpoint` makes a small one)")
    try:
        conf = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{f} is not valid JSON ({exc}); re-export the checkpoint") from exc
    if not isinstance(conf, dict):
        raise CheckpointError(f"{f} holds a {type(conf).__name__}, not a JSON object; re-export the checkpoint")
    return conf


def check_model(source: str | Path, config: str | None = None, tokenizer: str | Path | None = None,
                lerobot_version: str | None = None):
    """The family (runtime.family.Family) of the model `--model` names, or a one-line refusal naming the fix (a
    checkpoint whose files disagree on the LeRobot that wrote it included: runtime/lerobot_format.py)."""
    from runtime.family import family_of_config, family_of_embedded
    from runtime.lerobot_format import check_override

    check_override(lerobot_version)
    embedded = family_of_embedded(str(source))
    if embedded is not None:
        if config is not None or tokenizer is not None or lerobot_version is not None:
            raise BadInputError("the embedded policy brings its own config, tokenizer and format; drop "
                                "--config/--tokenizer/--lerobot-version or pass --model CHECKPOINT_DIR")
        return embedded
    path = Path(source)
    if not path.is_dir():
        raise CheckpointError(f"--model {path}: no such checkpoint directory; pass a LeRobot pi05 or xvla checkpoint "
                              f"directory, an Isaac-GR00T N1.6 one, or --model {EMBEDDED}")
    conf = read_config(path)
    family = family_of_config(conf, path / CONFIG_FILE)
    if not any((path / f).is_file() for f in family.weights_files):
        raise CheckpointError(f"{path / family.weights_files[0]} is missing: the checkpoint's weights go beside its "
                              f"{CONFIG_FILE} (LeRobot's save_pretrained writes both)")
    if tokenizer is not None and not Path(tokenizer).exists():
        raise BadInputError(f"--tokenizer {tokenizer}: no such file")
    family.check_files(path, conf, config, lerobot_version)
    return family


def checkpoint_features(conf: dict, state_default: int, action_default: int) -> tuple[tuple[str, ...], int, int]:
    """A LeRobot config.json's cameras (its VISUAL inputs, in order), state and action sizes (the defaults
    where it names none)."""
    inputs = conf.get("input_features", {})
    cams = tuple(k.removeprefix("observation.images.") for k, f in inputs.items() if f.get("type") == "VISUAL")
    state_dim = (inputs.get("observation.state") or {}).get("shape", [state_default])[0]
    action_dim = (conf.get("output_features", {}).get("action") or {}).get("shape", [action_default])[0]
    return cams, int(state_dim), int(action_dim)
