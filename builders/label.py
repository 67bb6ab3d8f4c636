"""`rmuscle label DIR --episodes 3,5 --success|--failure`: set episodes' outcomes after the fact.

The outcome lives in the dataset itself, in `rmuscle.success` on every frame of the episode (what
`build-pack` reads to choose references), and in LeRobot's per-episode and dataset statistics of
that column. Every affected file is rewritten through `runtime.dataset.commit_rewrites`: the
dataset changes all at once or not at all, and a kill mid-way is finished by the next reader.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime import dataset
from runtime.errors import BadInputError
from runtime.recorder import assert_not_recording

COLUMN = "rmuscle.success"


@dataclass
class LabelSummary:
    dataset: str
    episodes: list[int]
    success: bool
    frames: int
    files: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def label(root: Path, episodes: tuple[int, ...], success: bool) -> LabelSummary:
    from builders.preflight import dataset_info

    root = Path(root)
    if not episodes:
        raise BadInputError("--episodes names no episode; pass e.g. --episodes 3,5")
    assert_not_recording(root)
    dataset_info(root)  # a LeRobotDataset, or refused before anything in it is touched
    dataset.recover_interrupted(root)
    dataset.recover_rewrites(root)
    info = dataset_info(root)  # metadata only: the checks below come before pyarrow and LeRobot load
    features = info.info.get("features", {})
    if COLUMN not in features:
        raise BadInputError(f"{root} has no {COLUMN} column (it was not recorded by rMuscle); tell the commands that "
                            "read it which episodes succeeded with --success-episodes")
    total = info.episodes
    missing = [e for e in episodes if not 0 <= e < total]
    if missing:
        raise BadInputError(f"{root} holds episodes 0..{total - 1}; it has no episode {missing[0]}"
                            + (f" (nor {missing[1:]})" if len(missing) > 1 else ""))
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats

    dataset.open_dataset(root)  # LeRobot reads it: a dataset it cannot open is refused before any rewrite
    value = int(success) if features[COLUMN]["dtype"] != "bool" else bool(success)
    rewrites: dict[str, bytes] = {}
    frames = 0
    wanted = set(episodes)
    for f in sorted((root / "data").rglob("*.parquet")):
        table = pq.read_table(f)
        ep = table.column("episode_index").to_numpy()
        rows = np.isin(ep, list(wanted))
        if not rows.any():
            continue
        frames += int(rows.sum())
        col = table.column(COLUMN)
        values = col.to_pylist()
        for i in np.flatnonzero(rows):
            values[i] = [value] if isinstance(values[i], list) else value
        table = table.set_column(table.column_names.index(COLUMN), COLUMN, pa.array(values, type=col.type))
        rewrites[str(f.relative_to(root))] = _parquet_bytes(table)
    per_episode = {}
    for f in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        table = pq.read_table(f)
        ep = table.column("episode_index").to_numpy()
        rows = np.isin(ep, list(wanted))
        if rows.any():
            for stat in ("min", "max", "mean", "q01", "q10", "q50", "q90", "q99", "std"):
                name = f"stats/{COLUMN}/{stat}"
                if name in table.column_names:
                    col = table.column(name)
                    vals = col.to_pylist()
                    for i in np.flatnonzero(rows):
                        vals[i] = [0.0 if stat == "std" else float(value)] if isinstance(vals[i], list) else vals[i]
                    table = table.set_column(table.column_names.index(name), name, pa.array(vals, type=col.type))
            rewrites[str(f.relative_to(root))] = _parquet_bytes(table)
        for i, e in enumerate(ep):
            per_episode[int(e)] = {stat: np.asarray(table.column(f"stats/{COLUMN}/{stat}")[i].as_py(), dtype=np.float64)
                                   for stat in ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
                                   if f"stats/{COLUMN}/{stat}" in table.column_names}
    stats_file = root / "meta" / "stats.json"
    if stats_file.is_file() and per_episode:
        stats = json.loads(stats_file.read_text())
        agg = aggregate_stats([{COLUMN: v} for _, v in sorted(per_episode.items())])[COLUMN]
        stats[COLUMN] = {k: np.asarray(v).tolist() for k, v in agg.items()}
        rewrites["meta/stats.json"] = json.dumps(stats, indent=4).encode()
    dataset.commit_rewrites(root, rewrites)
    return LabelSummary(str(root), sorted(wanted), bool(success), frames, len(rewrites))


def _parquet_bytes(table) -> bytes:
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()
