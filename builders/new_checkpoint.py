"""A small, randomly initialised checkpoint in LeRobot's own layout (`rmuscle new-checkpoint`): to try your
robot's layout (cameras, state and action sizes) through every command before a trained checkpoint exists.

What it writes is what LeRobot's `save_pretrained` writes (config.json, model.safetensors, the normaliser's
pre/post-processor files), plus the tokenizer that ships with rMuscle (a small vocabulary: PaliGemma's
256k-entry SentencePiece model and BART's tokenizer are not in the package; a trained checkpoint brings
its own, or `--tokenizer` names it).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from runtime.errors import BadInputError
from runtime.family import family_named, names
from runtime.preprocess import ASSETS
from runtime.sources import EMBEDDED_CAMERAS


@dataclass
class NewCheckpoint:
    out: str
    family: str
    config: str
    cameras: list[str]
    state_dim: int
    action_dim: int
    image_size: int
    parameters: int
    stats: str  # where the normaliser's statistics came from
    tokenizer: str

    def as_dict(self) -> dict:
        return asdict(self)


def config_names(family: str) -> list[str]:
    """The named sizes `--config` takes for a family ('tiny' is each family's smallest)."""
    return family_named(family).config_names()


def _unit_stats(dim: int) -> dict[str, np.ndarray]:
    lo, hi = np.full(dim, -1.0, np.float32), np.full(dim, 1.0, np.float32)
    return {"q01": lo, "q99": hi, "min": lo, "max": hi, "mean": np.zeros(dim, np.float32), "std": np.ones(dim, np.float32)}


def _dataset_stats(root: Path, state_dim: int, action_dim: int) -> dict[str, dict[str, np.ndarray]]:
    """A LeRobotDataset's own statistics (meta/stats.json) of observation.state and action."""
    f = Path(root) / "meta" / "stats.json"
    if not f.is_file():
        raise BadInputError(f"--stats-from {root}: no meta/stats.json; pass a LeRobotDataset (lerobot-record's, or rMuscle's)")
    stats = json.loads(f.read_text())
    out = {}
    for key, dim in (("observation.state", state_dim), ("action", action_dim)):
        s = stats.get(key)
        if not s or not {"q01", "q99"} <= set(s):
            raise BadInputError(f"--stats-from {root}: meta/stats.json has no q01/q99 of {key}; record it with LeRobot 0.4 or later")
        got = {k: np.asarray(v, np.float32).reshape(-1) for k, v in s.items() if k in ("q01", "q99", "min", "max", "mean", "std")}
        if got["q01"].shape != (dim,):
            raise BadInputError(f"--stats-from {root}: its {key} is {got['q01'].shape[0]}-D, the checkpoint's {dim}-D; "
                                f"pass --{'state' if key != 'action' else 'action'}-dim {got['q01'].shape[0]}")
        out[key] = got
    return out


def new_checkpoint(out: Path, family: str = "pi05", config: str = "tiny", cameras: tuple[str, ...] = EMBEDDED_CAMERAS,
                   state_dim: int = 14, action_dim: int | None = None, image_size: int | None = None, seed: int = 0,
                   stats_from: Path | None = None, overwrite: bool = False) -> NewCheckpoint:
    """Write a random checkpoint of `family` at sizes `config` for a robot with `cameras`, a `state_dim` joint state
    and `action_dim` actions (default: the state's), its normaliser from `stats_from` (a dataset), else unit
    quantiles. `out` must be free, or hold a checkpoint and `overwrite` be given; it is written aside and renamed."""
    if family not in names():
        raise BadInputError(f"--family {family!r}: choose one of {list(names())}")
    spec = family_named(family)
    if config not in config_names(family):
        raise BadInputError(f"--config {config!r}: {family} has the sizes {config_names(family)}")
    cameras = tuple(cameras)
    if not cameras or len(set(cameras)) < len(cameras) or any(not c or "/" in c or "." in c for c in cameras):
        raise BadInputError(f"--cameras {','.join(cameras)!r}: give distinct camera names, e.g. --cameras top,wrist")
    action_dim = action_dim or state_dim
    out = Path(out)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        if not (out / "config.json").is_file():
            raise BadInputError(f"--out {out} exists and holds no checkpoint; choose a new directory")
        if not overwrite:
            raise BadInputError(f"--out {out} holds a checkpoint; pass --overwrite to replace it")
    stats = _dataset_stats(stats_from, state_dim, action_dim) if stats_from is not None else {
        "observation.state": _unit_stats(state_dim), "action": _unit_stats(action_dim)}
    tmp = out.with_name(out.name + ".tmp-new")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        model, size = spec.new_checkpoint(tmp, config, cameras, state_dim, action_dim, image_size, seed, stats)
        shutil.copy(spec.tokenizer, tmp / "tokenizer.json")
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return NewCheckpoint(str(out), family, config, list(cameras), state_dim, action_dim, size,
                         sum(p.numel() for p in model.parameters()),
                         f"{stats_from} (meta/stats.json)" if stats_from is not None else "unit quantiles [-1, 1]",
                         str(spec.tokenizer.relative_to(ASSETS.parents[1])))
