"""`rmuscle label`: outcomes set after the fact, all at once or not at all, and refused where wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from builders.label import label
from rmuscle_cli.main import app
from runtime import dataset
from runtime.errors import BadInputError

runner = CliRunner()


@pytest.fixture
def served(tmp_path):
    """A served recording: three one-call episodes whose outcomes were never reported."""
    from runtime.observation import fake_observation
    from runtime.policy import embedded_bundle
    from runtime.recorder import Recorder

    bundle = embedded_bundle()
    rec = Recorder(tmp_path / "served", bundle.spec, 14, 10, {"model": "embedded"})
    reply = {"actions": np.zeros((10, 14), np.float32), "rmuscle": {}, "policy_timing": {"infer_ms": 1.0}}
    for e in range(3):
        rec.frame("robot", fake_observation(bundle.spec, np.random.default_rng(e)), reply)
        rec.end("robot", None)
    rec.close()
    return tmp_path / "served"


def _outcomes(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("x/y", root=root)
    t = ds.hf_dataset.with_format("numpy", columns=["episode_index", "rmuscle.success"])[:]
    ep, v = np.asarray(t["episode_index"]).reshape(-1), np.asarray(t["rmuscle.success"]).reshape(-1)
    return [int(v[ep == e][0]) for e in range(ds.meta.total_episodes)]


def test_label_sets_outcomes_and_build_pack_follows_them(served):
    from builders.episodes import load_calls

    assert _outcomes(served) == [-1, -1, -1]
    r = runner.invoke(app, ["label", str(served), "--episodes", "0,2", "--success", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["episodes"] == [0, 2]
    label(served, (1,), False)
    assert _outcomes(served) == [1, 0, 1]
    stats = json.loads((served / "meta" / "stats.json").read_text())["rmuscle.success"]
    assert stats["min"] == [0] and stats["max"] == [1] and stats["mean"] == pytest.approx([2 / 3])
    assert load_calls(served).episodes() == [0, 2]


def test_bad_labels_are_refused_in_one_line(served, tmp_path):
    r = runner.invoke(app, ["label", str(served), "--episodes", "5", "--success"])
    assert r.exit_code == 2 and "holds episodes 0..2; it has no episode 5" in r.stderr
    r = runner.invoke(app, ["label", str(served), "--episodes", "0"])
    assert r.exit_code == 2 and "--success or --failure" in r.stderr
    from tests.conftest import lerobot_dataset

    plain = lerobot_dataset(tmp_path / "plain", episodes=1, video=False)
    r = runner.invoke(app, ["label", str(plain), "--episodes", "0", "--success"])
    assert r.exit_code == 2 and "has no rmuscle.success column" in r.stderr
    from runtime.recorder import recording_lock

    import os

    recording_lock(served).write_text(str(os.getpid()))  # a live server records into it
    r = runner.invoke(app, ["label", str(served), "--episodes", "0", "--success"])
    assert r.exit_code == 2 and "is being recorded by process" in r.stderr
    recording_lock(served).unlink()
    assert _outcomes(served) == [-1, -1, -1]


def test_a_rewrite_killed_after_its_commit_point_is_finished_by_the_next_reader(served):
    data = next((served / "data").rglob("*.parquet"))
    rel = str(data.relative_to(served))
    before = data.read_bytes()
    label(served, (0,), True)
    after = data.read_bytes()
    data.write_bytes(before)  # as if killed after the journal was written, before the rename
    (served / (rel + ".rmuscle-new")).write_bytes(after)
    dataset.write_json_atomic(served / dataset.LABEL_JOURNAL, {rel: rel + ".rmuscle-new"})
    dataset.open_dataset(served)
    assert data.read_bytes() == after and not (served / dataset.LABEL_JOURNAL).exists()
    (served / (rel + ".rmuscle-new")).write_bytes(b"staged, never committed")  # killed before the commit point
    dataset.open_dataset(served)
    assert not (served / (rel + ".rmuscle-new")).exists() and data.read_bytes() == after
    with pytest.raises(BadInputError, match="names no episode"):
        label(served, (), True)
