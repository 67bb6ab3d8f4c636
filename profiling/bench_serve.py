"""Deploy runtime costs on the `bench` config: retrieval + cache management on the critical
path, reconstruction per entry, window memory, websocket protocol overhead, and what recording
every served call (`serve --record`) costs a call.

A pack is built from two recorded expert episodes (224², three cameras); the calls of a third
episode of the same task are replayed through `CachedPolicy` in-process and through the
websocket server with the same inputs.

`--load`: N = 1, 4, 8 concurrent unmodified openpi-client sessions (each its own process)
against one server, on `tiny` (the embedded policy) and `bench`: latency p50/p99, errors, hits,
server RSS at start and after 200 and 1000 connections opened and closed, and /healthz latency
while a long call runs.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from profiling.bench_pack import bench_replay_setup
from profiling.timing import machine, median


def run(quick: bool = False, load: bool = False, dtype: str = "float32") -> dict:
    if load:
        return run_load(quick, dtype)
    from runtime.client import WebsocketPolicy
    from runtime.deploy import CachedPolicy, DeployConfig
    from runtime.pi05.config import entry_nbytes
    from runtime.ratios import PRESETS
    from runtime.server import BackgroundServer, ServerConfig, build_server

    calls_per_ep = 4 if quick else 8
    d = Path(tempfile.mkdtemp(prefix="rmuscle-servebench-"))
    try:
        bundle, pack, (obs,) = bench_replay_setup(d, calls_per_ep, dtype=dtype)
        deploy = DeployConfig(PRESETS["default"], t_avl_ms=60_000)

        policy = CachedPolicy(bundle, [pack], deploy)
        policy.warm()
        t = time.perf_counter()
        entry = pack.reconstruct(bundle.model, 0)
        reconstruct_ms = 1e3 * (time.perf_counter() - t)
        gather_ms = policy.runner.prepare(entry, deploy.ratios.rho_n)
        entry_bytes = entry.nbytes()
        gathered_bytes = policy.runner.held_bytes(entry) - entry_bytes
        in_proc, overhead_frac, hits = [], [], 0
        for i, o in enumerate(obs):
            out = policy.infer(o, episode_start=(i == 0))
            r = out["rmuscle"]
            in_proc.append(out["policy_timing"]["infer_ms"])
            overhead_frac.append((r["retrieval_ms"] + r["manage_ms"]) / out["policy_timing"]["infer_ms"])
            hits += bool(r["hit"])
            policy.settle(30_000)  # the robot executes the chunk: let the window fill
        policy.close()
        # Protocol overhead: the same dense calls, in-process and through the websocket server,
        # interleaved so machine load hits both alike; plus the bare round trip of a trivial policy.
        dense_cfg = DeployConfig(PRESETS["default"], dense=True)
        dense_policy = CachedPolicy(bundle, [], dense_cfg)
        srv = build_server(bundle, [], dense_cfg, ServerConfig(port=0))
        dense_ms, ws_ms = [], []
        with BackgroundServer(srv) as bg:
            client = WebsocketPolicy(bg.url)
            for _ in range(1 if quick else 2):
                for o in obs:
                    t = time.perf_counter()
                    dense_policy.infer(o)
                    dense_ms.append(1e3 * (time.perf_counter() - t))
                    t = time.perf_counter()
                    client.infer(o)
                    ws_ms.append(1e3 * (time.perf_counter() - t))
            client.close()
        bare_ms = _bare_round_trip(bundle.spec, obs[0])
        record = _record_overhead(bundle, obs, d, repeats=1 if quick else 3)
        out = {
            "config": "bench", "calls": len(obs), "hits": hits,
            "critical_path_overhead_frac": float(np.median(overhead_frac)),
            "critical_path_overhead_frac_max": float(np.max(overhead_frac)),
            "reconstruct_ms": reconstruct_ms, "gather_ms": gather_ms,
            "entry_bytes": entry_bytes, "gathered_bytes_per_prepared_entry": gathered_bytes,
            "window_bytes": 20 * entry_bytes + 2 * gathered_bytes,
            "bytes_800_entries_reconstructed": 800 * entry_bytes,
            "entry_bytes_formula_fp32": entry_nbytes(bundle.cfg, 4),
            "cached_in_process_ms": median(in_proc), "in_process_ms": median(dense_ms), "ws_ms": median(ws_ms),
            "ws_overhead_ms": median([w - d for w, d in zip(ws_ms, dense_ms)]), "ws_bare_round_trip_ms": bare_ms,
            **record, "machine": machine(),
        }
        return out
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _record_overhead(bundle, obs, d: Path, repeats: int) -> dict:
    """What `serve --record` costs a call: dense `bench` calls through two servers, one recording,
    call by call in alternating order; each replayed episode is reported ended on the recording
    server, so its writer (LeRobot's image encoding and parquet) runs while the next episode's calls
    do. Also the inference-side cost alone: `Recorder.frame` on a call's observation and reply."""
    from runtime.client import WebsocketPolicy
    from runtime.deploy import DeployConfig
    from runtime.ratios import PRESETS
    from runtime.recorder import Recorder
    from runtime.server import BackgroundServer, ServerConfig, build_server

    dense = DeployConfig(PRESETS["default"], dense=True)
    recorder = Recorder(d / "recorded", bundle.spec, bundle.action_dim, bundle.cfg.chunk_size, {"model": "bench"})
    plain = build_server(bundle, [], dense, ServerConfig(port=0))
    recording = build_server(bundle, [], dense, ServerConfig(port=0), recorder=recorder)
    plain_ms, rec_ms = [], []
    with BackgroundServer(plain) as a, BackgroundServer(recording) as b:
        ca, cb = WebsocketPolicy(a.url), WebsocketPolicy(b.url)
        ca.infer(obs[0])
        cb.infer(obs[0])  # warm both; this call becomes a one-frame episode
        for rep in range(repeats):
            for i, o in enumerate(obs):
                pair = [(ca, plain_ms), (cb, rec_ms)]
                for client, sink in (pair if (rep * len(obs) + i) % 2 == 0 else pair[::-1]):
                    t = time.perf_counter()
                    client.infer(o)
                    sink.append(1e3 * (time.perf_counter() - t))
            cb.end_episode(True)  # written by the recorder's thread during the next episode's calls
        ca.close()
        cb.close()
    recorder.close()
    reply = {"actions": np.zeros((bundle.cfg.chunk_size, bundle.action_dim), np.float32), "rmuscle": {},
             "policy_timing": {"infer_ms": 0.0}}
    probe = Recorder(d / "probe", bundle.spec, bundle.action_dim, bundle.cfg.chunk_size, {"model": "bench"})
    frame_ms = []
    for o in obs * 4:
        t = time.perf_counter()
        probe.frame("session", o, reply)
        frame_ms.append(1e3 * (time.perf_counter() - t))
    probe._open.clear()  # nothing to write
    probe.close()
    diffs = [r - p for r, p in zip(rec_ms, plain_ms)]
    return {"record_overhead_ms": median(diffs), "record_overhead_frac": median(diffs) / median(plain_ms),
            "record_calls": len(diffs), "record_plain_ms": median(plain_ms), "record_recorded_ms": median(rec_ms),
            "record_frame_ms": median(frame_ms), "record_episodes_written": recorder.health()["episodes_written"]}


def _bare_round_trip(spec, obs, n: int = 30) -> float:
    """Median round trip of one observation through the server with a policy that does nothing."""
    from runtime.client import WebsocketPolicy
    from runtime.server import BackgroundServer, PolicyServer, ServerConfig

    class Noop:
        def infer(self, o, episode_start=False):
            return {"actions": np.zeros((50, 14), np.float32), "policy_timing": {"infer_ms": 0.0}}

    srv = PolicyServer(lambda: Noop(), {"observation_spec": spec.as_dict(), "_spec": spec}, ServerConfig(port=0))
    with BackgroundServer(srv) as bg:
        c = WebsocketPolicy(bg.url)
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            c.infer(obs)
            ts.append(1e3 * (time.perf_counter() - t))
        c.close()
    return median(ts)


def table(r: dict) -> list[tuple[str, str, str]]:
    if "load" in r:
        return load_table(r)
    return [
        ("retrieval + window management / call", f"{100 * r['critical_path_overhead_frac']:.2f} %", f"max {100 * r['critical_path_overhead_frac_max']:.2f} %"),
        ("reconstruction per entry", f"{r['reconstruct_ms']:.0f} ms", f"+ gather {r['gather_ms']:.0f} ms"),
        ("window of 20 entries", f"{r['window_bytes'] / 1e6:.1f} MB", f"800: {r['bytes_800_entries_reconstructed'] / 1e9:.2f} GB"),
        ("dense call in-process / websocket", f"{r['in_process_ms']:.0f} / {r['ws_ms']:.0f} ms", f"overhead {r['ws_overhead_ms']:.1f} ms"),
        ("bare protocol round trip (3 × 224² images)", f"{r['ws_bare_round_trip_ms']:.1f} ms", ""),
        ("cached call in-process", f"{r['cached_in_process_ms']:.0f} ms", ""),
        ("cache hits", f"{r['hits']} / {r['calls']}", ""),
        ("serve --record: paired cost per dense call", f"{r['record_overhead_ms']:.1f} ms",
         f"{100 * r['record_overhead_frac']:.2f} % of {r['record_plain_ms']:.0f} ms; Recorder.frame {r['record_frame_ms']:.3f} ms"),
    ]


# ----------------------------------------------------------------------------- --load
LOAD_SESSIONS = (1, 4, 8)


def run_load(quick: bool = False, dtype: str = "float32") -> dict:
    client_py = _client_python()
    d = Path(tempfile.mkdtemp(prefix="rmuscle-loadbench-"))
    try:
        out = {"load": {}, "client": f"openpi-client ({client_py})", "machine": machine()}
        out["load"]["tiny"] = _load_config("tiny", d / "tiny", client_py, calls=50 if quick else 200,
                                          connections=(50, 200) if quick else (200, 1000), dtype=dtype)
        out["load"]["bench"] = _load_config("bench", d / "bench", client_py, calls=6 if quick else 20,
                                           connections=None, dtype=dtype)
        return out
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _client_python() -> str:
    """An interpreter with openpi-client: this one, or the checkout's .venv-client (as the tests use)."""
    import importlib.util
    import sys

    if importlib.util.find_spec("openpi_client") is not None:
        return sys.executable
    venv = Path(__file__).resolve().parent.parent / ".venv-client" / "bin" / "python"
    if venv.exists():
        return str(venv)
    from runtime.errors import BadInputError

    raise BadInputError("serve --load drives real openpi-client sessions: pip install openpi-client here, or make "
                        ".venv-client (python -m venv .venv-client && .venv-client/bin/pip install openpi-client)")


def _tiny_setup(root: Path, dtype: str = "float32"):
    """The embedded policy, a pack from expert episodes in all four regions, and other seeds' calls."""
    from builders.build_pack import build_pack
    from builders.episodes import load_calls
    from builders.record import RecordSettings, record
    from runtime.observation import Observation
    from runtime.pack import open_pack
    from runtime.policy import embedded_bundle, with_precision

    record(root / "refs", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=4, n_action_steps=5))
    record(root / "held", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=4, n_action_steps=5, seed=1))
    bundle = with_precision(embedded_bundle(), dtype)
    build_pack(root / "refs", str(root / "pack.zarr"), bundle)
    calls = load_calls(root / "held").calls
    return bundle, open_pack(root / "pack.zarr"), [Observation(c.images, c.state, c.task) for c in calls]


