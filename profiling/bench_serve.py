"""Deploy runtime costs on the `bench` config: retrieval + cache management on the critical
path, reconstruction per entry, window memory, websocket protocol overhead, and what recording
every served call (`serve --record`) costs a call.

A pack is built from two recorded expert episodes (224², three cameras); the calls of a third
episode of the same task are replayed through `CachedPolicy` in-process and through the
websocket server with the same inputs.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from profiling.bench_pack import bench_replay_setup
from profiling.timing import machine, median


def run(quick: bool = False) -> dict:
    from runtime.client import WebsocketPolicy
    from runtime.deploy import CachedPolicy, DeployConfig
    from runtime.ratios import PRESETS, entry_nbytes
    from runtime.server import BackgroundServer, ServerConfig, build_server

    calls_per_ep = 4 if quick else 8
    d = Path(tempfile.mkdtemp(prefix="rmuscle-servebench-"))
    try:
        bundle, pack, (obs,) = bench_replay_setup(d, calls_per_ep)
        deploy = DeployConfig(PRESETS["default"], t_avl_ms=60_000)

        policy = CachedPolicy(bundle, [pack], deploy)
        policy.warm()
        t = time.perf_counter()
        entry = pack.reconstruct(bundle.model, 0)
        reconstruct_ms = 1e3 * (time.perf_counter() - t)
        gather_ms = policy.cached.prepare(entry, deploy.ratios.rho_n)
        from runtime.deploy import _entry_bytes

        entry_bytes = _entry_bytes(entry)
        from runtime.deploy import _gathered_bytes

        gathered_bytes = _gathered_bytes(entry)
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
