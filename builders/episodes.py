"""Reading recorded episodes back: the policy calls of a LeRobotDataset written by `record`."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from builders.record import RMUSCLE_COLUMNS, read_meta
from runtime.errors import BadInputError


@dataclass
class PolicyCall:
    episode: int
    frame: int  # frame index within the episode
    call: int  # policy-call index within the episode
    region: int
    seed: int
    success: bool  # the episode's outcome
    task: str
    images: dict[str, np.ndarray]  # camera → uint8 [H, W, 3]
    state: np.ndarray  # [D]


@dataclass
class Calls:
    root: Path
    meta: dict
    calls: list[PolicyCall]

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.meta["settings"]["cameras"])

    def episodes(self) -> list[int]:
        return sorted({c.episode for c in self.calls})

    def history(self, i: int, length: int) -> np.ndarray:
        """States at the last `length` calls of call i's episode, oldest first ([L, D]), padded
        with the episode's first state."""
        c = self.calls[i]
        same = [x for x in self.calls[: i + 1] if x.episode == c.episode][-length:]
        states = [s.state for s in same]
        return np.stack([states[0]] * (length - len(states)) + states)


def open_dataset(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise BadInputError(f"{root} is not a LeRobotDataset (no meta/info.json); record one with `rmuscle record`")
    warnings.filterwarnings("ignore", category=UserWarning, module="datasets")
    try:
        return LeRobotDataset("local/rmuscle", root=root)
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise BadInputError(f"{root} could not be opened as a LeRobotDataset ({exc}); re-record it") from exc


def load_calls(root: Path, with_images: bool = True) -> Calls:
    root = Path(root)
    ds = open_dataset(root)
    hf = ds.hf_dataset
    missing = [c for c in RMUSCLE_COLUMNS if c not in hf.column_names]
    if missing:
        raise BadInputError(f"{root} lacks rMuscle's columns {missing}: it was recorded by another tool; "
                            "record it with `rmuscle record` (or add the columns)")
    meta = read_meta(root)
    cams = list(meta["settings"]["cameras"])
    cols = ["rmuscle.call", "rmuscle.region", "rmuscle.episode_seed", "rmuscle.success", "episode_index",
            "frame_index", "task_index", "observation.state"]
    table = hf.with_format("numpy", columns=cols)[:]
    idx = np.flatnonzero(np.asarray(table["rmuscle.call"]).reshape(-1) >= 0)
    if len(idx) == 0:
        raise BadInputError(f"{root} holds no policy calls (no frame has rmuscle.call >= 0); record episodes first")
    images = {c: [] for c in cams}
    if with_images:
        sel = hf.select(idx.tolist()).with_format("numpy", columns=[f"observation.images.{c}" for c in cams])
        for start in range(0, len(idx), 256):
            batch = sel[start : start + 256]
            for c in cams:
                images[c].extend(batch[f"observation.images.{c}"])
    tasks = {int(v): k for k, v in ds.meta.tasks["task_index"].items()}
    col = {k: np.asarray(table[k]).reshape(len(table[k]), -1)[:, 0] for k in cols if k != "observation.state"}
    states = np.asarray(table["observation.state"], dtype=np.float32)
    calls = []
    for j, i in enumerate(idx):
        calls.append(PolicyCall(
            episode=int(col["episode_index"][i]), frame=int(col["frame_index"][i]), call=int(col["rmuscle.call"][i]),
            region=int(col["rmuscle.region"][i]), seed=int(col["rmuscle.episode_seed"][i]),
            success=bool(col["rmuscle.success"][i]), task=tasks[int(col["task_index"][i])],
            images={c: images[c][j] for c in cams} if with_images else {}, state=states[i]))
    return Calls(root, meta, calls)
