"""Scaling out (builders/units.py): wall time of the same evaluation slice and the same profile sweep in
one process and on a local Ray instance with 1, 2 and 4 workers (4 on a 2-core box is oversubscribed:
it shows the scheduling, not a speedup), the overhead per unit, and from those an estimate of the
full evaluation's closed loop on a 16-node cluster. The tables must agree across every run; the
benchmark checks it.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from profiling.timing import machine

TASK = "bottle_to_pad"
SLICE_METHODS = ("vanilla", "rmuscle_default")
WORKERS = (1, 2, 4)
FULL_EVAL_UNITS = 3 * 10 * 50  # tasks × methods (with the ablations) × episodes: the default full evaluation
CLUSTER = (16, 2)  # nodes × cores each: this machine's, sixteen times


def _timed(fn) -> tuple[float, object]:
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def _slice(episodes: int, ray: str | None, workers: int | None, pack: str, threads: int | None) -> tuple[float, dict]:
    from builders.units import run_units
    from profiling.sweep import episode_units, summarise_units

    units = episode_units("embedded", "float32", pack, TASK, episodes, SLICE_METHODS)
    secs, done = _timed(lambda: run_units(units, None, ray, workers=workers, threads=threads))
    table = {m: r.outcomes for m, r in summarise_units(done, TASK, episodes, SLICE_METHODS).items()}
    return secs, table


def _sweep(d: Path, dataset: Path, episodes: int, ray: str | None, workers: int | None, name: str,
           threads: int | None) -> tuple[float, dict]:
    from profiling.profile import profile

    work = d / f"sweep-{name}"
    secs, prof = _timed(lambda: profile(dataset, "embedded", max_calls=40, sweep_episodes=episodes, fidelity_calls=4,
                                        dtype="float32", work=work, ray=ray, workers=workers, threads=threads))
    shutil.rmtree(work, ignore_errors=True)
    return secs, {"rho": (prof["rho_p"], prof["rho_n"]), "fidelity": prof["fidelity"],
                  "outcomes": {m: r["outcomes"] for m, r in prof["sweep"]["methods"].items()}}


def run(quick: bool = False) -> dict:
    """Every run in float32 on one thread per unit (the tables are compared bit for bit), besides one local run
    on this process's own threads, what a user without Ray gets, timed only."""
    from builders.record import RecordSettings, record
    from builders.units import connect, default_threads
    from profiling.evaluate import reference_pack
    from runtime.policy import load_bundle

    episodes = 4 if quick else 20
    sweep_episodes = 1 if quick else 3
    own = default_threads()
    d = Path(tempfile.mkdtemp(prefix="rmuscle-scale-"))
    try:
        bundle = load_bundle("embedded", dtype="float32")
        pack_s, pack = _timed(lambda: str(reference_pack(TASK, bundle, d, episodes_per_region=1)))
        dataset = d / "profiled"
        record(dataset, RecordSettings(task=TASK, episodes_per_region=1, seed=3, image_size=bundle.spec.image_size,
                                       cameras=bundle.spec.cameras))  # expert demonstrations
        init_s, ray = _timed(lambda: connect("auto", num_cpus=max(WORKERS)))  # 4 on 2 cores: oversubscribed
        units = episodes * len(SLICE_METHODS)
        slice_runs, sweep_runs = {}, {}
        slice_runs["here"], here = _slice(episodes, None, None, pack, 1)
        slice_runs[f"here_{own}_threads"], _ = _slice(episodes, None, None, pack, own)
        for w in WORKERS:
            slice_runs[f"ray_{w}"], table = _slice(episodes, "auto", w, pack, 1)
            if table != here:
                raise AssertionError(f"the evaluation slice on {w} Ray workers differs from the local run")
        sweep_runs["here"], sweep_here = _sweep(d, dataset, sweep_episodes, None, None, "here", 1)
        sweep_runs[f"here_{own}_threads"], _ = _sweep(d, dataset, sweep_episodes, None, None, "own", own)
        for w in WORKERS:
            sweep_runs[f"ray_{w}"], got = _sweep(d, dataset, sweep_episodes, "auto", w, f"ray{w}", 1)
            if got != sweep_here:
                raise AssertionError(f"the profile sweep on {w} Ray workers differs from the local run")
        cpus = int(ray.cluster_resources().get("CPU", 1))
        ray.shutdown()
    finally:
        shutil.rmtree(d, ignore_errors=True)
    per_unit = slice_runs["here"] / units
    overhead = (slice_runs["ray_1"] - slice_runs["here"]) / units  # worker start, model load, scheduling: per unit
    nodes, cores = CLUSTER
    node_s_per_unit = slice_runs[f"ray_{cores}"] / units  # a node of this machine's cores, one worker per core
    estimate_s = pack_s + FULL_EVAL_UNITS * node_s_per_unit / nodes
    return {
        "machine": machine(), "dtype": "float32", "threads_per_unit": 1, "own_threads": own,
        "why": "tables compared bit for bit: one precision, one thread count per unit",
        "ray_cpus": cpus, "ray_init_s": init_s, "pack_build_s": pack_s,
        "slice": {"task": TASK, "methods": list(SLICE_METHODS), "episodes": episodes, "units": units,
                  "wall_s": slice_runs, "speedup": {k: slice_runs["here"] / v for k, v in slice_runs.items()},
                  "per_unit_s": per_unit, "overhead_per_unit_s": overhead, "tables_agree": True},
        "sweep": {"episodes_per_method": sweep_episodes, "wall_s": sweep_runs,
                  "speedup": {k: sweep_runs["here"] / v for k, v in sweep_runs.items()}, "results_agree": True},
        "estimate_16_nodes": {"nodes": nodes, "cores_per_node": cores, "workers": nodes * cores,
                              "units": FULL_EVAL_UNITS, "closed_loop_min": estimate_s / 60,
                              "one_process_min": (pack_s * 3 + FULL_EVAL_UNITS * slice_runs[f"here_{own}_threads"] / units) / 60,
                              "assumes": f"each node runs units as fast as this {cores}-core machine on {cores} Ray workers; "
                                         "the slice's episodes stand for all methods' and tasks'; the three packs build "
                                         "in one round; the latency replay (serial, in the driver) is not included"},
    }


def table(r: dict) -> list[tuple[str, str, str]]:
    s, w = r["slice"], r["sweep"]
    rows = [("Ray start (local instance)", f"{r['ray_init_s']:.1f} s", f"{r['ray_cpus']} CPUs")]
    for k, v in s["wall_s"].items():
        rows.append((f"evaluation slice, {k}", f"{v:.1f} s", f"{s['speedup'][k]:.2f}x vs one process"))
    rows.append(("overhead per unit (Ray, 1 worker)", f"{s['overhead_per_unit_s']:.2f} s", f"per unit {s['per_unit_s']:.2f} s"))
    for k, v in w["wall_s"].items():
        rows.append((f"profile sweep, {k}", f"{v:.1f} s", f"{w['speedup'][k]:.2f}x vs one process"))
    e = r["estimate_16_nodes"]
    rows.append((f"full closed loop, {e['nodes']}×{e['cores_per_node']} cores (estimate)", f"{e['closed_loop_min']:.1f} min",
                 f"one process {e['one_process_min']:.0f} min"))
    return rows
