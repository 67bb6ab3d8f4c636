"""End-to-end evaluation: every method over the same seeded episodes of each task family with
the embedded policy, plus per-call latency of each method on the `bench` config.

The tiny embedded model is too small for its latency to mean much, so latency and speedup are
measured again on `bench` (real per-layer widths, random weights): each method replays the calls
of held-out 224² three-camera episodes with its own decisions (retrieval, masks, reuse) against
a pack built from two other episodes of the task. Besides the seven methods, two ablations of
Default (only the Context Cache, only the Action Cache) show which cache costs what.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from profiling.baselines import METHODS, default_methods
from profiling.timing import machine, median

REFS_PER_REGION = 2  # reference episodes per workspace region (4 regions) in each family's pack


def reference_pack(task: str, bundle, root: Path, episodes_per_region: int = REFS_PER_REGION,
                   workstation: str = "synthetic") -> Path:
    """Reference executions of the policy itself → a pack (masks at Slow's ρn serve every preset)."""
    from builders.build_pack import build_pack
    from builders.record import RecordSettings, record
    from builders.workstation import station_config

    regions = station_config(workstation, task).regions
    record(root / f"{task}-refs", RecordSettings(task=task, policy=str(bundle.source), episodes_per_region=episodes_per_region,
                                                  regions=regions, seed=7, workstation=workstation, image_size=bundle.spec.image_size,
                                                  cameras=bundle.spec.cameras, n_action_steps=bundle.cfg.chunk_size,
                                                  dtype=bundle.cfg.dtype))
    build_pack(root / f"{task}-refs", str(root / f"{task}.zarr"), bundle, preset="slow")
    return root / f"{task}.zarr"


def pack_unit(cache: dict, task: str, model: str, dtype: str | None, root: str, refs_per_region: int,
              workstation: str) -> dict:
    """A task's reference pack as a unit: recorded and built afresh under `root` → its path and content digest."""
    from builders.units import worker_bundle
    from runtime.pack import open_pack

    bundle = worker_bundle(cache, model, dtype)
    root_path = Path(root)
    for left in (root_path / f"{task}-refs", root_path / f"{task}.zarr"):  # a try its worker died in
        shutil.rmtree(left, ignore_errors=True)
    path = reference_pack(task, bundle, root_path, episodes_per_region=refs_per_region, workstation=workstation)
    return {"pack": str(path), "content": open_pack(path).content_digest()}


def units_quality(tasks, episodes: int, methods, out: Path, refs_per_region: int = REFS_PER_REGION,
                  dtype: str | None = None, model: str = "embedded", workstation: str = "synthetic",
                  ray: str | None = None, resume: bool = False, workers: int | None = None,
                  on_progress: Callable | None = None, threads: int | None = None) -> tuple[dict, dict]:
    """Closed-loop success of `methods` with `model` run in `dtype` (None: as shipped), as units
    (builders/units.py) under `out`: first one reference pack per task, then one unit per (task, method,
    episode), each written as it ends, here or on Ray → (per-task table, each pack's digest). The episodes'
    seeds depend on neither model nor precision, so two precisions or two families pair episode by episode;
    the same table with or without Ray and for any number of workers; `resume` redoes only unfinished units."""
    from builders.units import Unit, load_args, run_units
    from profiling.sweep import episode_units, summarise_units

    out = Path(out).resolve()  # every worker reads the packs under it
    model = load_args(model, dtype)["model"]
    local: dict = {}  # what units run here load (the model), kept across this function's runs and the driver's own
    if not resume:
        for d in (out / "units", out / "work"):
            shutil.rmtree(d, ignore_errors=True)
    packs = run_units([Unit(f"pack-{t}", "profiling.evaluate:pack_unit",
                            {"task": t, "model": model, "dtype": dtype, "root": str(out / "work"),
                             "refs_per_region": refs_per_region, "workstation": workstation}, group=model)
                       for t in tasks], out / "units", ray, resume, on_progress, workers=workers, threads=threads,
                      cache=local)
    units = [u for t in tasks for u in episode_units(model, dtype, packs[f"pack-{t}"]["pack"], t, episodes, methods,
                                                     workstation=workstation,
                                                     calibrated=_driver_calibrations(local, model, dtype, packs[f"pack-{t}"]["pack"], methods))]
    results = run_units(units, out / "units", ray, resume, on_progress, workers=workers, threads=threads, cache=local)
    table = {t: {m: r.as_dict() for m, r in summarise_units(results, t, episodes, methods).items()} for t in tasks}
    return table, {t: packs[f"pack-{t}"]["content"] for t in tasks}


def _driver_calibrations(cache: dict, model: str, dtype: str | None, pack: str, methods) -> dict:
    """`profiling.sweep.calibrations` measured here, in the driver alone (nothing when the precision does not calibrate)."""
    from runtime.deploy import DeployConfig

    if dtype is not None and not DeployConfig().calibrating(dtype):
        return {}
    from builders.units import worker_bundle
    from profiling.sweep import calibrations
    from runtime.pack import open_pack

    return calibrations(worker_bundle(cache, model, dtype), open_pack(pack), methods)


def bench_latency(calls_per_episode: int = 8, methods=METHODS, episodes: int = 3, dtype: str | None = None,
                  config: str = "bench") -> dict:
    """Per-call latency of each method on `bench` (`xvla_bench` for X-VLA), replaying `episodes` held-out episodes.

    Every method replays each call before the next call is replayed (the order rotates per call),
    so a shared machine's load falls on all methods alike and each call is a paired comparison.
    Each episode builds its policies afresh (warm-up and NIRVANA's offline reference states
    untimed); after each call the method's background work finishes (the robot executes the
    chunk) before another method runs, so no method's work runs beside another's calls.
    Speedup: ratio of medians over every call, with a 95 % interval from resampling calls. `dtype`:
    the precision the calls run in (the pack is built in fp32 and serves either)."""
    from profiling.baselines import make_policy
    from profiling.bench_pack import bench_replay_setup

    methods = list(methods)
    d = Path(tempfile.mkdtemp(prefix="rmuscle-e2e-bench-"))
    try:
        bundle, pack, held = bench_replay_setup(d, calls_per_episode, preset="slow", held_out=episodes, config=config,
                                                dtype=dtype or "float32")
        make_policy("vanilla", bundle).infer(held[0][0], episode_start=True)  # the process's first call warms torch
        ms: dict[str, list[float]] = {m: [] for m in methods}
        phases: dict[str, dict[str, list[float]]] = {m: {"prefill_ms": [], "denoise_ms": []} for m in methods}
        hits: dict[str, list[bool]] = {m: [] for m in methods}
        for obs in held:
            policies = {m: make_policy(m, bundle, pack) for m in methods}
            try:
                for i, o in enumerate(obs):
                    for m in methods[i % len(methods):] + methods[: i % len(methods)]:
                        policy = policies[m]
                        r = policy.infer(o, episode_start=(i == 0))
                        timing = r["policy_timing"]
                        ms[m].append(timing["infer_ms"])
                        if "prefill_ms" in timing:  # every method's prefill: the whole ViT and the VLM
                            phases[m]["prefill_ms"].append(timing.get("vit_ms", 0.0) + timing["prefill_ms"])
                            phases[m]["denoise_ms"].append(timing["denoise_ms"])
                        hits[m].append(bool(r.get("rmuscle", {}).get("hit", False)))
                        policy.settle(60_000)  # the robot executes: queued reconstructions and gathers finish
            finally:
                for policy in policies.values():
                    policy.close()
        out = {m: {"latency_ms": median(ms[m]), "latency_p90_ms": float(np.percentile(ms[m], 90)),
                   "hit_rate": float(np.mean(hits[m])), "calls": len(ms[m]), "episodes": len(held),
                   **{k: median(v) for k, v in phases[m].items() if v}} for m in methods}
        # the pack the replay served from: what it stores per entry, what one entry takes reconstructed
        out["pack"] = {"entries": pack.num_entries, "stored_bytes_per_entry": pack.nbytes_stored() / pack.num_entries,
                       "entry_bytes_reconstructed_fp32": pack.entry_nbytes(4), "model_family": pack.family}
        base = np.asarray(ms["vanilla"])
        rng = np.random.default_rng(0)
        resamples = rng.integers(0, len(base), size=(1000, len(base)))  # the same calls for every method: paired
        for m in methods:
            out[m]["speedup"] = out["vanilla"]["latency_ms"] / out[m]["latency_ms"]
            mine = np.asarray(ms[m])
            boot = np.median(base[resamples], 1) / np.median(mine[resamples], 1)
            out[m]["speedup_ci95"] = [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]
        return out
    finally:
        shutil.rmtree(d, ignore_errors=True)


def pooled(per_task: dict) -> dict:
    """Every family's episodes together; with Vanilla run, each method's paired comparison to it."""
    from profiling.sweep import mcnemar, wilson

    out = {}
    for m in next(iter(per_task.values())):
        rs = [per_task[t][m] for t in per_task]
        n = sum(r["episodes"] for r in rs)
        won = [round(r["success_rate"] * r["episodes"]) for r in rs]
        wins = sum(won)
        out[m] = {"success_rate": wins / n, "success_ci95": list(wilson(wins, n)), "episodes": n,
                  # calls per successful episode, as the paper counts them; and over every episode
                  "avg_calls": sum(w * r["avg_calls"] for w, r in zip(won, rs) if w) / wins if wins else None,
                  "avg_calls_all": float(np.mean([r["avg_calls_all"] for r in rs])),
                  "stalls": sum(r.get("stalls", 0) for r in rs),
                  "tiny_latency_ms": float(np.mean([r["latency_ms"] for r in rs]))}
        if m != "vanilla" and all("vanilla" in per_task[t] and per_task[t][m].get("outcomes") for t in per_task):
            out[m]["vs_vanilla"] = mcnemar([o for t in per_task for o in per_task[t]["vanilla"]["outcomes"]],
                                           [o for t in per_task for o in per_task[t][m]["outcomes"]])
    return out


def run(quick: bool = False, tasks=None, episodes: int | None = None,
        methods=None, bench_episodes: int | None = None,
        refs_per_region: int = REFS_PER_REGION, dtype: str = "float32", config: str = "bench",
        workstation: str = "synthetic", model: str | None = None, out: Path | None = None, ray: str | None = None,
        resume: bool = False, workers: int | None = None, on_progress: Callable | None = None,
        threads: int | None = None) -> dict:
    """`config` names the latency config and so the family: "xvla_bench" gives the embedded X-VLA's closed-loop
    table, latency on `xvla_bench`. `workstation` "metaworld" runs the closed loop on Meta-World (by default the
    three MT10 tasks the shipped policy clears, builders.workstation.eval_tasks) with `model`, by default the family's
    policy trained there (`embedded-metaworld` for π0.5).

    The closed loop runs as units written under `out` (None: a scratch folder; resumable; `ray` runs them on a
    cluster, see `units_quality`); the latency replay then runs here alone, after every unit has ended."""
    t0 = time.perf_counter()
    from builders.workstation import eval_tasks
    from runtime.family import family_of_config_name

    default_tasks = eval_tasks(workstation)
    tasks = tuple(tasks) if tasks else (default_tasks[:1] if quick else default_tasks)
    episodes = episodes or (6 if quick else 50)
    family = family_of_config_name(config)
    model = model or family.embedded_for(workstation)  # the config's family's policy trained there, by default
    methods = tuple(methods) if methods else default_methods(family)
    scratch = Path(tempfile.mkdtemp(prefix="rmuscle-eval-")) if out is None else None
    try:
        per_task, digests = units_quality(tasks, episodes, methods, out or scratch, refs_per_region, dtype, model,
                                          workstation, ray, resume, workers, on_progress, threads)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    by_method = pooled(per_task)
    bench = bench_latency(4 if quick else 10, methods, episodes=bench_episodes or (1 if quick else 3), dtype=dtype,
                          config=config)
    bench["timed"] = "in the driver process alone, after the closed loop"
    for m, r in by_method.items():
        r["latency_ms"] = bench[m]["latency_ms"]  # the bench-config per-call latency
        r["speedup"] = bench[m]["speedup"]
        r["speedup_ci95"] = bench[m]["speedup_ci95"]
    return {"methods": by_method, "per_task": per_task, "bench": bench, "quick": quick, "tasks": list(tasks),
            "episodes_per_method_and_task": episodes, "reference_episodes_per_region": refs_per_region,
            "seconds": time.perf_counter() - t0, "machine": machine(), "dtype": dtype, "model": str(model),
            "bench_config": config, "workstation": workstation, "ray": ray, "pack_digests": digests}


def success_table(r: dict) -> dict:
    """What `run` gives that is a function of the seeds alone (no timing): the same with and without Ray."""
    keep = ("success_rate", "success_ci95", "episodes", "avg_calls", "avg_calls_all", "stalls", "outcomes", "hit_rate",
            "vs_vanilla")
    return {"methods": {m: {k: v[k] for k in keep if k in v} for m, v in r["methods"].items()},
            "per_task": {t: {m: {k: v[k] for k in keep if k in v} for m, v in ms.items()} for t, ms in r["per_task"].items()},
            "tasks": r["tasks"], "episodes_per_method_and_task": r["episodes_per_method_and_task"],
            "reference_episodes_per_region": r["reference_episodes_per_region"], "dtype": r["dtype"],
            "model": r["model"], "workstation": r["workstation"], "pack_digests": r.get("pack_digests")}


def _calls(v: float | None) -> str:
    return "–" if v is None else f"{v:.1f}"


def table(r: dict) -> list[tuple[str, str, str]]:
    rows = []
    for m, v in r["methods"].items():
        rows.append((m, f"{100 * v['success_rate']:.1f} % [{100 * v['success_ci95'][0]:.0f}–{100 * v['success_ci95'][1]:.0f}], "
                        f"{_calls(v['avg_calls'])} calls", f"bench {v['latency_ms']:.0f} ms, {v['speedup']:.2f}x"))
    return rows


def markdown(r: dict) -> str:
    lines = ["| method | success (95 % CI) | vs vanilla, same episodes: lost / gained (p) | calls (successes / all) "
             "| stalls | bench latency / call | speedup (95 % CI) |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for m, v in r["methods"].items():
        ci, vs = v.get("speedup_ci95"), v.get("vs_vanilla")
        paired = f"{vs['lost']} / {vs['gained']} ({vs['p_value']:.2g})" if vs else ""
        lines.append(f"| {m} | {100 * v['success_rate']:.1f} % ({100 * v['success_ci95'][0]:.0f}–{100 * v['success_ci95'][1]:.0f}) "
                     f"| {paired} "
                     f"| {_calls(v['avg_calls'])} / {v['avg_calls_all']:.1f} | {v['stalls']} | {v['latency_ms']:.0f} ms | {v['speedup']:.2f}×"
                     + (f" ({ci[0]:.2f}–{ci[1]:.2f})" if ci and m != "vanilla" else "") + " |")
    tasks = list(r.get("per_task", {}))
    if tasks:  # success per task family: the same seeded episodes for every method
        lines += ["", "| method | " + " | ".join(f"{t} (95 % CI)" for t in tasks) + " |", "| --- |" + " ---: |" * len(tasks)]
        for m in r["methods"]:
            cells = [r["per_task"][t][m] for t in tasks]
            lines.append(f"| {m} | " + " | ".join(f"{100 * c['success_rate']:.0f} % ({100 * c['success_ci95'][0]:.0f}–"
                                                   f"{100 * c['success_ci95'][1]:.0f}), {_calls(c['avg_calls'])} calls"
                                                   + (f" [hits {100 * c['hit_rate']:.0f} %]" if c.get("hit_rate") is not None else "")
                                                   for c in cells) + " |")
    return "\n".join(lines) + "\n"
