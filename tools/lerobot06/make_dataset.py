"""A tiny dataset written by LeRobot 0.6.1's own LeRobotDataset (reference environment only, tools/lerobot06/setup):
one 96×128 colour video, a depth video (`is_depth_map`), 7-D state and actions, and the `language_persistent`
column with a subtask annotation on episode 0's frames, as `lerobot-annotate` leaves it.

    DIR/bin/python tools/lerobot06/make_dataset.py tests/fixtures/lerobot06/dataset
"""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset

root = Path(sys.argv[1])
shutil.rmtree(root, ignore_errors=True)
feats = {"observation.images.front": {"dtype": "video", "shape": (96, 128, 3), "names": ["height", "width", "channels"]},
         "observation.images.front_depth": {"dtype": "video", "shape": (96, 128, 1), "names": ["height", "width", "channels"], "info": {"is_depth_map": True}},
         "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
         "action": {"dtype": "float32", "shape": (7,), "names": None},
         "language_persistent": {"dtype": "language", "shape": (1,), "names": None}}
ds = LeRobotDataset.create("local/ds06", fps=10, root=root, features=feats, use_videos=True, robot_type="so101")
rng = np.random.default_rng(0)
for e in range(2):
    for t in range(12):
        ds.add_frame({"observation.images.front": rng.integers(0, 256, (96, 128, 3), dtype=np.uint8),
                      "observation.images.front_depth": rng.random((96, 128, 1)).astype(np.float32),
                      "observation.state": rng.standard_normal(7).astype(np.float32),
                      "action": rng.standard_normal(7).astype(np.float32), "task": "pick up the red cube", "language_persistent": None})
    ds.save_episode()
ds.finalize()
# what the annotation pipeline (lerobot-annotate) adds: a persistent subtask row on every frame of episode 0
import pyarrow as pa, pyarrow.parquet as pq
from lerobot.datasets.language import language_persistent_arrow_type
for f in sorted((root / "data").rglob("*.parquet")):
    t = pq.read_table(f)
    ep = t.column("episode_index").to_pylist()
    ts = t.column("timestamp").to_pylist()
    rows = [[{"role": "assistant", "content": "reach for the cube", "style": "subtask", "timestamp": 0.0,
              "camera": None, "tool_calls": None}] if e == 0 else [] for e, s in zip(ep, ts)]
    i = t.schema.get_field_index("language_persistent")
    target = t.schema.field(i).type
    plain = pa.list_(pa.struct([pa.field(f.name, pa.list_(pa.string()) if f.name == "tool_calls" else f.type)
                                for f in target.value_type]))
    col = pa.array(rows, type=plain)
    try:
        col = col.cast(target)
    except Exception as exc:  # noqa: BLE001
        print("cast:", exc); target = plain
    t = t.set_column(i, pa.field("language_persistent", target), col)
    pq.write_table(t, f)
ds2 = LeRobotDataset("local/ds06", root=root)
assert ds2[0]["language_persistent"][0]["content"] == "reach for the cube" and ds2[0]["task"] == "pick up the red cube"
print(f"{ds2.meta.total_episodes} episodes, {len(ds2)} frames → {root}")
