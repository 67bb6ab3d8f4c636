"""Checkpoint helpers every family shares: safetensors reading, strict-loading messages, LeRobot's
normaliser files, the weights' content hash. Each family's loader is runtime/<family>/checkpoint.py."""

from __future__ import annotations

from pathlib import Path

import torch

from runtime.arrays import to_numpy
from runtime.errors import CheckpointError


def read_safetensors(f: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not f.is_file():
        raise CheckpointError(f"{f} is missing: the weights go beside config.json (LeRobot's save_pretrained writes "
                              "both; `rmuscle new-checkpoint` makes a small random one)")
    try:
        return load_file(str(f))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{f} is truncated or corrupt ({str(exc).splitlines()[0]}); "
                              "copy or download it again") from exc


def listing(keys: list[str], limit: int = 10) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f" (+{len(keys) - limit} more)" if len(keys) > limit else "")


def key_problems(missing: list[str], unexpected: list[str], mismatched: list[str]) -> list[str]:
    """What a strict load found wrong, one phrase per kind that occurred."""
    return [f"{what}: {listing(keys)}" for what, keys in
            (("missing keys", missing), ("unexpected keys", unexpected), ("wrong shapes", mismatched)) if keys]


def write_processors(out: Path, stats: dict, action_dim: int, state_dim: int) -> None:
    """LeRobot's own processor pipelines (normaliser in, unnormaliser out), saved with its code."""
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline, UnnormalizerProcessorStep

    features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
                "action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    norm_map = {FeatureType.STATE: NormalizationMode.QUANTILES, FeatureType.ACTION: NormalizationMode.QUANTILES,
                FeatureType.VISUAL: NormalizationMode.IDENTITY}
    PolicyProcessorPipeline(steps=[NormalizerProcessorStep(features=features, norm_map=norm_map, stats=stats)],
                            name="policy_preprocessor").save_pretrained(out)
    PolicyProcessorPipeline(steps=[UnnormalizerProcessorStep(features={"action": features["action"]}, norm_map=norm_map,
                                                             stats={"action": stats["action"]})],
                            name="policy_postprocessor").save_pretrained(out)


def weights_hash(model) -> str:
    """A content hash of the weights (for pack fingerprints)."""
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(to_numpy(t.detach().cpu().contiguous().view(torch.uint8)).tobytes())
    return h.hexdigest()[:16]
