"""Closed-loop quality against latency: every method over the same seeded episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from builders.rollout import PolicyActor, run_episode
from builders.workstation import station_config
from profiling.baselines import METHODS, make_policy


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar(reference: list[bool], method: list[bool]) -> dict:
    """Paired comparison on the same seeded episodes: episodes only the reference solved ("lost"),
    only the method solved ("gained"), and the exact two-sided McNemar p-value (binomial on the
    discordant pairs)."""
    if len(reference) != len(method):
        raise ValueError(f"paired outcomes need the same episodes: {len(reference)} vs {len(method)}")
    lost = sum(r and not m for r, m in zip(reference, method))
    gained = sum(m and not r for r, m in zip(reference, method))
    n, k = lost + gained, min(lost, gained)
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0
    return {"lost": lost, "gained": gained, "both": sum(r and m for r, m in zip(reference, method)), "p_value": p}


@dataclass
class MethodResult:
    method: str
    episodes: int
    successes: int
    avg_calls: float  # over successful episodes, as the paper counts them (None when none succeeded)
    latency_ms: float  # median per call
    latency_p90_ms: float
    hit_rate: float | None
    outcomes: list[bool] = field(default_factory=list)  # per episode, in seed order
    avg_calls_all: float = 0.0  # over every episode
    stalls: int = 0  # episodes ended as failures because the robot stalled

    def as_dict(self) -> dict:
        lo, hi = wilson(self.successes, self.episodes)
        return {"success_rate": self.successes / self.episodes, "success_ci95": [lo, hi], "episodes": self.episodes,
                "avg_calls": self.avg_calls, "avg_calls_all": self.avg_calls_all, "latency_ms": self.latency_ms,
                "latency_p90_ms": self.latency_p90_ms, "hit_rate": self.hit_rate, "stalls": self.stalls,
                "outcomes": list(self.outcomes)}


def calibrations(bundle, pack, methods) -> dict[str, list[dict]]:
    """Each cached method's cache calibration (`runtime.deploy.DeployConfig.calibrate`: timed, on in bf16),
    measured once here → method → `Calibration.as_dict`s, for `episode`'s `calibrated`; {} where nothing
    calibrates. A timing decision, made once, so that no two episodes of a run decide it apart."""
    from runtime.deploy import DeployConfig

    if pack is None or not DeployConfig().calibrating(bundle.precision.dtype):
        return {}
    out = {}
    for method in methods:
        policy = make_policy(method, bundle, pack)
        try:
            engine = getattr(policy, "engine", None)
            if engine is not None and engine.calibrations:
                out[method] = [c.as_dict() for c in engine.calibrations.values()]
        finally:
            policy.close()
    return out


def episode(bundle, pack, task: str, method: str, index: int, seed: int = 20_000, max_steps: int | None = None,
            workstation: str = "synthetic", calibrated: list[dict] | None = None) -> dict:
    """Episode `index` of `method`: seed `seed + index`, region `index % 4`, a policy made for it alone, so
    that it is a pure function of its arguments (the same outcome in any process, in any order) →
    success, calls, stalled, per-call latency and hits. `calibrated`: the method's `calibrations`."""
    cfg = station_config(workstation, task, image_size=bundle.spec.image_size, cameras=bundle.spec.cameras,
                         max_steps=max_steps)
    policy = make_policy(method, bundle, pack, deploy_overrides={"calibrated": tuple(calibrated)} if calibrated else None)
    try:
        ep = run_episode(cfg, _Starting(PolicyActor(policy, name=method)), seed + index, index % 4,
                         bundle.cfg.chunk_size, keep_frames=False)
    finally:
        policy.close()
    return {"success": bool(ep.success), "calls": int(ep.calls), "stalled": bool(ep.stalled),
            "latency_ms": [float(i["policy_timing"]["infer_ms"]) for i in ep.call_info],
            "hits": [bool(i.get("rmuscle", {}).get("hit")) for i in ep.call_info if "rmuscle" in i]}


