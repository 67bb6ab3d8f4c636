"""Workstation throughput: env steps per second including rendering, per task family.

Measures `Workstation.step` (physics + rendering every camera) under the scripted expert.
"""

from __future__ import annotations

import time

from builders.workstation import TASKS, ScriptedExpert, StationConfig, Workstation
from profiling.timing import machine


def run(quick: bool = False, image_size: int = 224) -> dict:
    episodes = 2 if quick else 6
    out: dict = {"image_size": image_size, "cameras": 3, "machine": machine(), "tasks": {},
                 "dtype": "none", "dtype_reason": "the workstation runs no model"}
    for name in TASKS:
        cfg = StationConfig(task=name, image_size=image_size)
        steps, secs, ok = 0, 0.0, 0
        for seed in range(episodes):
            st = Workstation(cfg)
            st.reset(seed, seed % 4)
            expert = ScriptedExpert(st)
            while st.t < cfg.max_steps and not st.success():
                action = expert.action()  # the expert's decision is not the station's cost
                t = time.perf_counter()
                st.step(action)
                secs += time.perf_counter() - t
            steps += st.t
            ok += st.success()
        out["tasks"][name] = {"steps_per_s": steps / secs, "expert_success": ok / episodes, "steps": steps}
    out["steps_per_s"] = min(t["steps_per_s"] for t in out["tasks"].values())
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    return [(f"{n}: env steps/s ({r['image_size']}², 3 cameras)", f"{t['steps_per_s']:.0f}", f"expert {100 * t['expert_success']:.0f} %")
            for n, t in r["tasks"].items()]
