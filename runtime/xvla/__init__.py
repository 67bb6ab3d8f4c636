"""X-VLA (LeRobot's `xvla`), natively: config, model, checkpoint, preprocess, caches, runner, and the family's
declaration (`family.py`). The names below import on first use, so importing the package loads no torch.

    from runtime.xvla import XVLA, load_bart_tokenizer, tokenize_prompts
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "XVLA": "model", "Context": "model", "capture_xffn": "model", "XVLAConfig": "config", "xvla_config": "config",
    "XVLA_CONFIGS": "config", "export_xvla_checkpoint": "checkpoint", "load_xvla_checkpoint": "checkpoint",
    "load_bart_tokenizer": "preprocess", "tokenize_prompts": "preprocess", "image_input": "preprocess",
    "proprio_input": "preprocess", "CachedXVLA": "caches", "FAMILY": "family",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
