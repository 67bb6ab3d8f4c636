"""The main job behind `rmuscle demo`: the embedded policy on generated observations.

Runs policy calls densely and reports the action chunk and per-phase timings (median/p90).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from runtime.observation import fake_observation
from runtime.policy import DensePolicy, load_bundle


@dataclass
class DemoResult:
    model: str
    config: str
    calls: int
    actions: np.ndarray  # [C, action_dim] of the last call
    timing_ms: dict[str, dict[str, float]]  # phase → {"median", "p90"}

    def as_dict(self) -> dict:
        return {"model": self.model, "config": self.config, "calls": self.calls,
                "action_chunk": self.actions.round(4).tolist(), "timing_ms": self.timing_ms}


def run_demo(model: str = "embedded", config: str | None = None, calls: int = 5, seed: int = 0,
             on_call: Callable[[int], None] | None = None) -> DemoResult:
    bundle = load_bundle(model, config=config)
    policy = DensePolicy(bundle, seed=seed)
    rng = np.random.default_rng(seed)
    policy.infer(fake_observation(bundle.spec, rng))  # warm-up: first-call allocations
    timings: dict[str, list[float]] = {}
    out = None
    for i in range(calls):
        out = policy.infer(fake_observation(bundle.spec, rng))
        for k, v in out["policy_timing"].items():
            timings.setdefault(k, []).append(v)
        if on_call:
            on_call(i)
    stats = {k: {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))} for k, v in timings.items()}
    return DemoResult(bundle.source, bundle.cfg.name, calls, out["actions"], stats)
