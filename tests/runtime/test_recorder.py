"""`serve --record`: served calls become LeRobot episodes with the robot's outcomes; a pack is built
from the recording alone; bad input, a full disk and a SIGKILL leave a dataset LeRobot opens."""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from builders.serving import ServeOptions, assemble
from runtime import codec
from runtime.errors import BadInputError
from runtime.observation import fake_observation
from runtime.policy import embedded_bundle
from runtime.server import BackgroundServer, ServerConfig

ROOT = Path(__file__).resolve().parents[2]


def _connect(url):
    from websockets.sync.client import connect

    ws = connect(url, compression=None, max_size=None)
    return ws, codec.unpackb(ws.recv())


def _ask(ws, d):
    ws.send(codec.packb(d))
    reply = ws.recv()
    return reply if isinstance(reply, str) else codec.unpackb(reply)


def _obs(seed, size=None, **extra):
    o = fake_observation(embedded_bundle().spec, np.random.default_rng(seed), size=size).to_wire()
    return {**o, **extra}


def _episodes(root):
    """(frames, outcome) per recorded episode, read back with LeRobot's own API."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("x/y", root=root)
    t = ds.hf_dataset.with_format("numpy", columns=["episode_index", "rmuscle.success", "rmuscle.call"])[:]
    ep = np.asarray(t["episode_index"]).reshape(-1)
    outcome = np.asarray(t["rmuscle.success"]).reshape(-1)
    return [(int((ep == e).sum()), int(outcome[ep == e][0])) for e in range(ds.meta.total_episodes)]


@pytest.fixture
def recording(tmp_path):
    serving = assemble(ServeOptions(dense=True, record=tmp_path / "served"), ServerConfig(port=0))
    with BackgroundServer(serving.server) as bg:
        yield bg, serving, tmp_path / "served"
    serving.close()


def test_episodes_begin_and_end_as_the_robot_says(recording):
    bg, serving, root = recording
    ws, meta = _connect(bg.url)
    assert meta["recording"] == {"dataset": "served"} and "episode_end" in meta["episode_protocol"]
    assert set(meta["observation_forms"]) == {"openpi_flat", "openpi_nested", "lerobot"}
    for i in range(3):
        assert _ask(ws, _obs(i, size=(48, 64)))["rmuscle"]["recording"] == "recorded"  # native frames kept
    ack = _ask(ws, {"episode_end": {"success": True}})  # alone: an acknowledgement, no actions
    assert ack["episode_end"] == {"success": True, "frames": 3, "recorded": True} and "actions" not in ack
    _ask(ws, _obs(3, size=(48, 64), episode_start=True))
    _ask(ws, _obs(4, size=(48, 64)))
    reply = _ask(ws, _obs(5, size=(48, 64), episode_end={"success": False}))  # beside an observation: the last call
    assert reply["actions"].shape == (10, 14)
    _ask(ws, _obs(6, size=(48, 64)))
    ws.close()  # a closed connection ends its episode: outcome unknown
    ws, _ = _connect(bg.url)
    _ask(ws, _obs(7, size=(48, 64)))
    _ask(ws, _obs(8, size=(48, 64), episode_start=True))  # a new start ends the open one
    ws.close()
    # every connection's clean-up has ended its episode (outcome unknown); then every queued episode is written
    assert bg.server.stats.wait_for(lambda s: s.ended == s.connections, 60)
    serving.recorder.flush()
    assert _episodes(root) == [(3, 1), (3, 0), (1, -1), (1, -1), (1, -1)]
    from builders.episodes import load_calls

    calls = load_calls(root, spec=embedded_bundle().spec)
    assert calls.episodes() == [0] and calls.calls[0].images["cam_high"].shape == (48, 64, 3)  # the success only
    assert any("without an outcome left out" in n for n in calls.notes)


def test_bad_reports_and_changing_frames_are_answered_and_serving_goes_on(recording):
    bg, serving, root = recording
    ws, _ = _connect(bg.url)
    for bad in ({"episode_end": {"success": "yes"}}, {"episode_end": True}, _obs(0, episode_start=[1, 2])):
        reply = _ask(ws, bad)
        assert isinstance(reply, str) and reply.startswith("bad request: ") and "\n" not in reply
    _ask(ws, _obs(1, size=(48, 64)))
    reply = _ask(ws, _obs(2, size=(40, 40)))
    assert reply["actions"].shape == (10, 14) and "changed size" in reply["rmuscle"]["recording"]
    _ask(ws, {"episode_end": {"success": True}})  # the broken episode is dropped, not half-written
    _ask(ws, _obs(3, size=(48, 64), episode_start=True))
    _ask(ws, {"episode_end": {"success": True}})
    ws.close()
    serving.recorder.flush()
    assert serving.recorder.health()["episodes_dropped"] == 1 and _episodes(root) == [(1, 1)]


def test_a_full_disk_loses_that_episode_only(recording, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    bg, serving, root = recording
    ws, _ = _connect(bg.url)
    _ask(ws, _obs(0))
    _ask(ws, {"episode_end": {"success": True}})
    serving.recorder.flush()
    real = LeRobotDataset.save_episode

    def full(self, *a, **k):  # half a file, then no space left
        (Path(self.root) / "data" / "chunk-000" / "file-009.parquet").write_bytes(b"PAR1 half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(LeRobotDataset, "save_episode", full)
    _ask(ws, _obs(1))
    _ask(ws, {"episode_end": {"success": True}})
    serving.recorder.flush()
    monkeypatch.setattr(LeRobotDataset, "save_episode", real)
    health = serving.recorder.health()
    assert health["write_errors"] == 1 and "No space left" in health["last_error"]
    assert not (root / "data" / "chunk-000" / "file-009.parquet").exists()
    _ask(ws, _obs(2))  # still serving, and recording again
    _ask(ws, {"episode_end": {"success": False}})
    ws.close()
    serving.recorder.flush()
    assert _episodes(root) == [(1, 1), (1, 0)]


def test_record_into_a_dataset_of_another_schema_is_refused(tmp_path):
    from builders.record import RecordSettings, record

    record(tmp_path / "sim", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=1))
    with pytest.raises(BadInputError, match=r"--record .* holds a dataset of another schema .*record into a new directory"):
        assemble(ServeOptions(dense=True, record=tmp_path / "sim"), ServerConfig(port=0))
    (tmp_path / "file").write_text("x")
    with pytest.raises(BadInputError, match="exists and is not a LeRobotDataset"):
        assemble(ServeOptions(dense=True, record=tmp_path / "file"), ServerConfig(port=0))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthz(port: int, proc) -> dict:
    deadline = time.monotonic() + 120
    while True:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "serve did not answer /healthz"
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                return json.loads(r.read())
        except OSError:
            time.sleep(0.2)


def _recording_server(tmp_path):
    """`serve --dense --record tmp_path/rec` in its own process, up, and a connection to it → (process, websocket, port)."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "rmuscle_cli.main", "serve", "--dense", "--record",
                             str(tmp_path / "rec"), "--port", str(port)], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        _wait_healthz(port, proc)
        return proc, _connect(f"ws://127.0.0.1:{port}")[0], port
    except BaseException:
        proc.kill()
        raise


