"""LeRobotDataset v3 on disk, as rMuscle writes and reads it: crash-safe episode appends (shared by
`rmuscle record` and `serve --record`), rMuscle's metadata file, and opening for reading.

Crash safety: each episode is written by reopening the dataset, saving the episode and finalising
(LeRobot writes parquet footers only on finalize). LeRobot updates info.json before it finalises
the parquet files, so a kill in between would leave metadata that promises an episode the files do
not hold: a journal snapshots the small metadata files and the list of data files first, and
`recover_interrupted` undoes a write that did not finish. A kill therefore loses at most the
episode being written.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Iterator

from runtime.errors import BadInputError
from runtime.jsonio import write_json_atomic

REPO_ID = "local/rmuscle"
META_FILE = "meta/rmuscle.json"
JOURNAL = "meta/rmuscle_journal"
LOCK_FILE = ".rmuscle-recording.lock"
_SNAPSHOT = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")


@contextlib.contextmanager
def quiet_datasets() -> Iterator[None]:
    """Hugging Face datasets' progress bars and LeRobot's conversion warnings off, for this block only."""
    import datasets

    was = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
            warnings.filterwarnings("ignore", category=UserWarning, module="datasets")
            yield
    finally:
        (datasets.enable_progress_bars if was else datasets.disable_progress_bars)()


def _bars_off() -> None:
    import datasets

    datasets.disable_progress_bars()


def is_dataset(root: Path) -> bool:
    return (Path(root) / "meta" / "info.json").is_file()


def read_meta(root: Path) -> dict | None:
    """meta/rmuscle.json (how rMuscle made the dataset), or None for a dataset of another tool."""
    f = Path(root) / META_FILE
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text())
    except json.JSONDecodeError as exc:
        raise BadInputError(f"{f} is not valid JSON ({exc}); restore it or re-record the dataset") from exc


def finished_episodes(root: Path) -> int:
    """Episodes LeRobot has saved (from meta/info.json; 0 when there is no readable one)."""
    try:
        return int(json.loads((Path(root) / "meta" / "info.json").read_text())["total_episodes"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError, ValueError):
        return 0


def _data_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for d in ("data", "meta/episodes", "videos") if (root / d).is_dir()
                  for p in (root / d).rglob("*") if p.is_file())


def _journal_begin(root: Path) -> None:
    """Snapshot the small metadata files and the list of data files before an episode is written. The
    journal is built aside and renamed into place, so it is either whole or absent."""
    j, tmp = root / JOURNAL, root / (JOURNAL + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for rel in _SNAPSHOT:
        if (root / rel).is_file():
            shutil.copy2(root / rel, tmp / Path(rel).name)
    (tmp / "files.json").write_text(json.dumps(_data_files(root)))
    shutil.rmtree(j, ignore_errors=True)
    tmp.rename(j)


def _journal_commit(root: Path) -> None:
    done = root / (JOURNAL + ".done")
    shutil.rmtree(done, ignore_errors=True)
    (root / JOURNAL).rename(done)  # atomic: from here the episode counts as written
    shutil.rmtree(done)


def recover_interrupted(root: Path) -> bool:
    """Undo an episode write that did not finish (see the module doc); True if there was one."""
    root = Path(root)
    for leftover in (JOURNAL + ".tmp", JOURNAL + ".done"):
        shutil.rmtree(root / leftover, ignore_errors=True)
    j = root / JOURNAL
    if not j.is_dir():
        return False
    keep = set(json.loads((j / "files.json").read_text()))
    for rel in _data_files(root):
        if rel not in keep:
            (root / rel).unlink()
    for rel in _SNAPSHOT:
        if (j / Path(rel).name).is_file():
            shutil.copy2(j / Path(rel).name, root / rel)
    shutil.rmtree(root / "images", ignore_errors=True)  # per-frame PNGs of the unsaved episode
    shutil.rmtree(j)
    return True


LABEL_JOURNAL = "meta/rmuscle_label_journal.json"


def commit_rewrites(root: Path, rewrites: dict[str, bytes]) -> None:
    """Replace several files of the dataset at once, all or none: each new file is written beside its
    original, then a journal naming them is renamed into place (the commit point), then each is
    renamed over its original. `recover_rewrites` finishes a commit that a kill interrupted."""
    root = Path(root)
    staged = {}
    for rel, data in rewrites.items():
        tmp = root / (rel + ".rmuscle-new")
        tmp.write_bytes(data)
        staged[rel] = str(tmp.relative_to(root))
    write_json_atomic(root / LABEL_JOURNAL, staged)  # from here the rewrite counts as done
    recover_rewrites(root)


def recover_rewrites(root: Path) -> bool:
    """Finish a committed rewrite (see `commit_rewrites`) and drop uncommitted staged files."""
    root = Path(root)
    journal = root / LABEL_JOURNAL
    done = False
    if journal.is_file():
        for rel, tmp in json.loads(journal.read_text()).items():
            if (root / tmp).is_file():
                os.replace(root / tmp, root / rel)
        journal.unlink()
        done = True
    for left in root.rglob("*.rmuscle-new") if root.is_dir() else []:
        left.unlink()  # staged by a rewrite killed before its commit point
    return done


def append_episode(root: Path, features: dict, fps: int, frames: list[dict], meta: dict, use_videos: bool = False) -> int:
    """Add one episode (LeRobot frame dicts, each with its "task") to the dataset at `root`, creating
    it with `meta` as meta/rmuscle.json when it holds no episode yet → the new episode's index.

    A directory that holds only metadata (a run killed before its first episode was saved) is made
    afresh: LeRobot, given one, would fetch the rest from the Hub."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    with quiet_datasets():
        if is_dataset(root):
            recover_interrupted(root)
        if finished_episodes(root) == 0:
            if root.exists():
                shutil.rmtree(root)
            ds = LeRobotDataset.create(REPO_ID, fps=fps, features=features, root=root, use_videos=use_videos)
            write_json_atomic(root / META_FILE, meta)
        else:
            ds = LeRobotDataset(REPO_ID, root=root)
        index = ds.meta.total_episodes
        _journal_begin(root)
        try:
            for frame in frames:
                ds.add_frame(frame)
            _bars_off()  # LeRobot's loader turned them back on
            ds.save_episode()
        finally:
            ds.finalize()
        _journal_commit(root)
    return index