def _write_calls(obs: list, d: Path) -> Path:
    """The replayed observations as the client reads them: calls.npz (arrays) + calls.json (keys, prompts)."""
    d.mkdir(parents=True, exist_ok=True)
    arrays, manifest = {}, []
    for i, o in enumerate(obs):
        call = {}
        for k, v in o.to_wire().items():
            if isinstance(v, np.ndarray):
                arrays[name := f"a{len(arrays)}"] = v
                call[k] = name
            else:
                call[k] = v
        manifest.append(call)
    np.savez(d / "calls.npz", **arrays)
    (d / "calls.json").write_text(json.dumps({"calls": manifest}))
    return d


def _rss_mb() -> float | None:
    """This process's resident memory (the server runs in it; the clients are other processes)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _load_config(name: str, root: Path, client_py: str, calls: int, connections, dtype: str = "float32") -> dict:
    import gc
    import subprocess

    from runtime.deploy import DeployConfig
    from runtime.server import BackgroundServer, ServerConfig, build_server

    if name == "tiny":
        bundle, pack, obs = _tiny_setup(root, dtype)
    else:
        bundle, pack, episodes = bench_replay_setup(root, 8, dtype=dtype)
        obs = [o for ep in episodes for o in ep]
    calls_dir = _write_calls(obs, root / "calls")
    srv = build_server(bundle, [pack], DeployConfig(), ServerConfig(port=0, max_sessions=max(LOAD_SESSIONS)))
    script = str(Path(__file__).with_name("load_client.py"))
    res: dict = {"replayed_calls": len(obs), "calls_per_session": calls, "sessions": {}}
    with BackgroundServer(srv) as bg:
        port = str(bg.server.bound_port)
        for n in LOAD_SESSIONS:
            go = root / f"go-{n}"
            procs = [subprocess.Popen([client_py, script, "127.0.0.1", port, str(calls_dir), "--calls", str(calls),
                                       "--go", str(go)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                     for _ in range(n)]
            _wait_sessions(bg, n, procs)
            t = time.perf_counter()
            go.touch()
            outs = [_finish(p) for p in procs]
            wall = time.perf_counter() - t
            ms = [x for o in outs for x in o["ms"]]
            res["sessions"][str(n)] = {
                "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                "calls": len(ms), "errors": sum(o["errors"] for o in outs), "hits": sum(o["hits"] for o in outs),
                "calls_per_s": len(ms) / wall, "first_error": next((o["first_error"] for o in outs if o["first_error"]), None)}
        res["healthz_during_call_ms"] = _healthz_during_call(bg, obs[0])
        if connections:
            res["fuzz"] = _fuzz(bg, obs[0], 1033)
        if connections:
            gc.collect()
            rss = {"start": _rss_mb()}
            done = 0
            for target in connections:
                r = _finish(subprocess.Popen([client_py, script, "127.0.0.1", port, str(calls_dir), "--connections",
                                              str(target - done)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
                res.setdefault("churn_errors", 0)
                res["churn_errors"] += r["errors"]
                done = target
                _wait_sessions(bg, 0, [])
                gc.collect()
                rss[str(target)] = _rss_mb()
            res["rss_mb"] = rss
            res["rss_growth_frac"] = (rss[str(connections[-1])] - rss["start"]) / rss["start"] if rss["start"] else None
        health = _get_healthz(bg)[1]
        res["server"] = {"sessions_after": health["sessions"], "cache_bytes": health["cache"]["bytes"],
                         "memory_cap_bytes": health["cache"]["memory_cap_bytes"], "errors": health["errors"]}
    return res


def _finish(proc) -> dict:
    stdout, stderr = proc.communicate(timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"load client failed ({proc.returncode}): {stderr[-2000:]}")
    return json.loads(stdout.strip().splitlines()[-1])


def _get_healthz(bg) -> tuple[float, dict]:
    import urllib.request

    t = time.perf_counter()
    with urllib.request.urlopen(f"http://127.0.0.1:{bg.server.bound_port}/healthz", timeout=60) as r:
        body = json.loads(r.read())
    return 1e3 * (time.perf_counter() - t), body


def _wait_sessions(bg, n: int, procs, timeout_s: float = 600) -> None:
    """Until `n` connections are open (the clients have connected), or none when n is 0."""
    deadline = time.monotonic() + timeout_s
    while bg.server.stats.active != n:
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"load client exited early: {p.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{bg.server.stats.active} of {n} load sessions connected after {timeout_s:.0f} s")
        time.sleep(0.01)


def _healthz_during_call(bg, obs) -> dict:
    """/healthz read repeatedly while one dense call runs on the inference thread."""
    import threading

    from runtime.client import WebsocketPolicy

    client = WebsocketPolicy(bg.url)
    client.infer(obs)  # warm
    t = threading.Thread(target=client.infer, args=(obs,))
    t0 = time.perf_counter()
    t.start()
    ms = []
    while t.is_alive():
        dt, _ = _get_healthz(bg)
        if t.is_alive():
            ms.append(dt)
        time.sleep(0.02)
    call_ms = 1e3 * (time.perf_counter() - t0)
    t.join()
    client.close()
    return {"reads": len(ms), "median": median(ms) if ms else None, "max": max(ms) if ms else None, "call_ms": call_ms}


def _fuzz(bg, obs, n: int) -> dict:
    """`n` mutated frames through one connection: error frames, accepted calls, crashes (the connection
    or the server lost), the server's RSS before and after."""
    from websockets.sync.client import connect

    from profiling.fuzz import mutate
    from runtime import codec

    rng = np.random.default_rng(0)
    good = codec.packb(obs.to_wire())
    rss0 = _rss_mb()
    errors = accepted = crashes = 0
    ws = connect(bg.url, compression=None, max_size=None)
    ws.recv()
    for i in range(n):
        try:
            ws.send(mutate(good, rng, i))
            reply = ws.recv(timeout=120)
        except Exception:  # noqa: BLE001 - a dropped connection is a crash here; reconnect and go on
            crashes += 1
            ws = connect(bg.url, compression=None, max_size=None)
            ws.recv()
            continue
        if isinstance(reply, str):
            errors += 1
            crashes += not reply.startswith("bad request: ")  # an internal error is a bug
        else:
            accepted += 1
    ws.send(good)
    alive = not isinstance(ws.recv(timeout=120), str)
    ws.close()
    return {"frames": n, "error_frames": errors, "accepted": accepted, "crashes": crashes, "serves_after": alive,
            "rss_before_mb": rss0, "rss_after_mb": _rss_mb()}