def summarise(method: str, episodes: list[dict]) -> MethodResult:
    """A method's episodes, in seed order → its row."""
    outcomes = [e["success"] for e in episodes]
    calls = [e["calls"] for e in episodes]
    lat = [ms for e in episodes for ms in e["latency_ms"]]
    hits = [h for e in episodes for h in e["hits"]]
    won = [c for c, o in zip(calls, outcomes) if o]
    return MethodResult(method, len(episodes), sum(outcomes), float(np.mean(won)) if won else None,
                        float(np.median(lat)), float(np.percentile(lat, 90)), float(np.mean(hits)) if hits else None,
                        outcomes, float(np.mean(calls)), sum(e["stalled"] for e in episodes))


def sweep(bundle, pack, task: str, episodes: int, methods=METHODS, seed: int = 20_000, max_steps: int | None = None,
          on_episode: Callable[[str, int, int], None] | None = None, workstation: str = "synthetic") -> dict[str, MethodResult]:
    """`max_steps`: None is the station's own episode budget (220 synthetic, 500 Meta-World)."""
    out = {}
    calibrated = calibrations(bundle, pack, methods)
    for method in methods:
        eps = []
        for e in range(episodes):
            eps.append(episode(bundle, pack, task, method, e, seed, max_steps, workstation, calibrated.get(method)))
            if on_episode:
                on_episode(method, e + 1, episodes)
        out[method] = summarise(method, eps)
    return out


def episode_unit(cache: dict, model: str, dtype: str | None, pack: str | None, task: str, method: str, index: int,
                 seed: int = 20_000, max_steps: int | None = None, workstation: str = "synthetic",
                 config: str | None = None, tokenizer: str | None = None, lerobot_version: str | None = None,
                 calibrated: list[dict] | None = None) -> dict:
    """`episode` as a unit (builders/units.py): the model and the pack load once per worker."""
    from builders.units import cached, worker_bundle
    from runtime.pack import open_pack

    bundle = worker_bundle(cache, model, dtype, config, tokenizer, lerobot_version)
    opened = cached(cache, ("pack", pack), lambda: open_pack(pack)) if pack else None
    return episode(bundle, opened, task, method, index, seed, max_steps, workstation, calibrated)


def episode_units(model: str, dtype: str | None, pack: str | None, task: str, episodes: int, methods=METHODS,
                  seed: int = 20_000, max_steps: int | None = None, workstation: str = "synthetic", prefix: str = "",
                  load: dict | None = None, calibrated: dict[str, list[dict]] | None = None):
    """One unit per (method, episode), named PREFIXTASK-METHOD-EPISODE, grouped by pack; `load` the model's
    other load options (`builders.units.bundle_args`); `calibrated` the driver's `calibrations`."""
    from builders.units import Unit

    return [Unit(_unit_name(prefix, task, m, e), "profiling.sweep:episode_unit",
                 {"model": model, "dtype": dtype, "pack": pack, "task": task, "method": m, "index": e, "seed": seed,
                  "max_steps": max_steps, "workstation": workstation, **(load or {}),
                  **({"calibrated": calibrated[m]} if calibrated and m in calibrated else {})},
                 group=f"{model}|{dtype}|{pack}")
            for m in methods for e in range(episodes)]


def summarise_units(results: dict[str, dict], task: str, episodes: int, methods=METHODS, prefix: str = "") -> dict[str, MethodResult]:
    """`episode_units`' results → each method's row, as `sweep` gives it."""
    return {m: summarise(m, [results[_unit_name(prefix, task, m, e)] for e in range(episodes)]) for m in methods}


def _unit_name(prefix: str, task: str, method: str, index: int) -> str:
    return f"{prefix}{task}-{method}-{index:04d}"


class _Starting:
    """Marks the first call of each episode as an episode start (a new robot episode), and gives
    a policy's background work the time the robot would spend executing the chunk: the simulated
    robot executes instantly, so without it the window would fill less than on a real one."""

    def __init__(self, actor: PolicyActor):
        self.actor, self.name = actor, actor.name

    def start(self, station, seed):
        self._first = True

    def act(self, obs, t, n):
        from runtime.observation import Observation

        out = self.actor.policy.infer(Observation(obs["images"], obs["state"], obs["task"]), episode_start=self._first)
        self._first = False
        self.actor.policy.settle()
        info = {k: v for k, v in out.items() if k != "actions"}
        return np.asarray(out["actions"], dtype=np.float32), info
