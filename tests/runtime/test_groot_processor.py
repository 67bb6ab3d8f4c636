"""GR00T N1.6's state/action/language processing (runtime/groot/processor.py) from checkpoint files laid out as
Isaac-GR00T's `Gr00tN1d6Processor.save_pretrained` writes them; expected values worked by hand from its formulas."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.errors import CheckpointError
from runtime.groot.processor import GrootProcessor


def modality(keys, deltas=(0,), mean_std=None, sin_cos=None, action_configs=None) -> dict:
    """A ModalityConfig as Isaac-GR00T's to_json_serializable writes it (enums by name)."""
    return {"delta_indices": list(deltas), "modality_keys": list(keys), "sin_cos_embedding_keys": sin_cos,
            "mean_std_embedding_keys": mean_std, "action_configs": action_configs}


def stats(lo, hi, mean=None, std=None, q01=None, q99=None) -> dict:
    return {"min": lo, "max": hi, "mean": mean or [0.0] * len(lo), "std": std or [1.0] * len(lo),
            "q01": q01 or lo, "q99": q99 or hi}


def write(tmp_path, configs: dict, statistics: dict, ids: dict | None = None, **kw):
    kwargs = {"modality_configs": configs, "use_percentiles": False, "clip_outliers": True,
              "apply_sincos_state_encoding": False, "use_relative_action": False, "formalize_language": True,
              "max_state_dim": 8, "max_action_dim": 6, "max_action_horizon": 40, **kw}
    (tmp_path / "processor_config.json").write_text(json.dumps({"processor_class": "Gr00tN1d6Processor",
                                                                "processor_kwargs": kwargs}))
    (tmp_path / "statistics.json").write_text(json.dumps(statistics))
    if ids is not None:
        (tmp_path / "embodiment_id.json").write_text(json.dumps(ids))
    return tmp_path


def arm_robot(tmp_path, **kw):
    """A 2-joint arm + 1-D gripper; actions: the arm joints relative to the arm state, the gripper absolute."""
    configs = {"my_arm": {
        "video": modality(["front", "wrist"]),
        "state": modality(["arm", "gripper"], mean_std=["gripper"]),
        "action": modality(["arm", "gripper"], deltas=range(3), action_configs=[
            {"rep": "RELATIVE", "type": "NON_EEF", "format": "DEFAULT", "state_key": "arm"},
            {"rep": "ABSOLUTE", "type": "NON_EEF", "format": "DEFAULT", "state_key": None}]),
        "language": modality(["annotation.human.task_description"])}}
    statistics = {"my_arm": {
        "state": {"arm": stats([0.0, -1.0], [2.0, -1.0], q01=[0.5, -1.0], q99=[1.5, -1.0]),
                  "gripper": stats([0.0], [1.0], mean=[0.25], std=[0.5])},
        "action": {"arm": stats([-10.0, -10.0], [10.0, 10.0]), "gripper": stats([0.0], [4.0])},
        "relative_action": {"arm": stats([-0.5, -1.0], [0.5, 1.0])}}}
    return write(tmp_path, configs, statistics, {"my_arm": 12}, **kw)


def test_state_is_min_max_or_mean_std_per_group_clipped_and_padded(tmp_path):
    proc = GrootProcessor.from_dir(arm_robot(tmp_path))
    emb = proc.embodiment("my_arm")
    assert (emb.index, emb.state_dim, emb.action_dim, emb.horizon, emb.video) == (12, 3, 3, 3, ("front", "wrist"))
    groups = proc.split_state("my_arm", np.array([1.5, 7.0, 0.75]))
    row = proc.state("my_arm", groups)
    # arm: 2·(1.5 − 0)/2 − 1 = 0.5; the joint whose min equals its max maps to 0; gripper: (0.75 − 0.25)/0.5 = 1
    np.testing.assert_allclose(row, [0.5, 0.0, 1.0, 0, 0, 0, 0, 0])
    assert row.dtype == np.float32 and row.shape == (8,)
    # outside the bounds: clipped to 1 with clip_outliers, left at 2 without
    assert proc.state("my_arm", {"arm": [3.0, -1.0], "gripper": [0.25]})[0] == 1.0
    unclipped = GrootProcessor.from_dir(arm_robot(tmp_path, clip_outliers=False))
    assert unclipped.state("my_arm", {"arm": [3.0, -1.0], "gripper": [0.25]})[0] == 2.0
    # percentiles: q01 0.5 / q99 1.5 → 1.0 maps to 0
    pct = GrootProcessor.from_dir(arm_robot(tmp_path, use_percentiles=True))
    assert pct.state("my_arm", {"arm": [1.0, -1.0], "gripper": [0.25]})[0] == 0.0


