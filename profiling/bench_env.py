"""Workstation throughput: env steps per second including rendering, per task family.

Measures the station's `step` (physics + rendering every camera) under the scripted expert. On Meta-World
(`--workstation metaworld`) also physics alone, render rates per camera count, and the scripted expert's
success on each MT10 task (physics only: the expert reads the state, not the images).
"""

from __future__ import annotations

import time

from builders.workstation import TASKS, ScriptedExpert, StationConfig, Workstation
from profiling.timing import machine


def run(quick: bool = False, image_size: int | None = None, workstation: str = "synthetic") -> dict:
    if workstation == "metaworld":
        return run_metaworld(quick, image_size or 128)
    image_size = image_size or 224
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


def run_metaworld(quick: bool, image_size: int) -> dict:
    from builders.metaworld_station import MT10, MetaWorldConfig, run_expert_episode

    out: dict = {"workstation": "metaworld", "image_size": image_size, "machine": machine(), "rates": {}, "tasks": {},
                 "dtype": "none", "dtype_reason": "the workstation runs no model"}
    for cams in (("corner2",), ("corner2", "gripperPOV")):
        cfg = MetaWorldConfig(task="pick-place", image_size=image_size, cameras=cams)
        st = cfg.make()
        steps, physics, rendering = 0, 0.0, 0.0
        for seed in range(1 if quick else 3):
            st.reset(seed)
            expert = st.expert()
            while st.t < cfg.max_steps and not st.success():
                action = expert.action()
                t = time.perf_counter()
                st.advance(action)
                t1 = time.perf_counter()
                for c in cams:
                    st.render(c)
                physics, rendering = physics + t1 - t, rendering + time.perf_counter() - t1
                steps += 1
        st.close()
        out["rates"][len(cams)] = {"cameras": list(cams), "steps_per_s": steps / (physics + rendering),
                                   "physics_steps_per_s": steps / physics, "renders_per_s": steps * len(cams) / rendering}
    seeds = 3 if quick else 20
    for name in (MT10[:3] if quick else MT10):
        cfg = MetaWorldConfig(task=name, image_size=16)
        results = [run_expert_episode(cfg, seed) for seed in range(seeds)]
        out["tasks"][name] = {"expert_success": sum(ok for ok, _ in results) / seeds, "episodes": seeds,
                              "mean_steps": sum(n for _, n in results) / seeds}
    out["steps_per_s"] = out["rates"][1]["steps_per_s"]
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    if r.get("workstation") == "metaworld":
        rows = [(f"Meta-World steps/s with {n} camera(s) ({r['image_size']}²)", f"{v['steps_per_s']:.0f}",
                 f"renders/s {v['renders_per_s']:.0f}, physics alone {v['physics_steps_per_s']:.0f}/s")
                for n, v in r["rates"].items()]
        return rows + [(f"{n}: scripted expert", f"{100 * t['expert_success']:.0f} %",
                        f"{t['episodes']} episodes, {t['mean_steps']:.0f} steps")
                       for n, t in r["tasks"].items()]
    return [(f"{n}: env steps/s ({r['image_size']}², 3 cameras)", f"{t['steps_per_s']:.0f}", f"expert {100 * t['expert_success']:.0f} %")
            for n, t in r["tasks"].items()]