def test_a_sigkill_loses_only_the_episode_in_progress(tmp_path):
    proc, ws, port = _recording_server(tmp_path)
    try:
        for e in range(2):
            _ask(ws, _obs(e, episode_start=True))
            _ask(ws, _obs(e + 10))
            assert _ask(ws, {"episode_end": {"success": True}})["episode_end"]["recorded"]  # acknowledged once on disk
        assert _wait_healthz(port, proc)["recording"]["episodes_written"] == 2
        _ask(ws, _obs(5, episode_start=True))  # the episode in progress
    finally:
        proc.kill()
        proc.wait(30)
    assert _episodes(tmp_path / "rec") == [(2, 1), (2, 1)]  # LeRobot opens it as it was left


def test_a_pack_from_the_recording_alone_gives_hits(tmp_path, client_python):
    """The README's loop: an unmodified openpi-client drives the workstation through `serve --dense
    --record`; build-pack reads that recording alone; a second run through the pack gets hits."""
    py = client_python
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    port = _free_port()
    serve = subprocess.Popen([sys.executable, "-m", "rmuscle_cli.main", "serve", "--dense", "--record",
                              str(tmp_path / "served"), "--port", str(port)], cwd=tmp_path, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True, env=env)
    try:
        _wait_healthz(port, serve)
        r = subprocess.run([str(py), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1", str(port),
                            "bottle_to_pad", "40", "--episodes", "4", "--report", "--native", "112x112"],
                           capture_output=True, text=True, timeout=600, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        first = json.loads(r.stdout.strip().splitlines()[-1])
        assert [a["recorded"] for a in first["acks"]] == [True] * 4 and not any(any(e["hits"]) for e in first["episodes"])
    finally:
        serve.send_signal(signal.SIGINT)
        serve.wait(60)
    assert serve.returncode == 0
    from typer.testing import CliRunner

    from rmuscle_cli.main import app

    out = CliRunner().invoke(app, ["build-pack", str(tmp_path / "served"), "--out", str(tmp_path / "pack.zarr"), "--json"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["episodes"] == sum(e["success"] for e in first["episodes"])
    from builders.episodes import load_calls

    assert load_calls(tmp_path / "served").calls[0].images["cam_high"].shape == (112, 112, 3)  # kept native
    serving = assemble(ServeOptions(packs=[str(tmp_path / "pack.zarr")]), ServerConfig(port=0))
    with BackgroundServer(serving.server) as bg:
        r = subprocess.run([str(py), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1",
                            str(bg.server.bound_port), "bottle_to_pad", "40", "--episodes", "4", "--native", "112x112",
                            "--chunk-seconds", "0.2"], capture_output=True, text=True, timeout=600, env=env)
    serving.close()
    assert r.returncode == 0, r.stderr[-2000:]
    second = json.loads(r.stdout.strip().splitlines()[-1])
    assert sum(sum(e["hits"]) for e in second["episodes"]) > 0  # the same scenes, now served from the pack


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT while ignored", "SIGTERM"])
def test_serve_stops_cleanly_on_a_signal(tmp_path, sig):
    """`kill`/`docker stop` (SIGTERM), and Ctrl-C even where serve was started with SIGINT ignored (a
    background job of a non-interactive shell): exit 0, the recording's episode written."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "rmuscle_cli.main", "serve", "--dense", "--record",
                             str(tmp_path / "rec"), "--port", str(port)], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        _wait_healthz(port, proc)
        ws, _ = _connect(f"ws://127.0.0.1:{port}")
        _ask(ws, _obs(0, episode_start=True))
        _ask(ws, _obs(1))
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert _episodes(tmp_path / "rec") == [(2, -1)]  # the episode in progress, flushed at shutdown, outcome unknown


@pytest.mark.parametrize("delay_s", [0.0, 0.3])
def test_a_sigkill_right_after_the_acknowledgement_loses_nothing_acknowledged(tmp_path, delay_s):
    """`recorded: true` means on disk as LeRobot reads it: a SIGKILL at once (or shortly) after two
    acknowledgements leaves both episodes (issue 32: with the ack sent on queueing, both were lost)."""
    proc, ws, port = _recording_server(tmp_path)
    try:
        acks = []
        for e in range(2):
            _ask(ws, _obs(e, episode_start=True))
            _ask(ws, _obs(e + 10))
            acks.append(_ask(ws, {"episode_end": {"success": e == 0}})["episode_end"])
        assert [a["recorded"] for a in acks] == [True, True]
        if delay_s:
            time.sleep(delay_s)
    finally:
        proc.kill()
        proc.wait(30)
    assert _episodes(tmp_path / "rec") == [(2, 1), (2, 0)]


def test_a_failed_write_is_not_acknowledged(recording, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    bg, serving, root = recording
    ws, _ = _connect(bg.url)

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(LeRobotDataset, "save_episode", full)
    _ask(ws, _obs(1))
    assert _ask(ws, {"episode_end": {"success": True}})["episode_end"]["recorded"] is False
    assert _ask(ws, {"episode_end": {"success": True}})["episode_end"] == {"success": True, "frames": 0, "recorded": False}
    ws.close()
