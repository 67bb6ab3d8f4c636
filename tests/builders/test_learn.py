"""`serve --pack-dir DIR --learn`: an instruction no pack serves runs dense, then its successful
episodes become a pack that serves it; failed builds leave the served version alone."""

from __future__ import annotations

import json
import urllib.request
from pathlib import Path

import pytest
from typer.testing import CliRunner

from builders.learn import Learner
from builders.rollout import PolicyActor, run_episode
from builders.serving import ServeOptions, assemble
from builders.workstation import StationConfig
from rmuscle_cli.main import app
from runtime.client import WebsocketPolicy
from runtime.server import BackgroundServer, ServerConfig

STATION = StationConfig(task="bottle_to_pad", image_size=56, cameras=("cam_high", "cam_wrist"))


def _episode(url: str, seed: int):
    client = WebsocketPolicy(url)  # one connection per episode, as openpi clients run them
    ep = run_episode(STATION, PolicyActor(client), seed, seed % 4, 10, keep_frames=False)
    client.end_episode(ep.success)
    client.close()
    return ep


def test_a_new_instruction_runs_dense_then_from_its_learned_pack(tmp_path):
    (tmp_path / "packs").mkdir()
    events = []
    serving = assemble(ServeOptions(pack_dir=tmp_path / "packs", learn=True), ServerConfig(port=0), on_learn=events.append)
    with BackgroundServer(serving.server) as bg:
        first = [_episode(bg.url, s) for s in (500, 501)]
        assert all(ep.success for ep in first)
        for ep in first:  # no pack serves the instruction yet
            assert {i["rmuscle"]["fallback"] for i in ep.call_info} == {"no pack serves this instruction"}
        serving.recorder.flush()
        assert serving.learner.idle.wait(300)
        assert [(e.version, e.ok) for e in events] == [(1, True)] and events[0].admitted == [0, 1]
        later = [_episode(bg.url, s) for s in (504, 505)]  # the same regions again
        packs = {i["rmuscle"]["pack"] for ep in later for i in ep.call_info}
        assert packs == {"move_the_bottle_to_the_pad@v1"}
        assert any(i["rmuscle"]["hit"] for ep in later for i in ep.call_info)
        with urllib.request.urlopen(f"http://127.0.0.1:{bg.server.bound_port}/healthz", timeout=10) as r:
            health = json.loads(r.read())
        assert health["packs"] == [{"id": "move_the_bottle_to_the_pad@v1", "version": 1, "in_service": True,
                                    "out_of_service": None}]
        assert health["learn"]["events"][0]["version"] == 1 and health["recording"]["episodes_written"] >= 2
        serving.recorder.flush()
        assert serving.learner.idle.wait(300)  # the later episodes may have grown it further
    serving.close()
    built = [e.version for e in events if e.version is not None]
    r = CliRunner().invoke(app, ["inspect", str(tmp_path / "packs" / "move_the_bottle_to_the_pad.v1.zarr"), "--json"])
    assert r.exit_code == 0 and [v["version"] for v in json.loads(r.stdout)["versions"]] == built == list(
        range(1, len(built) + 1))  # every version kept, each from the one before
    assert [v["parent"] for v in json.loads(r.stdout)["versions"]] == [None] + [
        f"move_the_bottle_to_the_pad@v{v}" for v in built[:-1]]


def test_a_failed_validation_keeps_the_served_version(tmp_path, monkeypatch):
    import builders.learn as learn
    from runtime.deploy import PackRegistry
    from runtime.recorder import RecordedEpisode

    calls = []

    def fake_run(args):
        calls.append(args[0])
        if args[0] == "build-pack":
            out = args[args.index("--out") + 1]
            Path(out).mkdir(parents=True)
            return 0, json.dumps({"admitted": [0, 1]}), ""
        return 1, json.dumps({"checks": [{"name": "fidelity", "ok": False}]}), "rmuscle: error: 1 check(s) failed"

    monkeypatch.setattr(learn, "_run", fake_run)
    registry = PackRegistry()
    learner = Learner(tmp_path, tmp_path / "rec", registry, ["--model", "embedded"], min_episodes=2)
    for e in (0, 1):
        learner.offer(RecordedEpisode(e, "move the bottle to the pad", True, 5, 0, 1.0))
    learner.offer(RecordedEpisode(2, "move the bottle to the pad", False, 5, 0, 1.0))  # failures are never admitted
    assert learner.idle.wait(60)
    learner.close()
    assert calls == ["build-pack", "validate"] and registry.packs() == []
    (event,) = learner.events
    assert not event.ok and "validation failed (fidelity)" in event.reason and event.candidates == [0, 1]
    assert not list(tmp_path.glob("*.zarr")) and not list((tmp_path / learn.CANDIDATES).iterdir())


def test_the_learner_is_idle_only_after_its_event_was_told(tmp_path, monkeypatch):
    """CI race: `idle` was set before `on_event` ran, so a waiter on idle could find no event yet."""
    import threading

    import builders.learn as learn
    from runtime.deploy import PackRegistry
    from runtime.recorder import RecordedEpisode

    monkeypatch.setattr(learn, "_run", lambda args: (1, "", "rmuscle: error: no"))
    telling, told = threading.Event(), threading.Event()
    learner = Learner(tmp_path, tmp_path / "rec", PackRegistry(), ["--model", "embedded"], min_episodes=1,
                      on_event=lambda e: (telling.set(), told.wait(60)))
    learner.offer(RecordedEpisode(0, "move the bottle to the pad", True, 5, 0, 1.0))
    assert telling.wait(60)
    assert not learner.idle.is_set()  # the event is being told: not idle yet
    told.set()
    assert learner.idle.wait(60) and len(learner.events) == 1
    learner.close()


