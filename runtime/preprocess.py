"""What every family's input and output transforms share: the normaliser (LeRobot's statistics files and
modes), its processor steps, the tokenizer interface. Each family's own transforms are
runtime/<family>/preprocess.py."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from runtime.errors import CheckpointError

ASSETS = Path(__file__).parent / "assets"


# ----------------------------------------------------------------------------- tokenizers
class Tokenizer(Protocol):
    vocab_size: int
    pad_id: int

    def encode(self, text: str) -> list[int]: ...


# ----------------------------------------------------------------------------- normaliser
MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES")


@dataclass
class Normalizer:
    """Per-feature statistics and modes, with LeRobot's formulas (eps 1e-8)."""

    stats: dict[str, dict[str, np.ndarray]]
    modes: dict[str, str]  # feature key → mode
    eps: float = 1e-8

    def _apply(self, key: str, x: np.ndarray, inverse: bool) -> np.ndarray:
        mode = self.modes.get(key, "IDENTITY")
        if mode == "IDENTITY" or key not in self.stats:
            return x
        s = self.stats[key]
        if mode == "MEAN_STD":
            return x * s["std"] + s["mean"] if inverse else (x - s["mean"]) / (s["std"] + self.eps)
        lo, hi = (s["min"], s["max"]) if mode == "MIN_MAX" else (s["q01"], s["q99"])
        denom = np.where(hi - lo == 0, self.eps, hi - lo)
        return (x + 1.0) * denom / 2.0 + lo if inverse else 2.0 * (x - lo) / denom - 1.0

    def normalize(self, key: str, x: np.ndarray) -> np.ndarray:
        return self._apply(key, np.asarray(x, dtype=np.float32), inverse=False).astype(np.float32)

    def unnormalize(self, key: str, x: np.ndarray) -> np.ndarray:
        return self._apply(key, np.asarray(x, dtype=np.float32), inverse=True).astype(np.float32)

    def to_flat(self) -> dict[str, np.ndarray]:
        return {f"{k}.{s}": v for k, d in self.stats.items() for s, v in d.items()}

    @classmethod
    def from_flat(cls, flat: dict[str, np.ndarray], modes: dict[str, str]) -> Normalizer:
        stats: dict[str, dict[str, np.ndarray]] = {}
        for name, v in flat.items():
            key, stat = name.rsplit(".", 1)
            stats.setdefault(key, {})[stat] = np.asarray(v, dtype=np.float32)
        return cls(stats, modes)

    @classmethod
    def identity(cls) -> Normalizer:
        return cls({}, {})


def feature_modes(lerobot_conf: dict) -> dict[str, str]:
    """Feature key → mode from a LeRobot config.json's `normalization_mapping` (by feature type)."""
    by_type = lerobot_conf.get("normalization_mapping") or {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"}
    feats = {**(lerobot_conf.get("input_features") or {}), **(lerobot_conf.get("output_features") or {})}
    return {k: by_type.get(f.get("type"), "IDENTITY") for k, f in feats.items()}


NEEDED_STATS = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99")}


def preprocessor_steps(ckpt_dir: Path) -> list[dict]:
    """The steps of LeRobot's `policy_preprocessor.json` beside a checkpoint (none when it is absent)."""
    pipe = Path(ckpt_dir) / "policy_preprocessor.json"
    if not pipe.is_file():
        return []
    try:
        return list(json.loads(pipe.read_text()).get("steps", []))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{pipe} is not valid JSON ({exc}); re-save the processor") from exc


def load_normalizer(ckpt_dir: Path, lerobot_conf: dict) -> Normalizer:
    """Statistics from LeRobot's `policy_preprocessor.json` normaliser step. A config that normalises a
    feature without statistics for it is refused: running un-normalised would be silently wrong."""
    from safetensors.numpy import load_file

    modes = feature_modes(lerobot_conf)
    pipe = ckpt_dir / "policy_preprocessor.json"
    norm = Normalizer({}, modes)
    for step in preprocessor_steps(ckpt_dir):
        if step.get("registry_name") == "normalizer_processor" and step.get("state_file"):
            f = ckpt_dir / step["state_file"]
            if not f.is_file():
                raise CheckpointError(f"{pipe} names {f.name}, which is missing; copy the whole checkpoint directory")
            norm = Normalizer.from_flat(load_file(str(f)), modes)
            break
    lacking = [f"{key} ({mode}: {', '.join(s for s in NEEDED_STATS[mode] if s not in norm.stats.get(key, {}))})"
               for key, mode in modes.items() if mode in NEEDED_STATS
               and any(s not in norm.stats.get(key, {}) for s in NEEDED_STATS[mode])]
    if lacking:
        raise CheckpointError(f"{ckpt_dir}'s config normalises {'; '.join(lacking)} but the checkpoint holds no such "
                              "statistics (LeRobot saves them in policy_preprocessor*.json/.safetensors beside the "
                              "weights); copy the whole directory LeRobot saved")
    return norm
