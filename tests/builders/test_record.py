"""`rmuscle record`: LeRobotDataset round trip, resume after a kill, and bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from builders.episodes import load_calls
from builders.record import RecordSettings, record
from builders.rollout import ExpertActor, run_episode
from rmuscle_cli.main import app
from runtime.dataset import finished_episodes
from runtime.errors import BadInputError

runner = CliRunner()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "bottle"
    s = RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=2, image_size=32)
    return out, s, record(out, s)


def test_dataset_opens_with_lerobot_and_frames_round_trip(recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, s, summary = recorded
    assert summary.recorded == 2 and summary.successes == 2
    ds = LeRobotDataset("local/rmuscle", root=out)  # local root, nothing downloaded
    assert ds.num_episodes == 2 and ds.num_frames == summary.frames
    region, seed = s.plan()[0]
    ep = run_episode(s.station(), ExpertActor(), seed, region, s.n_action_steps)  # the same episode again
    for i in (0, 7, len(ep.frames) - 1):
        item = ds[i]
        img = item["observation.images.cam_high"]
        assert tuple(img.shape) == (3, 32, 32)
        assert np.array_equal((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), ep.frames[i].images["cam_high"])
        assert np.array_equal(item["observation.state"].numpy(), ep.frames[i].state)
        assert np.array_equal(item["action"].numpy(), ep.frames[i].action)
        assert item["task"] == "move the bottle to the pad"
        assert int(item["rmuscle.call"]) == ep.frames[i].call and bool(item["rmuscle.success"])


def test_policy_calls_read_back(recorded):
    out, s, summary = recorded
    calls = load_calls(out)
    assert len(calls.calls) == summary.calls
    assert [c.call for c in calls.calls if c.episode == 0] == list(range(sum(c.episode == 0 for c in calls.calls)))
    assert {c.region for c in calls.calls} == {0, 1}
    h = calls.history(3, 4)
    assert h.shape == (4, 14) and np.array_equal(h[-1], calls.calls[3].state)


def test_existing_output_is_refused_without_resume_or_overwrite(recorded):
    out, s, _ = recorded
    with pytest.raises(BadInputError, match=r"already exists; pass --resume to continue it or --overwrite"):
        record(out, s)
    again = record(out, s, resume=True)  # everything is there: nothing recorded
    assert again.recorded == 0 and again.skipped == 2
    other = RecordSettings(task="stack_blocks", episodes_per_region=1, regions=2, image_size=32)
    with pytest.raises(BadInputError, match=r"recorded with other settings \(task differ"):
        record(out, other, resume=True)


def test_cli_bad_input_exits_2(tmp_path):
    r = runner.invoke(app, ["record", "--task", "juggle", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "unknown task 'juggle'" in r.stderr
    r = runner.invoke(app, ["record", "--task", "handover", "--out", str(tmp_path / "x"), "--episodes-per-region", "0"])
    assert r.exit_code == 2 and "--episodes-per-region: 0 is outside [1, 10000]" in r.stderr
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    r = runner.invoke(app, ["record", "--task", "handover", "--out", str(blocker / "sub")])
    assert r.exit_code == 2 and "choose a writable --out" in r.stderr
    r = runner.invoke(app, ["record", "--list-tasks", "--json"])
    assert r.exit_code == 0 and {t["name"] for t in json.loads(r.stdout)["tasks"]} == {"bottle_to_pad", "stack_blocks", "handover"}


def test_resume_after_a_killed_run_keeps_every_finished_episode(tmp_path):
    import select

    out = tmp_path / "killed"
    args = ["record", "--task", "bottle_to_pad", "--out", str(out), "--episodes-per-region", "2", "--regions", "2", "--json"]
    cmd = [sys.executable, "-m", "rmuscle_cli.main", *args]
    # the real command, its episode writes signalled on a pipe: the test waits on the pipe, not on the disk
    done_r, done_w = os.pipe()
    child = (f"import os, sys; import runtime.dataset as d; real = d.append_episode\n"
             f"def written(*a, **k):\n    out = real(*a, **k)\n    os.write({done_w}, b'.')\n    return out\n"
             f"d.append_episode = written\nfrom rmuscle_cli.main import main\nsys.argv = ['rmuscle', *{args!r}]\nmain()")
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, pass_fds=(done_w,))
    os.close(done_w)
    try:
        got = b""
        while len(got) < 2 and select.select([done_r], [], [], 120)[0]:
            chunk = os.read(done_r, 2 - len(got))
            if not chunk:
                break  # the child ended
            got += chunk
        assert got == b"..", "recording ended (or stalled) before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)  # mid-episode 3
    finally:
        proc.wait(30)
        os.close(done_r)
    kept = finished_episodes(out)
    assert 2 <= kept < 4
    r = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    # An episode whose write the kill interrupted (info.json already counted it, the journal not yet
    # committed) is rolled back and recorded again; every committed one is kept.
    assert summary["skipped"] in (kept - 1, kept) and summary["episodes"] == 4
    calls = load_calls(out)
    assert len(calls.episodes()) == 4 and all(c.success for c in calls.calls)


def test_a_kill_between_metadata_and_parquet_footers_is_undone(tmp_path):
    """LeRobot updates info.json before it finalises parquet files; a kill there must not leave
    a dataset that promises an episode it does not hold."""
    from runtime.dataset import _journal_begin

    out = tmp_path / "window"
    s = RecordSettings(task="stack_blocks", episodes_per_region=1, regions=2, image_size=16, cameras=("cam_high",))
    record(out, s)
    _journal_begin(out)  # what an interrupted third write leaves behind:
    info = json.loads((out / "meta" / "info.json").read_text())
    info["total_episodes"] += 1
    (out / "meta" / "info.json").write_text(json.dumps(info))
    (out / "data" / "chunk-000" / "file-009.parquet").write_bytes(b"PAR1 no footer")
    s4 = RecordSettings(task="stack_blocks", episodes_per_region=2, regions=2, image_size=16, cameras=("cam_high",))
    summary = record(out, s4, resume=True)
    assert summary.skipped == 2 and summary.recorded == 2 and summary.episodes == 4
    assert not (out / "data" / "chunk-000" / "file-009.parquet").exists()
    assert len(load_calls(out).episodes()) == 4


class _Killed(BaseException):
    """A kill at an injected point (no `except Exception` catches it)."""


@pytest.mark.parametrize("point", ["before LeRobot's metadata", "after LeRobot's metadata, before rMuscle's",
                                   "with frames staged", "while saving"])
def test_resume_after_a_kill_during_the_first_episode_works_offline(tmp_path, monkeypatch, point):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from runtime import dataset

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # LeRobot must never be sent to the Hub for the rest
    out = tmp_path / "first"
    s = RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=2, image_size=16, cameras=("cam_high",))
    real = dataset.append_episode

    def killed(root, features, fps, frames, meta, use_videos=False):
        if point == "before LeRobot's metadata":
            root.mkdir(parents=True)
            raise _Killed
        ds = LeRobotDataset.create(dataset.REPO_ID, fps=fps, features=features, root=root, use_videos=use_videos)
        if point != "after LeRobot's metadata, before rMuscle's":
            dataset.write_json_atomic(root / dataset.META_FILE, meta)
        for f in frames[:3]:
            ds.add_frame(f)
        if point == "while saving":
            dataset._journal_begin(root)
            info = json.loads((root / "meta" / "info.json").read_text())
            (root / "meta" / "info.json").write_text(json.dumps({**info, "total_episodes": 1}))
        raise _Killed

    monkeypatch.setattr(dataset, "append_episode", killed)
    with pytest.raises(_Killed):
        record(out, s)
    monkeypatch.setattr(dataset, "append_episode", real)
    summary = record(out, s, resume=True)
    assert summary.episodes == 2 and summary.recorded == 2 and finished_episodes(out) == 2
    assert len(load_calls(out).episodes()) == 2
