"""The policy server: an unmodified openpi-client end to end, and hostile input on loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest

from runtime import codec
from runtime.deploy import DeployConfig
from runtime.observation import fake_observation
from runtime.policy import PolicyBase, embedded_bundle
from runtime.ratios import PRESETS
from runtime.server import BackgroundServer, PolicyServer, ServerConfig, build_server
from profiling.fuzz import mutate
from tests.conftest import expert_pack

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def pack(tmp_path_factory):
    return expert_pack(tmp_path_factory.mktemp("srv"), episodes_per_region=1)


@pytest.fixture(scope="module")
def server(pack):
    bundle = embedded_bundle()
    srv = build_server(bundle, [pack], DeployConfig(PRESETS["default"]), ServerConfig(port=0, max_frame_bytes=1 << 20))
    with BackgroundServer(srv) as bg:
        yield bg, bundle


def _connect(url, **kw):
    from websockets.sync.client import connect

    ws = connect(url, compression=None, max_size=None, **kw)
    meta = codec.unpackb(ws.recv())
    return ws, meta


def _valid(bundle, seed=0):
    return fake_observation(bundle.spec, np.random.default_rng(seed), prompt="move the bottle to the pad").to_wire()


def test_unmodified_openpi_client_runs_an_episode(server, client_python):
    bg, _ = server
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([str(client_python), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1",
                        str(bg.server.bound_port), "bottle_to_pad", "2"], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["calls"] >= 2 and out["shapes"] == [[10, 14]]  # a successful episode may end after a few calls
    assert out["steps"] > (out["calls"] - 1) * 10  # each call's chunk was executed
    assert {"observation_spec", "action_spec", "packs", "cache"} <= set(out["metadata_keys"])
    assert "infer_ms" in out["server_timing"] and {"prefill_ms", "denoise_ms"} <= set(out["policy_timing"])
    assert any(ref is not None for ref in out["refs"])  # the cache was used


def test_metadata_spec_builds_a_valid_observation(server):
    bg, bundle = server
    ws, meta = _connect(bg.url)
    spec = meta["observation_spec"]
    obs = {}
    for key, s in spec.items():
        obs[key] = "move the bottle to the pad" if s["dtype"] == "string" else np.zeros(s["shape"], dtype=s["dtype"])
    ws.send(codec.packb(obs))
    reply = codec.unpackb(ws.recv())
    assert reply["actions"].shape == tuple(meta["action_spec"]["shape"]) and reply["actions"].dtype == np.float32
    assert {"pack", "reference", "cosine", "rows_recomputed", "neurons_used", "fallback"} <= set(reply["rmuscle"])
    ws.close()


def test_healthz_reports_cache_state(server):
    bg, _ = server
    with urllib.request.urlopen(f"http://127.0.0.1:{bg.server.bound_port}/healthz", timeout=10) as r:
        body = json.loads(r.read())
    assert r.status == 200 and body["status"] == "ok" and body["packs"] and "hit_rate" in body and "cache" in body


def _frame(d: dict) -> bytes:
    return msgpack.packb(d)


def _hostile(bundle):
    good = _valid(bundle)
    img_key = next(k for k in good if k.startswith("observation/images/"))
    wrong_shape = dict(good)
    wrong_shape[img_key] = np.zeros((10, 10), np.uint8)  # any size is accepted, but 3 channels
    wrong_dtype = dict(good)
    wrong_dtype[img_key] = good[img_key].astype(np.float32)
    nan_state = dict(good)
    nan_state["observation/state"] = np.full(14, np.nan, np.float32)
    missing = {k: v for k, v in good.items() if k != "observation/state"}
    arr = {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}
    lying = {b"__ndarray__": True, b"data": b"\x00" * 3, b"dtype": "<f4", b"shape": [14]}
    long_dtype = {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "A" * 2029, b"shape": [1]}
    huge_state = {**good, "observation/state": np.full(14, 1e300)}  # finite in float64, inf in float32
    array_start = {**good, "episode_start": np.array([1, 0])}
    long_prompt = {**good, "prompt": "pick " * 20_000}
    return {
        "attacker text in a dtype": (_frame({"observation/state": long_dtype}), "unknown dtype 'AAAA"),
        "float64 state beyond float32": (codec.packb(huge_state), "NaN or inf (or values beyond float32)"),
        "episode_start as an array": (codec.packb(array_start), "episode_start must be true or false"),
        "episode_end not a map": (codec.packb({**good, "episode_end": 5}), "episode_end must be a map"),
        "a 100 kB prompt": (codec.packb(long_prompt), "exceeds the 4096-character limit"),
        "malformed msgpack": (b"\xc1\xff\x00", "not valid msgpack"),
        "text frame": ("hello", "binary msgpack"),
        "missing keys": (codec.packb(missing), "missing keys ['observation/state']"),
        "wrong image shape": (codec.packb(wrong_shape), "must be uint8 [H, W, 3] or [3, H, W], got uint8 (10, 10)"),
        "wrong image dtype": (codec.packb(wrong_dtype), "must be uint8 [H, W, 3] or [3, H, W], got float32 (56, 56, 3)"),
        "object dtype": (_frame({"observation/state": arr}), "dtype object is not accepted"),
        "lying size": (_frame({"observation/state": lying}), "carries 3 bytes"),
        "NaN state": (codec.packb(nan_state), "NaN or inf"),
        "not a map": (msgpack.packb([1, 2, 3]), "must be a map"),
        "oversized frame": (b"\x00" * (1 << 20) + b"\x00" * 10, "exceeds the 1048576-byte limit"),
    }


def test_hostile_input_gets_one_line_error_frames(server):
    bg, bundle = server
    ws, _ = _connect(bg.url)
    for name, (frame, expect) in _hostile(bundle).items():
        ws.send(frame)
        reply = ws.recv()
        assert isinstance(reply, str), name
        assert expect in reply and "\n" not in reply and "Traceback" not in reply, (name, reply)
        assert len(reply) <= len("bad request: ") + 300 and "A" * 100 not in reply, name  # never echoes much input
    ws.send(codec.packb(_valid(bundle)))  # the same connection still serves
    assert codec.unpackb(ws.recv())["actions"].shape == (10, 14)
    ws.close()


def test_client_vanishing_mid_call_and_the_next_client(server):
    bg, bundle = server
    ws, _ = _connect(bg.url)
    ws.send(codec.packb(_valid(bundle)))
    ws.close()  # gone before the reply
    ws2, _ = _connect(bg.url)
    ws2.send(codec.packb(_valid(bundle, 1)))
    assert codec.unpackb(ws2.recv())["actions"].shape == (10, 14)
    ws2.close()


def test_fuzz_mutated_messages_server_keeps_serving(server):
    bg, bundle = server
    rng = np.random.default_rng(0)
    good = bytearray(codec.packb(_valid(bundle)))
    ws, _ = _connect(bg.url)
    answered = errors = 0
    for i in range(1000):  # each reply within its recv timeout: the server never hangs on a mutated message
        ws.send(mutate(bytes(good), rng, i))
        reply = ws.recv(timeout=30)
        answered += 1
        errors += isinstance(reply, str)
        if isinstance(reply, str):
            assert "Traceback" not in reply and "\n" not in reply and reply.startswith("bad request: ")
        else:  # a mutation that stayed a valid observation (e.g. flipped pixel bytes) gets actions
            assert codec.unpackb(reply)["actions"].shape == (10, 14)
    assert answered == 1000 and errors > 500
    ws.send(codec.packb(_valid(bundle)))
    assert codec.unpackb(ws.recv())["actions"].shape == (10, 14)
    ws.close()


def test_several_clients_at_once(server):
    bg, bundle = server
    results, failures = [], []

    def client(k):
        try:
            ws, _ = _connect(bg.url)
            for j in range(3):
                ws.send(codec.packb(_valid(bundle, 10 * k + j)))
                results.append(codec.unpackb(ws.recv())["actions"].shape)
            ws.close()
        except Exception as exc:  # noqa: BLE001
            failures.append(repr(exc))

    threads = [threading.Thread(target=client, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not failures and results == [(10, 14)] * 12


class _WhereCalled(PolicyBase):
    threads: set = set()

    def infer(self, obs, episode_start=False):
        _WhereCalled.threads.add(threading.get_ident())
        return {"actions": np.zeros((10, 14), np.float32), "policy_timing": {"infer_ms": 0.0}}


def test_every_call_of_every_session_runs_on_one_thread():
    # one thread running torch, not one per executor thread (their OpenMP teams slow each other)
    bundle = embedded_bundle()
    meta = {"observation_spec": bundle.spec.as_dict(), "_spec": bundle.spec}
    srv = PolicyServer(lambda: _WhereCalled(), meta, ServerConfig(port=0))
    with BackgroundServer(srv) as bg:
        clients = [_connect(bg.url)[0] for _ in range(3)]
        for _ in range(3):
            for ws in clients:  # each reply read before the next request: calls never overlap
                ws.send(codec.packb(_valid(bundle)))
                assert codec.unpackb(ws.recv(timeout=10))["actions"].shape == (10, 14)
        for ws in clients:
            ws.close()
    assert len(_WhereCalled.threads) == 1 and threading.get_ident() not in _WhereCalled.threads


class _Blocking(PolicyBase):
    """A call that lasts until the test lets it end."""

    entered, release = threading.Event(), threading.Event()

    def infer(self, obs, episode_start=False):
        _Blocking.entered.set()
        assert _Blocking.release.wait(60)
        return {"actions": np.zeros((10, 14), np.float32), "policy_timing": {"infer_ms": 0.0}}


def test_a_long_call_does_not_freeze_health_or_new_connections():
    bundle = embedded_bundle()
    meta = {"observation_spec": bundle.spec.as_dict(), "_spec": bundle.spec}
    srv = PolicyServer(lambda: _Blocking(), meta, ServerConfig(port=0))
    _Blocking.entered.clear()
    _Blocking.release.clear()
    with BackgroundServer(srv) as bg:
        ws, _ = _connect(bg.url)
        ws.send(codec.packb(_valid(bundle)))
        assert _Blocking.entered.wait(30)  # the call is in flight, and stays so until released
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{bg.server.bound_port}/healthz", timeout=10) as r:
                assert r.status == 200 and json.loads(r.read())["connections"] == 1
            ws2, meta2 = _connect(bg.url)  # a new connection gets its metadata meanwhile
            assert "observation_spec" in meta2 and not _Blocking.release.is_set()
        finally:
            _Blocking.release.set()
        assert codec.unpackb(ws.recv(timeout=30))["actions"].shape == (10, 14)
        ws.close()
        ws2.close()


def test_api_key_is_checked_and_required_off_loopback():
    from websockets.exceptions import InvalidStatus

    from runtime.errors import BadInputError

    with pytest.raises(BadInputError, match=r"pass --api-key KEY"):
        ServerConfig(host="0.0.0.0")
    bundle = embedded_bundle()
    meta = {"observation_spec": bundle.spec.as_dict(), "_spec": bundle.spec}
    srv = PolicyServer(lambda: _WhereCalled(), meta, ServerConfig(port=0, api_key="s3cret"))
    with BackgroundServer(srv) as bg:
        with pytest.raises(InvalidStatus, match="401"):
            _connect(bg.url)
        with pytest.raises(InvalidStatus, match="401"):
            _connect(bg.url, additional_headers={"Authorization": "Api-Key wrong"})
        ws, meta = _connect(bg.url, additional_headers={"Authorization": "Api-Key s3cret"})
        assert "observation_spec" in meta
        ws.close()
        url = f"http://127.0.0.1:{bg.server.bound_port}/healthz"
        with urllib.request.urlopen(url, timeout=10) as r:  # without the key: alive, and nothing else
            assert json.loads(r.read()) == {"status": "ok"}
        req = urllib.request.Request(url, headers={"Authorization": "Api-Key s3cret"})
        with urllib.request.urlopen(req, timeout=10) as r:
            assert {"status", "calls", "errors", "connections"} <= set(json.loads(r.read()))


def test_the_api_key_comes_from_a_file_or_the_environment(tmp_path):
    from typer.testing import CliRunner

    from rmuscle_cli.main import app
    from rmuscle_cli.options import api_key_from

    key = tmp_path / "key"
    key.write_text("s3cret\n")
    assert api_key_from(None, key) == "s3cret" and api_key_from("k", None) == "k"
    (tmp_path / "empty").write_text("")
    r = CliRunner().invoke(app, ["serve", "--dense", "--api-key-file", str(tmp_path / "empty")])
    assert r.exit_code == 2 and "is empty; put the key on its first line" in r.stderr
    r = CliRunner().invoke(app, ["serve", "--dense", "--api-key-file", str(key)], env={"RMUSCLE_API_KEY": "k"})
    assert r.exit_code == 2 and "exclude each other" in r.stderr  # the variable was read


def test_metadata_names_the_model_never_its_path():
    from runtime.server import _name_only

    assert _name_only("/home/me/ckpts/pi05_pick") == "pi05_pick" and _name_only("embedded") == "embedded"


def test_serve_cli_bad_input():
    from typer.testing import CliRunner

    from rmuscle_cli.main import app

    r = CliRunner().invoke(app, ["serve"])
    assert r.exit_code == 2 and "give at least one --pack, a --pack-dir, or --dense" in r.stderr
    r = CliRunner().invoke(app, ["serve", "--dense", "--host", "0.0.0.0"])
    assert r.exit_code == 2 and "--api-key" in r.stderr


@pytest.fixture(scope="module")
def fast_stack_pack(tmp_path_factory):
    from builders.build_pack import build_pack
    from builders.record import RecordSettings, record
    from runtime.pack import open_pack

    root = tmp_path_factory.mktemp("stack")
    record(root / "eps", RecordSettings(task="stack_blocks", episodes_per_region=1, regions=4, n_action_steps=5))
    build_pack(root / "eps", str(root / "stack.zarr"), preset="fast")
    return open_pack(root / "stack.zarr")


def test_each_pack_is_served_at_the_ratios_it_was_built_with(pack, fast_stack_pack):
    bundle = embedded_bundle()
    srv = build_server(bundle, [pack, fast_stack_pack], DeployConfig(), ServerConfig(port=0))
    default, fast = {"rho_p": 0.4, "rho_n": 0.5}, {"rho_p": 0.2, "rho_n": 0.25}
    assert [(p["ratios"], p["ratios_source"]) for p in srv.metadata()["packs"]] == [(default, "pack"), (fast, "pack")]
    assert srv.metadata()["ratios"] is None  # they differ: each pack's entry says its own
    with BackgroundServer(srv) as bg:
        ws, meta = _connect(bg.url)
        assert [p["ratios"] for p in meta["packs"]] == [default, fast]
        for prompt, want in (("move the bottle to the pad", default), ("stack the red block on the blue block", fast)):
            obs = fake_observation(bundle.spec, np.random.default_rng(0), prompt=prompt).to_wire()
            obs["episode_start"] = True
            ws.send(codec.packb(obs))
            assert codec.unpackb(ws.recv())["rmuscle"]["ratios"] == want, prompt
        ws.close()


def test_a_preset_above_a_packs_rho_n_is_refused_naming_its_own_ratios(pack, fast_stack_pack):
    from typer.testing import CliRunner

    from rmuscle_cli.main import app
    from runtime.errors import CacheEntryError

    bundle = embedded_bundle()
    with pytest.raises(CacheEntryError, match=r"rho_n 0.5 \(preset default\) exceeds the 0.25 .*"
                                              r"\(its ratios: rho_p 0.2, rho_n 0.25\)"):
        build_server(bundle, [pack, fast_stack_pack], DeployConfig(PRESETS["default"], ratios_source="preset default"),
                     ServerConfig(port=0))
    r = CliRunner().invoke(app, ["serve", "--pack", fast_stack_pack.url, "--preset", "default", "--port", "0"])
    assert r.exit_code == 2 and "(its ratios: rho_p 0.2, rho_n 0.25)" in r.stderr and "Traceback" not in r.stderr
    srv = build_server(bundle, [pack, fast_stack_pack], DeployConfig(PRESETS["fast"], ratios_source="preset fast"),
                       ServerConfig(port=0))
    assert srv.metadata()["ratios"] == {"rho_p": 0.2, "rho_n": 0.25}
    assert {p["ratios_source"] for p in srv.metadata()["packs"]} == {"preset fast"}


def test_sessions_calling_at_once_get_no_error_and_leave_nothing_held(pack):
    """Six robots at once, 30 calls each, windows sliding and entries reconstructed between calls,
    /healthz read meanwhile: every reply has actions, and closing the connections releases every window."""
    bundle = embedded_bundle()
    srv = build_server(bundle, [pack], DeployConfig(PRESETS["default"]), ServerConfig(port=0))
    errors, replies = [], []
    with BackgroundServer(srv) as bg:
        def robot(k):
            try:
                ws, _ = _connect(bg.url)
                for j in range(30):
                    obs = _valid(bundle, 100 * k + j)
                    obs["episode_start"] = j % 10 == 0
                    ws.send(codec.packb(obs))
                    reply = ws.recv(timeout=120)
                    (errors if isinstance(reply, str) else replies).append(reply)
                ws.close()
            except Exception as exc:  # noqa: BLE001
                errors.append(repr(exc))

        threads = [threading.Thread(target=robot, args=(k,)) for k in range(6)]
        for t in threads:
            t.start()
        for _ in range(20):
            with urllib.request.urlopen(f"http://127.0.0.1:{bg.server.bound_port}/healthz", timeout=30) as r:
                assert r.status == 200
        for t in threads:
            t.join(600)
        # every connection's clean-up (its policy closed on the engine) done: the health snapshot is as of that close
        assert bg.server.stats.wait_for(lambda s: s.ended == s.connections, 60), "sessions were not closed"
        health = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{bg.server.bound_port}/healthz", timeout=30).read())
    assert errors == [] and len(replies) == 180
    (store,) = health["cache"]["stores"].values()
    assert store["held"] == 0 and store["ready"] == store["pinned"]  # closed sessions keep nothing resident



def test_a_connection_beyond_max_sessions_is_refused_and_the_open_ones_keep_working(pack):
    from websockets.exceptions import InvalidStatus

    bundle = embedded_bundle()
    srv = build_server(bundle, [pack], DeployConfig(PRESETS["default"]), ServerConfig(port=0, max_sessions=2))
    with BackgroundServer(srv) as bg:
        open_ = [_connect(bg.url)[0] for _ in range(2)]
        for k, ws in enumerate(open_):
            ws.send(codec.packb({**_valid(bundle, k), "episode_start": True}))
            assert not isinstance(ws.recv(timeout=120), str)
        with pytest.raises(InvalidStatus) as refused:
            _connect(bg.url)
        assert refused.value.response.status_code == 503
        body = refused.value.response.body.decode()
        assert body.count("\n") == 1 and "--max-sessions 2" in body
        with urllib.request.urlopen(f"http://127.0.0.1:{bg.server.bound_port}/healthz", timeout=30) as r:
            health = json.loads(r.read())  # health checks are never refused
        assert health["sessions"] == 2 and [s["calls"] for s in health["live_sessions"]] == [1, 1]
        for ws in open_:  # the sessions already open are unaffected
            ws.send(codec.packb(_valid(bundle, 9)))
            assert not isinstance(ws.recv(timeout=120), str)
        open_[0].close()
        assert bg.server.stats.wait_for(lambda s: s.active <= 1, 60), "the closed connection was not counted out"
        ws, _ = _connect(bg.url)  # a freed place is taken again
        ws.close()
        open_[1].close()


def test_serving_a_pack_built_for_another_model_is_bad_input(pack, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from rmuscle_cli.main import app

    other = tmp_path / "other.zarr"
    shutil.copytree(pack.url, other)
    meta = json.loads((other / "zarr.json").read_text())
    meta["attributes"]["model_fingerprint"] = "0123456789abcdef"
    (other / "zarr.json").write_text(json.dumps(meta))
    r = CliRunner().invoke(app, ["serve", "--pack", str(other), "--port", "0"])
    assert r.exit_code == 2 and "was built for model 0123456789abcdef" in r.stderr and r.stderr.count("\n") == 1


def test_serve_calibrate_on_reports_each_packs_calibration_and_off_reports_none(pack):
    from builders.serving import ServeOptions, assemble

    metas = {}
    for mode in ("on", "off", "auto"):  # auto: off in the suite's float32
        serving = assemble(ServeOptions(packs=[str(pack.url)], calibrate=mode), ServerConfig(port=0))
        metas[mode] = serving.server.metadata()["packs"][0]["calibration"]
        serving.close()
    c = metas["on"]
    assert (c["rho_p"], c["rho_n"]) == (0.4, 0.5)
    for phase in ("context", "action"):
        assert c[phase]["cached_ms"] > 0 and c[phase]["dense_ms"] > 0
        assert c[phase]["on"] == (c[phase]["cached_ms"] < c[phase]["dense_ms"])
    assert metas["off"] is None and metas["auto"] is None


def test_a_client_stalled_mid_frame_loses_its_session_to_the_ping_timeout():
    """Issue 32: half a frame and silence held a session for ever (pings were off), so 8 such clients took every
    session. A client stalled mid-frame cannot answer a ping: the ping timeout closes it and frees its session."""
    from websockets.exceptions import ConnectionClosed

    bundle = embedded_bundle()
    meta = {"observation_spec": bundle.spec.as_dict(), "_spec": bundle.spec}
    srv = PolicyServer(lambda: _WhereCalled(), meta, ServerConfig(port=0, max_sessions=1, ping_interval_s=0.2,
                                                                  ping_timeout_s=0.2))
    with BackgroundServer(srv) as bg:
        ws, _ = _connect(bg.url)
        frame = codec.packb(_valid(bundle))
        header = b"\x82\xff" + len(frame).to_bytes(8, "big") + b"\0\0\0\0"  # a masked binary frame, mask key 0
        ws.socket.sendall(header + frame[: len(frame) // 2])  # half of it, then nothing
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=30)  # the server closed it
        assert srv.stats.wait_for(lambda s: s.active == 0, 30)  # its handler's clean-up runs just after the close
        ws2, meta2 = _connect(bg.url)  # the one session is free again
        ws2.send(codec.packb(_valid(bundle)))
        assert codec.unpackb(ws2.recv(timeout=10))["actions"].shape == (10, 14)
        ws2.close()


def test_a_map_of_a_million_keys_is_refused_from_its_header():
    big = msgpack.packb({f"k{i}": 0 for i in range(1_000_000)})
    with pytest.raises(codec.CodecError, match="not valid msgpack"):
        codec.unpackb(big)
    with pytest.raises(codec.CodecError):
        codec.unpackb(msgpack.packb(list(range(100_000))))


def test_serve_port_0_prints_the_port_it_bound():
    """Issue 32: `serve --port 0` printed ws://127.0.0.1:0 instead of the port the kernel gave it."""
    import re
    import signal

    proc = subprocess.Popen([sys.executable, "-m", "rmuscle_cli.main", "serve", "--dense", "--port", "0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    found, port = threading.Event(), []

    def read():
        for line in proc.stderr:
            m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            if m and not found.is_set():
                port.append(int(m.group(1)))
                found.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert found.wait(120), "no startup line"
        assert port[0] != 0
        with urllib.request.urlopen(f"http://127.0.0.1:{port[0]}/healthz", timeout=10) as r:
            assert json.loads(r.read())["status"] == "ok"
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)


def test_a_burst_of_handshakes_admits_exactly_max_sessions_in_every_round():
    """Issue 35: 20 robots connecting at once against --max-sessions 4: exactly 4 are admitted and the others
    refused with 503, in each of three rounds (the places freed between rounds are taken again)."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    bundle = embedded_bundle()
    meta = {"observation_spec": bundle.spec.as_dict(), "_spec": bundle.spec}
    srv = PolicyServer(lambda: _WhereCalled(), meta, ServerConfig(port=0, max_sessions=4))
    with BackgroundServer(srv) as bg:
        for _ in range(3):
            start = threading.Barrier(20)
            admitted, refused, other = [], [], []

            def robot():
                start.wait(30)
                try:
                    admitted.append(connect(bg.url, compression=None, max_size=None, open_timeout=60))
                except InvalidStatus as exc:
                    refused.append(exc.response.status_code)
                except Exception as exc:  # noqa: BLE001
                    other.append(repr(exc))

            threads = [threading.Thread(target=robot) for _ in range(20)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(120)
            assert other == [] and len(admitted) == 4 and refused == [503] * 16
            for ws in admitted:
                ws.close()
            assert srv.stats.wait_for(lambda s: s.ended == s.connections, 60)
