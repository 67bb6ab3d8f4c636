"""`rmuscle profile`: measure coverage on recorded calls, choose ρp/ρn, optionally sweep.

Writes `profile.json` (schema: `builders.profile_format.PROFILE_SCHEMA`, documented in docs/profile_format.md), which
`build-pack --profile` consumes, and the figures as PNGs.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from profiling import coverage as cov
from runtime import __version__
from runtime.errors import BadInputError
from builders.profile_format import FORMAT, PROFILE_SCHEMA, VERSION, validate_profile  # noqa: F401 - re-exported
from runtime.jsonio import plain, write_json_atomic

DEFAULT_RATIOS = (0.4, 0.5)


def profile(dataset: Path, model="embedded", coverage_p: float = 0.8, coverage_n: float = 0.84,
            max_calls: int = 200, compare: Path | None = None, sweep_episodes: int = 0, plots: Path | None = None,
            on_progress: Callable[[str, int, int], None] | None = None, fidelity_calls: int = 12,
            max_error_vs_noise: float | None = None, source=None, dtype: str | None = None,
            work: Path | None = None, ray: str | None = None, resume: bool = False, workers: int | None = None,
            threads: int | None = None) -> dict:
    """`model`: 'embedded', a checkpoint directory or a `Bundle`; `source`: a `CallSource` for
    datasets rMuscle did not record; `max_error_vs_noise` None: validate's default threshold; `dtype`
    the precision to run in (None: the model's as given). The fidelity candidates and the sweep's episodes
    run as units (builders/units.py), here or on `ray`, their results written under `work` (a folder every
    worker reads; None: a scratch folder) as each ends (`resume` keeps them); the same profile either way."""
    from builders.episodes import load_calls
    from runtime.policy import load_bundle

    t0 = time.perf_counter()
    for name, v in (("--coverage-p", coverage_p), ("--coverage-n", coverage_n)):
        if not 0 < v <= 1:
            raise BadInputError(f"{name} must be in (0, 1], got {v}")
    if max_calls < 1:
        raise BadInputError(f"--max-calls must be at least 1, got {max_calls}")
    bundle = load_bundle(model, dtype=dtype)
    calls = load_calls(dataset, spec=bundle.spec, source=source, call_every=bundle.call_every)
    tasks = sorted({c.task for c in calls.calls})
    if len(tasks) > 1:
        raise BadInputError(f"{dataset} mixes tasks {tasks}; profile one task's episodes per run")
    if len(calls.episodes()) < 2:
        raise BadInputError(f"{dataset} holds one reference episode: coverage needs references from other episodes of "
                            "the task (record at least 2)")
    if sweep_episodes and "episodes_per_region" not in calls.meta.get("settings", {}):  # not `rmuscle record`'s
        raise BadInputError("--sweep runs episodes on the workstation `rmuscle record` used; on your robot, serve with --record "
                            "and compare outcomes (`rmuscle label`)")
    progress = (lambda i, n: on_progress("calls", i, n)) if on_progress else None
    acts = cov.collect(calls, bundle, max_calls, on_call=progress)
    hist = np.stack([calls.history(a.index, 4) for a in acts])
    pairs = cov.pair_with_references(acts, hist, layout=calls.layout)
    if not pairs:
        raise BadInputError(f"{dataset}: no call found a same-task reference in another episode")
    tokens = cov.token_curves(acts, pairs)
    neurons = cov.neuron_curves(acts)
    f = cov.FRACTIONS
    rho_p = cov.smallest_meeting(f, tokens["mean"]["input_ranked"], coverage_p)
    rho_n = cov.smallest_meeting(f, neurons["mean"], coverage_n)
    others = None
    if compare is not None:
        other_calls = load_calls(compare, spec=bundle.spec, call_every=bundle.call_every)
        if sorted({c.task for c in other_calls.calls}) == tasks:
            raise BadInputError(f"--compare {compare} holds the same task; give another task's episodes")
        others = cov.collect(other_calls, bundle, max(1, max_calls // 2))
    overlap = cov.overlaps(acts, pairs, rho_n, others)
    groups = cov.group_curves(acts, pairs, rho_n)
    out = {
        "format": FORMAT, "format_version": VERSION, "tool_version": __version__,
        "model_fingerprint": bundle.fingerprint(), "dtype": bundle.cfg.dtype, "model_config": bundle.cfg.name, "model_source": bundle.source,
        "dataset": str(dataset), "task": calls.task_name or tasks[0], "instruction": tasks[0], "notes": calls.notes,
        "workstation": calls.meta.get("settings", {}).get("workstation", "synthetic"),
        "calls": len(acts), "pairs": len(pairs), "targets": {"coverage_p": coverage_p, "coverage_n": coverage_n},
        "rho_p": rho_p, "rho_n": rho_n, "fractions": f, "token_coverage": tokens, "neuron_coverage": neurons,
        "overlap": overlap, "group_masks": groups,
        "coverage_at_chosen": {"p": cov.value_at(f, tokens["mean"]["input_ranked"], rho_p), "n": cov.value_at(f, neurons["mean"], rho_n)},
        "coverage_at_default": {"p": cov.value_at(f, tokens["mean"]["input_ranked"], DEFAULT_RATIOS[0]),
                                "n": cov.value_at(f, neurons["mean"], DEFAULT_RATIOS[1])},
        "sweep": None,
    }
    out = plain(out)
    from builders.units import holding

    # The candidates' and the sweep's units and scratch packs: under `work`, else a folder of this run's own.
    with nullcontext(work) if work is not None else tempfile.TemporaryDirectory(prefix="rmuscle-profile-") as where:
        par = _Units(Path(where), ray, resume, workers, on_progress, threads, holding(bundle))
        if fidelity_calls:
            from profiling.validate import Thresholds
            from runtime.ratios import PRESETS

            th = Thresholds(fidelity_calls=fidelity_calls)
            if max_error_vs_noise is not None:
                th.max_error_vs_noise = max_error_vs_noise
            candidates = {"chosen": (rho_p, rho_n), **{k: (r.rho_p, r.rho_n) for k, r in PRESETS.items()}}
            if on_progress:
                on_progress("fidelity", 0, 1)
            out["fidelity"] = fidelity_of_ratios(dataset, bundle, candidates, th, source, par)
            if on_progress:
                on_progress("fidelity", 1, 1)
            out["choice"] = _choose(out["fidelity"]["ratios"])
            out["rho_p"], out["rho_n"] = out["choice"]["rho_p"], out["choice"]["rho_n"]
            out["coverage_at_chosen"] = {"p": cov.value_at(f, tokens["mean"]["input_ranked"], out["rho_p"]),
                                         "n": cov.value_at(f, neurons["mean"], out["rho_n"])}
        if sweep_episodes:
            out["sweep"] = run_sweep(dataset, bundle, out, sweep_episodes, par)
    out["seconds"] = time.perf_counter() - t0
    if plots is not None:
        out["plots"] = write_plots(out, Path(plots))
    validate_profile(out)
    return out


@dataclass(frozen=True)
class _Units:
    """Where profile's units run (builders/units.py) and what they share: `work`, read by every worker."""

    work: Path
    ray: str | None
    resume: bool
    workers: int | None
    on_progress: Callable | None
    threads: int | None = None
    cache: dict | None = None  # the local worker's, holding the driver's model (`builders.units.holding`)

    def run(self, what: str, units: list) -> dict:
        from builders.units import run_units

        report = (lambda p: self.on_progress(what, p.done, p.total)) if self.on_progress else None
        return run_units(units, self.work / "units", self.ray, self.resume, report, workers=self.workers,
                         threads=self.threads, cache=self.cache)

    def pack(self, name: str, build: Callable[[str], object]) -> str:
        """A scratch pack under `work`, built here (kept when resuming and it opens)."""
        from runtime.errors import RMuscleError
        from runtime.pack import open_pack

        path = self.work / f"{name}.zarr"
        if self.resume and path.exists():
            try:
                open_pack(path)
                return str(path)
            except RMuscleError:
                pass
        shutil.rmtree(path, ignore_errors=True)
        build(str(path))
        return str(path)


def fidelity_of_ratios(dataset: Path, bundle, candidates: dict[str, tuple[float, float]], th, source,
                       units: _Units) -> dict:
    """`validate`'s fidelity check for each candidate (ρp, ρn), one unit each, on a scratch pack built from the
    dataset (masks at the largest ρn): whether it passes what decides, and the measured figures."""
    from builders.build_pack import build_pack
    from builders.units import Unit, bundle_args
    from runtime.ratios import Ratios

    top = Ratios(max(p for p, _ in candidates.values()), max(n for _, n in candidates.values()))
    pack = units.pack("fidelity", lambda path: build_pack(dataset, path, bundle, ratios=top, source=source))
    done = units.run("fidelity", [Unit(f"fidelity-{name}", "profiling.profile:fidelity_unit",
                                       {"pack": pack, "name": name, "rho_p": p, "rho_n": n, "thresholds": asdict(th),
                                        **bundle_args(bundle)}, group=pack)
                                  for name, (p, n) in candidates.items()])
    return {"calls": th.fidelity_calls, "max_error_vs_noise": th.max_error_vs_noise, "ratios": list(done.values())}


def _fidelity_point(pack, bundle, th, name: str, p: float, n: float) -> dict:
    from profiling.validate import fidelity

    check = fidelity(pack, bundle, th, ratios=(p, n))
    return {"name": name, "rho_p": p, "rho_n": n, "ok": check.ok, "detail": check.detail,
            "warnings": check.warnings, "error_vs_noise": check.data.get("error_vs_noise"),
            "min_cosine": check.data.get("min_cosine"), "token_coverage": check.data.get("token_coverage"),
            "neuron_coverage": check.data.get("neuron_coverage")}


def fidelity_unit(cache: dict, pack: str, name: str, rho_p: float, rho_n: float, thresholds: dict, model: str,
                  dtype: str | None = None, config: str | None = None, tokenizer: str | None = None,
                  lerobot_version: str | None = None) -> dict:
    """One fidelity candidate as a unit: the model and the scratch pack load once per worker."""
    from builders.units import cached, worker_bundle
    from profiling.validate import Thresholds
    from runtime.pack import open_pack

    bundle = worker_bundle(cache, model, dtype, config, tokenizer, lerobot_version)
    return _fidelity_point(cached(cache, ("pack", pack), lambda: open_pack(pack)), bundle, Thresholds(**thresholds),
                           name, rho_p, rho_n)


def _choose(results: list[dict]) -> dict:
    """The coverage choice if it passes validate's fidelity check; else the passing candidate nearest
    to it (so the profile always names ratios whose pack validates), or, if none passes, the
    coverage choice flagged as failing."""
    chosen = results[0]
    choice = {"rho_p": chosen["rho_p"], "rho_n": chosen["rho_n"], "by": "coverage targets", "ok": chosen["ok"],
              "coverage_choice": {"rho_p": chosen["rho_p"], "rho_n": chosen["rho_n"]}, "reason": None}
    if chosen["ok"]:
        return choice
    passing = [r for r in results[1:] if r["ok"]]
    if not passing:
        return {**choice, "reason": f"no candidate passes validate's fidelity check; {chosen['detail']}"}
    near = min(passing, key=lambda r: (abs(r["rho_p"] - chosen["rho_p"]) + abs(r["rho_n"] - chosen["rho_n"]), -r["rho_p"]))
    return {**choice, "rho_p": near["rho_p"], "rho_n": near["rho_n"], "by": f"nearest passing candidate ({near['name']})",
            "ok": True, "reason": f"the coverage choice fails validate's fidelity check: {chosen['detail']}"}


def run_sweep(dataset: Path, bundle, prof: dict, episodes: int, units: _Units) -> dict:
    """Closed-loop episodes per method, one unit per (method, episode), with a pack built from the dataset
    (masks at Slow's ρn, which serve every preset)."""
    from builders.build_pack import build_pack
    from builders.units import bundle_args
    from profiling.baselines import METHODS
    from profiling.sweep import calibrations, episode_units, summarise_units
    from runtime.pack import open_pack

    pack = units.pack("sweep", lambda path: build_pack(dataset, path, bundle, preset="slow"))
    args = bundle_args(bundle)
    done = units.run("sweep", episode_units(args.pop("model"), args.pop("dtype"), pack, prof["task"], episodes,
                                            workstation=prof.get("workstation", "synthetic"), prefix="sweep-",
                                            load=args, calibrated=calibrations(bundle, open_pack(pack), METHODS)))
    results = summarise_units(done, prof["task"], episodes, METHODS, prefix="sweep-")
    return {"episodes_per_method": episodes, "methods": {k: v.as_dict() for k, v in results.items()}}


def write_plots(prof: dict, d: Path) -> dict:
    from profiling import plots

    out = {"token_coverage": plots.token_coverage(prof, d / "token_coverage.png"),
           "neuron_coverage": plots.neuron_coverage(prof, d / "neuron_coverage.png"),
           "overlap": plots.overlap(prof, d / "neuron_overlap.png"),
           "group_masks": plots.group_masks(prof, d / "group_masks.png")}
    if prof.get("sweep"):
        out["success_latency"] = plots.success_latency(prof["sweep"]["methods"], d / "success_latency.png")
    return out


def write(prof: dict, path: Path) -> Path:
    return write_json_atomic(path, prof)
