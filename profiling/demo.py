"""The main job behind `rmuscle demo`: the whole method on the embedded policy, end to end.

record reference episodes with the embedded policy → cluster them → profile ρp/ρn → build and
validate a task pack → serve it over websocket next to a dense server → run closed-loop
episodes through both → a table of success, calls, latency and speedup, in a report folder.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

Progress = Callable[[str, int, int], None]


def _episodes_through(url: str, task: str, bundle, episodes: int, seed: int, progress: Progress | None, label: str,
                      chunk_seconds: float):
    from builders.rollout import PolicyActor, run_episode
    from builders.workstation import StationConfig
    from runtime.client import WebsocketPolicy

    client = WebsocketPolicy(url)
    actor = PolicyActor(client, name=label)
    # The simulated robot executes instantly; a real one takes chunk/fps seconds per chunk, in which
    # the server's background work fills its window. This one takes chunk_seconds (not in call_ms).
    step_seconds = chunk_seconds / bundle.cfg.chunk_size
    cfg = StationConfig(task=task, image_size=bundle.cfg.vision.image_size, cameras=bundle.spec.cameras)
    results = []
    for e in range(episodes):
        results.append(run_episode(cfg, actor, seed + e, e % 4, bundle.cfg.chunk_size, keep_frames=False,
                                   on_step=lambda t: time.sleep(step_seconds)))
        if progress:
            progress(f"episodes via {label}", e + 1, episodes)
    client.close()
    return results


def _row(name: str, eps) -> dict:
    from profiling.sweep import wilson

    ms = [m for ep in eps for m in ep.call_ms[1:]] or [m for ep in eps for m in ep.call_ms]  # first call warms up
    wins = sum(ep.success for ep in eps)
    hits = [bool(i.get("rmuscle", {}).get("hit")) for ep in eps for i in ep.call_info]
    return {"method": name, "episodes": len(eps), "success_rate": wins / len(eps), "success_ci95": list(wilson(wins, len(eps))),
            # calls per successful episode, as the paper counts them; and over every episode
            "avg_calls": float(np.mean([ep.calls for ep in eps if ep.success])) if wins else None,
            "avg_calls_all": float(np.mean([ep.calls for ep in eps])), "latency_median_ms": float(np.median(ms)),
            "latency_p90_ms": float(np.percentile(ms, 90)), "hit_rate": float(np.mean(hits)) if hits else 0.0}


def run_demo(out: Path, task: str = "bottle_to_pad", episodes_per_region: int = 2, eval_episodes: int = 8,
             seed: int = 0, progress: Progress | None = None, chunk_seconds: float = 0.2, dtype: str = "auto") -> dict:
    from builders import cluster as clustering
    from builders.build_pack import build_pack
    from builders.record import RecordSettings, record
    from profiling.profile import profile, write
    from profiling.validate import validate
    from runtime.deploy import DeployConfig
    from runtime.pack import open_pack
    from runtime.policy import load_bundle
    from runtime.ratios import PRESETS
    from runtime.server import BackgroundServer, ServerConfig, build_server

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stage = lambda name: progress(name, 0, 1) if progress else None  # noqa: E731
    bundle = load_bundle("embedded", dtype=dtype)
    timings = {}

    def timed(name):
        timings[name] = time.perf_counter() - timed.last
        timed.last = time.perf_counter()

    timed.last = t0
    stage("recording reference episodes")
    settings = RecordSettings(task=task, policy="embedded", episodes_per_region=episodes_per_region, regions=4, seed=seed,
                              image_size=bundle.cfg.vision.image_size, cameras=bundle.spec.cameras,
                              n_action_steps=bundle.cfg.chunk_size, dtype=bundle.cfg.dtype)
    rec = record(out / "episodes", settings, overwrite=True,
                 on_episode_start=lambda i, n, r: progress("recording reference episodes", i, n) if progress else None)
    timed("record")
    stage("clustering")
    report, _, x, labels = clustering.analyse(out / "episodes")
    clustering.write_report(report, out / "clusters.json")
    clustering.plot(x, labels, report, out / "plots" / "clusters.png")
    timed("cluster")
    prof = profile(out / "episodes", bundle, max_calls=80, plots=out / "plots", on_progress=progress)
    write(prof, out / "profile.json")
    timed("profile")
    stage("building the pack")
    pack_summary = build_pack(out / "episodes", str(out / "pack.zarr"), bundle, preset="default", overwrite=True,
                              on_entry=lambda j, n: progress("building the pack", j + 1, n) if progress else None)
    timed("build_pack")
    stage("validating the pack")
    val = validate(str(out / "pack.zarr"), bundle)
    (out / "validation.json").write_text(json.dumps(val.as_dict(), indent=2))
    timed("validate")
    pack = open_pack(out / "pack.zarr")
    rows = []
    for name, deploy, packs in (("vanilla", DeployConfig(PRESETS["default"], dense=True), []),
                                ("rmuscle_default", DeployConfig(PRESETS["default"]), [pack])):
        srv = build_server(bundle, packs, deploy, ServerConfig(port=0))
        with BackgroundServer(srv) as bg:
            eps = _episodes_through(bg.url, task, bundle, eval_episodes, 90_000 + seed, progress, name, chunk_seconds)
        rows.append(_row(name, eps))
    timed("serve_and_evaluate")
    base = rows[0]["latency_median_ms"]
    for r in rows:
        r["speedup"] = base / r["latency_median_ms"]
    # The tiny model is too small for latency to mean much (per-op overheads dominate), so the
    # same two methods also replay a held-out episode's calls on the `bench` config.
    stage("bench-config replay")
    from profiling.evaluate import bench_latency

    bench = bench_latency(calls_per_episode=4, methods=("vanilla", "rmuscle_default"), episodes=1, dtype=bundle.cfg.dtype)
    for r in rows:
        r["bench_latency_ms"] = bench[r["method"]]["latency_ms"]
        r["bench_speedup"] = bench[r["method"]]["speedup"]
    timed("bench_replay")
    result = {"task": task, "report": str(out), "reference_episodes": rec.episodes, "reference_success": rec.successes / max(rec.recorded, 1),
              "pack_entries": pack_summary.entries, "clusters": report.k, "under_represented": report.under_represented,
              "profile": {"rho_p": prof["rho_p"], "rho_n": prof["rho_n"], "coverage_at_default": prof["coverage_at_default"]},
              "validation": {c.name: c.ok for c in val.checks}, "validation_warnings": val.warnings, "table": rows, "seconds": time.perf_counter() - t0,
              "stage_seconds": timings, "latency_note": "client-side round trip through the websocket server, tiny model",
              "chunk_seconds": chunk_seconds, "dtype": bundle.cfg.dtype, "dtype_reason": bundle.precision.reason}
    (out / "table.json").write_text(json.dumps(result, indent=2))
    (out / "table.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    lines = [f"# rMuscle demo — {r['task']}", "",
             f"{r['reference_episodes']} reference episodes ({100 * r['reference_success']:.0f} % successful), "
             f"{r['pack_entries']} pack entries, profile chose ρp = {r['profile']['rho_p']}, ρn = {r['profile']['rho_n']}.", "",
             "| method | success (95 % CI) | calls per success | median ms / call | p90 ms | speedup | cache hits | bench ms / call | bench speedup |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for row in r["table"]:
        lo, hi = row["success_ci95"]
        calls = "–" if row["avg_calls"] is None else f"{row['avg_calls']:.1f}"
        lines.append(f"| {row['method']} | {100 * row['success_rate']:.0f} % ({100 * lo:.0f}–{100 * hi:.0f}) | {calls} "
                     f"| {row['latency_median_ms']:.1f} | {row['latency_p90_ms']:.1f} | {row['speedup']:.2f}× | {100 * row['hit_rate']:.0f} % "
                     f"| {row['bench_latency_ms']:.0f} | {row['bench_speedup']:.2f}× |")
    lines += ["", "Latency columns: the tiny model's round trip through the websocket server (its per-call work is so",
              "small that the caches' bookkeeping outweighs what they save), and the same two methods replaying a held-out",
              "episode's calls on the `bench` config (real π0.5 layer widths, random weights).", "",
              "Validation: " + ", ".join(f"{k} {'pass' if v else 'FAIL'}" for k, v in r["validation"].items()), ""]
    lines += [f"- warning, {w}" for w in r.get("validation_warnings", [])] + ([""] if r.get("validation_warnings") else [])
    return "\n".join(lines)