LANGUAGE_COLUMNS = ("language_persistent", "language_events")  # LeRobot 0.6's annotation columns


def is_depth(feature: dict) -> bool:
    """A depth-map video (LeRobot 0.6: `is_depth_map` in the feature's info, or the legacy `video.is_depth_map`)."""
    info, video = feature.get("info") or {}, feature.get("video_info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map") or video.get("video.is_depth_map"))


def unread_features(features: dict) -> dict[str, str]:
    """The features of a LeRobot 0.6 dataset rMuscle does not read, each with why: language annotations (LeRobot
    0.6.1's pi05 prompts with `task` and never reads them) and depth videos (no checkpoint we run takes depth)."""
    out = {}
    for key, f in features.items():
        if key in LANGUAGE_COLUMNS or f.get("dtype") == "language":
            out[key] = "language annotations: the prompt is the frame's task, as LeRobot 0.6.1's pi05 makes it"
        elif is_depth(f):
            out[key] = "a depth video: no checkpoint rMuscle runs has a depth input"
    return out


def open_dataset(root: Path):
    """A LeRobotDataset for reading (video decoded with pyav: LeRobot's torchcodec does not load here). A LeRobot 0.6
    dataset's language columns and depth videos are left unread (`unread_features`): LeRobot 0.4's reader knows
    neither, and nothing rMuscle runs uses them."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    class Reader(LeRobotDataset):
        def load_hf_dataset(self):
            import datasets
            from lerobot.datasets.utils import get_hf_features_from_features, hf_transform_to_torch

            features = self.meta.info["features"]
            for key in unread_features(features):  # in memory only: the dataset's files are never touched
                features.pop(key)
            paths = sorted(str(p) for p in (self.root / "data").glob("*/*.parquet"))
            filters = None
            if self.episodes is not None:
                import pyarrow.dataset as pa_ds

                filters = pa_ds.field("episode_index").isin(self.episodes)
            hf = datasets.Dataset.from_parquet(paths, filters=filters, features=get_hf_features_from_features(features),
                                               columns=[k for k, f in features.items() if f["dtype"] != "video"])
            hf.set_transform(hf_transform_to_torch)
            return hf

    root = Path(root)
    if not is_dataset(root):
        raise BadInputError(f"{root} is not a LeRobotDataset (no meta/info.json); record one with `lerobot-record`, "
                            "`rmuscle serve --record` or `rmuscle record`")
    recover_interrupted(root)
    recover_rewrites(root)
    try:
        with quiet_datasets():
            return Reader(REPO_ID, root=root, video_backend="pyav")
    except (FileNotFoundError, ValueError, OSError, KeyError) as exc:
        raise BadInputError(f"{root} could not be opened as a LeRobotDataset ({str(exc).splitlines()[0][:200]}); "
                            "re-record it") from exc