@pytest.mark.parametrize("bad, expect", [({"learn": True}, "--learn writes new pack versions into a --pack-dir"),
                                         ({}, "give at least one --pack, a --pack-dir, or --dense")])
def test_learn_needs_a_pack_dir(bad, expect):
    from runtime.errors import BadInputError

    with pytest.raises(BadInputError, match=expect):
        assemble(ServeOptions(**bad), ServerConfig(port=0))


def test_a_damaged_pack_in_the_pack_dir_is_refused_and_the_others_still_serve(tmp_path):
    """Issue 32: one bad pack in a directory stopped every pack beside it."""
    from tests.conftest import expert_pack

    good = Path(expert_pack(tmp_path / "src", episodes_per_region=1).url)
    pack_dir = tmp_path / "packs"
    pack_dir.mkdir()
    good.rename(pack_dir / "good.zarr")
    (pack_dir / "broken.zarr").mkdir()
    (pack_dir / "broken.zarr" / "zarr.json").write_text("{}")
    serving = assemble(ServeOptions(pack_dir=pack_dir), ServerConfig(port=0))
    try:
        assert [p["id"] for p in serving.server.metadata()["packs"]] == ["bottle_to_pad@v1"]
        assert set(serving.refused) == {"broken.zarr"} and "not an rMuscle pack" in serving.refused["broken.zarr"]
        assert serving.server.health_fn()["packs_refused"] == serving.refused
    finally:
        serving.close()


@pytest.mark.parametrize("name, ok", [("bottle_to_pad", True), ("pick-cube_2", True), ("../escape", False),
                                      ("/etc/passwd", False), ("a/b", False), ("a\\b", False), ("..", False),
                                      (".hidden", False), ("x.v2", False), ("", False)])
def test_a_pack_task_is_a_name_never_a_path(name, ok):
    from runtime.pack import safe_task_name

    assert safe_task_name(name) is ok


@pytest.mark.parametrize("task", ["../escape", "/tmp/abs", "sub/dir"])
def test_a_pack_whose_task_is_a_path_is_refused_at_open(tmp_path, task):
    """Issue 32: served with --pack-dir D --learn, a pack whose task was `../escape` made the learner delete and
    write outside D; such a pack is refused before anything is served or written."""
    from runtime.pack import PackError, open_pack
    from tests.builders.test_pack_faults import _attrs
    from tests.conftest import expert_pack

    pack = Path(expert_pack(tmp_path, episodes_per_region=1).url)
    _attrs(pack, task=task)
    with pytest.raises(PackError, match="attribute task"):
        open_pack(pack)
    (tmp_path / "packs").mkdir()
    pack.rename(tmp_path / "packs" / "p.zarr")
    serving = assemble(ServeOptions(pack_dir=tmp_path / "packs", learn=True), ServerConfig(port=0))
    try:
        assert serving.server.metadata()["packs"] == [] and "attribute task" in serving.refused["p.zarr"]
    finally:
        serving.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eps", "packs"]  # nothing written beside the directory


def _learn_once(tmp_path, monkeypatch, pack_dir):
    import builders.learn as learn
    from runtime.deploy import PackRegistry
    from runtime.recorder import RecordedEpisode

    def fake_run(args):
        if args[0] == "build-pack":
            Path(args[args.index("--out") + 1]).mkdir(parents=True)
            return 0, json.dumps({"admitted": [0, 1]}), ""
        return 0, json.dumps({"checks": []}), ""

    monkeypatch.setattr(learn, "_run", fake_run)
    monkeypatch.setattr(learn, "open_pack", lambda p: pytest.fail(f"opened {p}"))  # nothing may be swapped in
    learner = Learner(pack_dir, tmp_path / "rec", PackRegistry(), ["--model", "embedded"], min_episodes=2)
    for e in (0, 1):
        learner.offer(RecordedEpisode(e, "move the bottle to the pad", True, 5, 0, 1.0))
    assert learner.idle.wait(60)
    learner.close()
    (event,) = learner.events
    return event


def test_the_learner_never_writes_through_a_symlink_out_of_its_directory(tmp_path, monkeypatch):
    pack_dir, outside = tmp_path / "packs", tmp_path / "outside"
    pack_dir.mkdir()
    outside.mkdir()
    (pack_dir / ".candidates").symlink_to(outside)
    event = _learn_once(tmp_path, monkeypatch, pack_dir)
    assert not event.ok and "outside the pack directory" in event.reason
    assert list(outside.iterdir()) == []


def test_the_learner_never_deletes_a_version_it_did_not_make(tmp_path, monkeypatch):
    pack_dir = tmp_path / "packs"
    theirs = pack_dir / "move_the_bottle_to_the_pad.v1.zarr"
    theirs.mkdir(parents=True)
    (theirs / "canary").write_text("keep")
    event = _learn_once(tmp_path, monkeypatch, pack_dir)
    assert not event.ok and "already exists" in event.reason
    assert (theirs / "canary").read_text() == "keep"
