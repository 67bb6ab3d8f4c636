"""GR00T N1.6 weights in Isaac-GR00T's layout (`Gr00tN1d6`'s state dict): strict loading, naming what does not fit.

Isaac-GR00T wraps Eagle as `backbone.model` (vision tower `vision_model.vision_model`, connector `mlp1`, language
model `language_model.model`, whose `lm_head` GR00T never runs) and keeps the head as `action_head`.
"""

from __future__ import annotations

import torch

from runtime.checkpoint import key_problems
from runtime.errors import CheckpointError
from runtime.groot.model import GrootN16

# Isaac-GR00T prefix → ours; first match wins
_PREFIXES = (("backbone.model.vision_model.vision_model.", "backbone.vision_model."),
             ("backbone.model.mlp1.", "backbone.mlp1."),
             ("backbone.model.language_model.model.", "backbone.language_model."),
             ("action_head.", "action_head."))
_UNUSED = ("backbone.model.language_model.lm_head.weight",)  # text generation's; GR00T reads hidden states


def our_keys(theirs: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """An Isaac-GR00T state dict under our names → (mapped, keys of no part of ours)."""
    out, unknown = {}, []
    for key, value in theirs.items():
        if key in _UNUSED:
            continue
        for theirs_prefix, ours in _PREFIXES:
            if key.startswith(theirs_prefix):
                out[ours + key[len(theirs_prefix):]] = value
                break
        else:
            unknown.append(key)
    return out, unknown


def isaac_keys(model: GrootN16) -> dict[str, torch.Tensor]:
    """Our state dict under Isaac-GR00T's names (`our_keys`' inverse, without the unused lm_head)."""
    out = {}
    for key, value in model.state_dict().items():
        for theirs_prefix, ours in _PREFIXES:
            if key.startswith(ours):
                out[theirs_prefix + key[len(ours):]] = value
                break
    return out


def load_isaac_state_dict(model: GrootN16, theirs: dict[str, torch.Tensor], source: str = "the checkpoint") -> GrootN16:
    """Load an Isaac-GR00T `Gr00tN1d6` state dict strictly: any missing, unknown or misshapen key is refused, named."""
    mapped, unknown = our_keys(theirs)
    ours = model.state_dict()
    missing = sorted(k for k in ours if k not in mapped)
    unexpected = sorted(unknown + [k for k in mapped if k not in ours])
    mismatched = sorted(f"{k} {tuple(v.shape)} (this config: {tuple(ours[k].shape)})" for k, v in mapped.items()
                        if k in ours and tuple(v.shape) != tuple(ours[k].shape))
    problems = key_problems(missing, unexpected, mismatched)
    if problems:
        raise CheckpointError(f"{source} is not a GR00T N1.6 checkpoint of config {model.cfg.name} in Isaac-GR00T's "
                              f"layout: {'; '.join(problems)}; pick the config its config.json describes")
    model.load_state_dict({k: v.to(ours[k].dtype) for k, v in mapped.items()}, strict=True)
    return model