def test_actions_are_cut_unnormalised_and_relative_joints_made_absolute(tmp_path):
    raw = {"arm": np.array([1.0, 2.0]), "gripper": np.array([0.5])}
    out = np.zeros((5, 6))  # the model's rows: more than the horizon, padded to max_action_dim
    out[:, 0], out[:, 1], out[:, 2] = 1.0, -0.5, 0.5
    out[:, 3:] = 9.0  # padding the robot never sees
    absolute = GrootProcessor.from_dir(arm_robot(tmp_path))
    # absolute arm: (1 + 1)/2·20 − 10 = 10 and (−0.5 + 1)/2·20 − 10 = −5; gripper (0.5 + 1)/2·4 = 3
    np.testing.assert_allclose(absolute.actions("my_arm", out, raw), [[10.0, -5.0, 3.0]] * 3)
    relative = GrootProcessor.from_dir(arm_robot(tmp_path, use_relative_action=True))
    # relative arm on its own bounds: 0.5 and −0.5, plus the arm state (1, 2); the gripper stays absolute
    np.testing.assert_allclose(relative.actions("my_arm", out, raw), [[1.5, 1.5, 3.0]] * 3)
    out[:, 0] = 7.0  # clipped to 1 before unnormalising, as Isaac-GR00T does
    assert relative.actions("my_arm", out, raw)[0, 0] == 1.5


def test_language_sin_cos_and_the_preregistered_embodiment_ids(tmp_path):
    configs = {"gr1": {"state": modality(["wrist"], sin_cos=["wrist"]), "action": modality(["wrist"], deltas=range(2))}}
    path = write(tmp_path, configs, {"gr1": {"state": {"wrist": stats([0.0], [1.0])},
                                             "action": {"wrist": stats([0.0], [1.0])}}},
                 apply_sincos_state_encoding=True)
    proc = GrootProcessor.from_dir(path)
    assert proc.embodiment("gr1").index == 20  # Isaac-GR00T's pre-registered index; no embodiment_id.json here
    np.testing.assert_allclose(proc.state("gr1", {"wrist": [np.pi / 2]})[:2], [1.0, 0.0], atol=1e-7)
    assert proc.prompt("Pick up the Apple, then stop!") == "pick up the apple then stop"


def test_what_cannot_be_processed_is_refused_in_one_line(tmp_path):
    with pytest.raises(CheckpointError, match="processor_config.json is missing"):
        GrootProcessor.from_dir(tmp_path)
    path = arm_robot(tmp_path, use_relative_action=True)
    proc = GrootProcessor.from_dir(path)
    with pytest.raises(CheckpointError, match="'other' is not one this checkpoint was trained for \\(my_arm\\)"):
        proc.embodiment("other")
    with pytest.raises(CheckpointError, match="takes a 3-D state \\(arm 2, gripper 1\\), not 4-D"):
        proc.split_state("my_arm", np.zeros(4))
    conf = json.loads((path / "processor_config.json").read_text())
    conf["processor_kwargs"]["modality_configs"]["my_arm"]["action"]["action_configs"][0]["type"] = "EEF"
    (path / "processor_config.json").write_text(json.dumps(conf))
    with pytest.raises(CheckpointError, match="relative end-effector pose"):
        GrootProcessor.from_dir(path)
    path = arm_robot(tmp_path, use_relative_action=True)
    st = json.loads((path / "statistics.json").read_text())
    del st["my_arm"]["relative_action"]
    (path / "statistics.json").write_text(json.dumps(st))
    with pytest.raises(CheckpointError, match="no relative_action statistics for group 'arm'"):
        GrootProcessor.from_dir(path)
    path = arm_robot(tmp_path)
    st = json.loads((path / "statistics.json").read_text())
    del st["my_arm"]["state"]["arm"]["max"]
    (path / "statistics.json").write_text(json.dumps(st))
    with pytest.raises(CheckpointError, match="\\['state'\\]\\['arm'\\] has no 'max'"):
        GrootProcessor.from_dir(path)
    path = arm_robot(tmp_path, max_state_dim=2)
    with pytest.raises(CheckpointError, match="a 3-wide state row or 3-D actions exceed max_state_dim 2"):
        GrootProcessor.from_dir(path)
