"""The supervised engine (issue 32): a job or a call that raises on a faulty entry marks that entry failed and
the thread goes on; a bug that still kills the thread fails every waiting and later call at once, and the
server says `failed` and stops instead of hanging; `submit` after `close` raises; `shutdown(wait=False)`
does not wait on a job in progress."""

from __future__ import annotations

import json
import threading
import urllib.request

import numpy as np
import pytest
import torch

from runtime import codec
from runtime.deploy import CachedPolicy, DeployConfig, Engine, EngineFailed
from runtime.errors import ServerFault
from runtime.policy import embedded_bundle
from runtime.ratios import PRESETS
from tests.conftest import expert_pack
from tests.runtime.test_deploy import _obs_of_entry


@pytest.fixture(scope="module")
def pack(tmp_path_factory):
    return expert_pack(tmp_path_factory.mktemp("engine_faults"), episodes_per_region=1)


def _engine(pack, threaded=True):
    return Engine(embedded_bundle(), DeployConfig(PRESETS["default"], t_avl_ms=1e9), [pack], threaded=threaded)


def test_a_gather_job_that_raises_marks_its_entry_failed_and_the_thread_goes_on(pack, monkeypatch):
    engine = _engine(pack)
    engine.settle(None)
    store = next(iter(engine.stores.values()))
    i = min(store.ready)

    def broken(entry, rho_n):
        raise IndexError("index 64 is out of bounds for dimension 0 with size 64")

    monkeypatch.setattr(engine.runner, "prepare", broken)
    engine.submit(engine.prefetch, store, [i]).result(30)  # as a call queues it, on the engine's thread
    assert engine.settle(30_000)
    assert i in store.failed and i not in store.ready and "IndexError" in store.state()["last_failure"]
    assert engine.failure is None and engine.submit(lambda: 7).result(10) == 7  # still serving
    engine.close()


def test_a_call_whose_entry_is_faulty_runs_dense_and_says_so(pack):
    policy = CachedPolicy(embedded_bundle(), [pack], DeployConfig(PRESETS["default"], t_avl_ms=1e9))
    policy.warm()
    store = next(iter(policy.engine.stores.values()))
    i = min(store.ready)
    store.ready[i].masks[0][1] = torch.full_like(store.ready[i].masks[0][1], 10_000)  # past the expert's neurons
    out = policy.infer(_obs_of_entry(pack, i), episode_start=True)
    r = out["rmuscle"]
    assert not r["hit"] and f"reference {i} is faulty" in r["fallback"] and out["actions"].shape == (10, 14)
    assert i in store.failed
    policy.close()


def test_a_dead_thread_fails_every_call_at_once_and_later_ones_too(pack, monkeypatch):
    engine = _engine(pack)
    engine.settle(None)
    gate, entered = threading.Event(), threading.Event()

    def blocked():
        entered.set()
        gate.wait(30)
        monkeypatch.setattr(engine, "_health", lambda: 1 / 0)  # a bug after this call: the thread dies

    engine.submit(blocked)
    assert entered.wait(30)
    waiting = engine.submit(lambda: "never")  # queued behind the blocked call
    gate.set()
    assert engine.dead.wait(30)
    with pytest.raises(EngineFailed, match="inference thread stopped: ZeroDivisionError"):
        waiting.result(10)
    with pytest.raises(EngineFailed):
        engine.submit(lambda: 1).result(1)  # failed at once, never queued
    assert engine.health()["status"] == "failed"
    engine.close()


def test_submit_after_close_raises_and_shutdown_without_wait_does_not_wait(pack):
    engine = _engine(pack)
    gate, entered = threading.Event(), threading.Event()
    engine.submit(lambda: (entered.set(), gate.wait(30)))
    assert entered.wait(30)
    engine.shutdown(wait=False)  # returns while the call is still running
    assert engine._thread.is_alive()
    with pytest.raises(RuntimeError, match="closed"):
        engine.submit(lambda: 1)
    gate.set()
    engine._thread.join(30)
    assert not engine._thread.is_alive()


def test_the_server_reports_a_dead_engine_and_stops(pack, monkeypatch):
    from websockets.sync.client import connect

    from runtime.observation import fake_observation
    from runtime.server import BackgroundServer, ServerConfig, build_server

    bundle = embedded_bundle()
    srv = build_server(bundle, [pack], DeployConfig(PRESETS["default"]), ServerConfig(port=0))
    engine = srv.runner
    bg = BackgroundServer(srv).__enter__()
    port = srv.bound_port
    ws = connect(bg.url, compression=None, max_size=None)
    ws.recv()  # metadata
    obs = fake_observation(bundle.spec, np.random.default_rng(0)).to_wire()
    ws.send(codec.packb(obs))
    assert not isinstance(ws.recv(), str)
    monkeypatch.setattr(engine, "_run_job", lambda: (_ for _ in ()).throw(RuntimeError("a bug")))
    with engine._cv:
        engine.jobs.append(("gather", None, 0))
        engine._cv.notify()
    assert engine.dead.wait(30)
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
        health = json.loads(r.read())
    assert health["status"] == "failed" and "RuntimeError: a bug" in health["failure"]
    ws.send(codec.packb(obs))
    reply = ws.recv()
    assert isinstance(reply, str) and reply.startswith("server error: the inference thread stopped")
    bg._thread.join(30)  # serve() returned by itself, raising ServerFault, instead of hanging
    assert not bg._thread.is_alive() and isinstance(bg.error, ServerFault)


@pytest.mark.parametrize("column", ["masks/indices", "entries/features"])
def test_serve_spot_checks_entries_swapped_between_each_other(pack, tmp_path, column):
    """Issue 32: two entries' masks (or features) swapped passes every checksum and range, and was served with
    other actions; `verify` rebuilds the sampled entries' masks from their stored inputs."""
    import shutil
    from pathlib import Path

    from runtime.errors import RMuscleError
    from runtime.pack import open_pack
    from tests.builders.test_pack_faults import _rewrite

    bad = tmp_path / "bad.zarr"
    shutil.copytree(Path(pack.url), bad)
    first = int(np.flatnonzero(pack.array("entries/initial"))[0])
    episode, step = pack.array("entries/episode"), pack.array("entries/step")
    other = int(np.flatnonzero((episode != episode[first]) & (step > 2))[0])

    def swap(a):
        a = a.copy()
        a[[first, other]] = a[[other, first]]
        return a

    _rewrite(bad, column, swap)
    bundle = embedded_bundle()
    with pytest.raises(RMuscleError, match=f"entry {first}'s stored masks are not what its stored inputs give"):
        Engine(bundle, DeployConfig(verify="sample"), [open_pack(bad)])
    Engine(bundle, DeployConfig(verify="none"), [open_pack(bad)])  # without the spot check it would serve
    Engine(bundle, DeployConfig(verify="full"), [pack])  # every intact entry rebuilds as stored
