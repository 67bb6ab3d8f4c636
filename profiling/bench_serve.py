"""Deploy runtime costs on the `bench` config: retrieval + cache management on the critical
path, reconstruction per entry, window memory, and websocket protocol overhead.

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
            "machine": machine(),
        }
        return out
    finally:
        shutil.rmtree(d, ignore_errors=True)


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
    ]
