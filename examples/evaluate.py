"""The evaluation table: every method over the same seeded episodes of each task family.

    python examples/evaluate.py --out reports/eval            # 50 episodes per method and task (long)
    python examples/evaluate.py --quick --out /tmp/eval
    python examples/evaluate.py --quick --dtype bfloat16 --out /tmp/eval16   # auto: bf16 where the CPU has it
    python examples/evaluate.py --config xvla_bench --out reports/eval_xvla   # the embedded X-VLA
    MUJOCO_GL=egl python examples/evaluate.py --workstation metaworld --out reports/eval_mw  # embedded-metaworld
    python examples/evaluate.py --ray auto --out reports/eval          # the closed loop on a Ray cluster
    python examples/evaluate.py --ray auto --out reports/eval --resume # after a stop: only unfinished units

Writes eval.json, eval.md, success.json (the success table alone: the same with and without Ray) and
success_latency.png; each episode's result as it ends under OUT/units, the reference packs under
OUT/work. The same numbers come from `python -m profiling.bench e2e --json`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from profiling import evaluate, plots
from profiling.baselines import ABLATIONS, METHODS
from runtime.family import family_of_config_name


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("reports/eval"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--tasks", nargs="*", default=None, help="task families (default: all three)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per method and task (default 50)")
    p.add_argument("--methods", nargs="*", default=None,
                   help=f"methods (default: {' '.join(METHODS + tuple(ABLATIONS))}, the last only where the family "
                        "skips steps; vanilla is always run)")
    p.add_argument("--bench-episodes", type=int, default=None,
                   help="held-out episodes the bench-config latency replay runs (default 3; more narrow its interval)")
    p.add_argument("--refs-per-region", type=int, default=evaluate.REFS_PER_REGION,
                   help=f"reference episodes per workspace region in each family's pack (4 regions; default {evaluate.REFS_PER_REGION})")
    p.add_argument("--config", default="bench",
                   help="latency config: bench (the embedded π0.5's table) or xvla_bench (the embedded X-VLA's)")
    p.add_argument("--dtype", choices=("auto", "float32", "bfloat16"), default="auto",
                   help="precision the policies run in (auto: bfloat16 where the CPU multiplies it natively)")
    p.add_argument("--workstation", choices=("synthetic", "metaworld"), default="synthetic",
                   help="where the closed loop runs (metaworld: door-open, drawer-close and window-close by default, "
                        "MUJOCO_GL=egl headless)")
    p.add_argument("--model", default=None,
                   help="the closed loop's policy (default: the config's family's embedded one trained on the "
                        "workstation: embedded, embedded-xvla, embedded-metaworld)")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                   help="run the episodes on Ray: auto joins `ray start`'s instance or starts a local one; an address "
                        "joins that cluster (default: RMUSCLE_RAY_ADDRESS, else no Ray)")
    p.add_argument("--workers", type=int, default=None, help="Ray workers at most (default: one per CPU)")
    p.add_argument("--unit-threads", type=int, default=None,
                   help="threads each episode runs on, here and on every Ray worker (default: this machine's); "
                        "the success table is bit for bit the same for the same value")
    p.add_argument("--resume", action="store_true", help="keep the episodes already written under --out, run the rest")
    args = p.parse_args()
    if args.refs_per_region < 1:
        p.error("--refs-per-region must be at least 1")
    from runtime.precision import resolve

    precision = resolve(args.dtype)
    print(f"model precision: {precision.describe()}", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    methods = tuple(dict.fromkeys(["vanilla", *args.methods])) if args.methods else None
    from builders.units import ray_address
    from rmuscle_cli.output import unit_progress
    from runtime.jsonio import write_json_atomic

    with unit_progress("episodes") as on_progress:
        r = evaluate.run(quick=args.quick, tasks=args.tasks, episodes=args.episodes, methods=methods,
                         bench_episodes=args.bench_episodes, refs_per_region=args.refs_per_region, config=args.config,
                         dtype=precision.dtype, workstation=args.workstation, model=args.model, out=args.out,
                         ray=ray_address(args.ray), resume=args.resume, workers=args.workers, on_progress=on_progress,
                         threads=args.unit_threads)
    write_json_atomic(args.out / "eval.json", r)
    write_json_atomic(args.out / "success.json", evaluate.success_table(r))
    (args.out / "eval.md").write_text(evaluate.markdown(r))
    plots.success_latency({m: {**v, "latency_ms": v["latency_ms"]} for m, v in r["methods"].items()},
                          args.out / "success_latency.png",
                          title=f"success ({args.model or 'embedded ' + family_of_config_name(args.config).label}, "
                                f"{args.workstation}) vs {args.config} latency")
    print(evaluate.markdown(r))


if __name__ == "__main__":
    main()
