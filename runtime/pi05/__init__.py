"""π0.5 (LeRobot's `pi05`, openpi's π0.5), natively: config, model, checkpoint, preprocess, caches, runner, and the
family's declaration (`family.py`). The names below import on first use, so importing the package loads no torch.

    from runtime.pi05 import Pi05, export_checkpoint, capture_ffn
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Pi05": "model", "capture_ffn": "model", "Pi05Config": "config", "from_name": "config", "CONFIGS": "config",
    "export_checkpoint": "checkpoint", "load_pi05": "checkpoint", "CachedPi05": "caches",
    "prepare_inputs": "preprocess", "FAMILY": "family",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