def load_table(r: dict) -> list[tuple[str, str, str]]:
    rows = []
    for cfg, res in r["load"].items():
        for n, s in res["sessions"].items():
            rows.append((f"{cfg}: {n} session(s) × {res['calls_per_session']} calls",
                         f"p50 {s['p50_ms']:.0f} / p99 {s['p99_ms']:.0f} ms",
                         f"errors {s['errors']}, hits {s['hits']}/{s['calls']}, {s['calls_per_s']:.1f} calls/s"))
        h = res["healthz_during_call_ms"]
        rows.append((f"{cfg}: /healthz during a {h['call_ms']:.0f} ms call", f"median {h['median'] or 0:.1f} ms",
                     f"max {h['max'] or 0:.1f} ms over {h['reads']} reads"))
        if "fuzz" in res:
            f = res["fuzz"]
            rows.append((f"{cfg}: fuzz, {f['frames']} mutated frames", f"{f['error_frames']} error frames, {f['accepted']} accepted",
                         f"crashes {f['crashes']}; RSS {f['rss_before_mb']:.0f} → {f['rss_after_mb']:.0f} MB"))
        if "rss_mb" in res:
            rss = res["rss_mb"]
            rows.append((f"{cfg}: server RSS at start / after connections", " / ".join(f"{v:.0f}" for v in rss.values()) + " MB",
                         f"{', '.join(rss)}; growth {100 * res['rss_growth_frac']:.1f} %"))
    return rows
