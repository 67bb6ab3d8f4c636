"""Benchmarks: `python -m profiling.bench NAME [--quick] [--json]`.

NAME is one of the registered benchmarks (model, cache, ...). Timings are only meaningful as
ratios measured side by side in one run on this shared machine; results go to BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import inspect
import importlib
import importlib.util
import json
import sys

from runtime.family import family_of_config_name

BENCHMARKS = {"model": "profiling.bench_model", "cache": "profiling.bench_cache", "env": "profiling.bench_env",
              "pack": "profiling.bench_pack", "serve": "profiling.bench_serve", "e2e": "profiling.evaluate",
              "precision": "profiling.bench_precision", "depth": "profiling.bench_depth", "refusal": "profiling.bench_refusal",
              "lerobot": "profiling.bench_lerobot", "scale": "profiling.bench_scale", "groot": "profiling.bench_groot"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m profiling.bench", description=__doc__.splitlines()[0])
    p.add_argument("name", choices=sorted([*BENCHMARKS, "breakdown"]))
    p.add_argument("--quick", action="store_true", help="fewer repetitions (under 2 minutes here)")
    p.add_argument("--json", action="store_true", help="print one JSON object only")
    p.add_argument("--load", action="store_true", help="serve: concurrent openpi-client sessions (latency, errors, RSS)")
    p.add_argument("--config", default=None,
                   help="model size (model/cache/e2e: π0.5 `bench` by default; `xvla_bench` runs X-VLA's benchmarks, "
                        "e2e with the embedded X-VLA)")
    p.add_argument("--workstation", choices=("synthetic", "metaworld"), default=None,
                   help="env/e2e: where episodes run (synthetic by default; metaworld needs MUJOCO_GL=egl headless)")
    p.add_argument("--model", default=None,
                   help="e2e: the policy the closed loop runs (default: the family's embedded one trained on the "
                        "workstation; embedded-metaworld on Meta-World)")
    p.add_argument("--dtype", choices=("auto", "float32", "bfloat16"), default="auto",
                   help="precision the models run in (auto: bfloat16 where the CPU multiplies it natively)")
    args = p.parse_args(argv)
    if args.load and args.name != "serve":
        p.error("--load applies to the serve benchmark")
    kwargs = {"load": True} if args.load else {}
    # a family other than the first keeps its model and cache benchmarks in profiling/bench_<family>.py
    family = family_of_config_name(args.config) if args.config is not None and args.name != "groot" else None
    own = family is not None and importlib.util.find_spec(f"profiling.bench_{family.name}") is not None
    if own and args.name != "e2e":
        if args.name not in ("model", "cache", "breakdown"):
            p.error(f"--config {args.config}: {family.label} has the model, cache, breakdown and e2e benchmarks")
        mod = importlib.import_module(f"profiling.bench_{family.name}")
        kwargs["kind"] = args.name
    elif args.name == "breakdown":
        p.error("breakdown is X-VLA's: pass --config xvla or xvla_bench")
    else:
        mod = importlib.import_module(BENCHMARKS[args.name])
    for option in ("config", "workstation", "model"):  # passed on to the benchmarks whose run() takes them
        if getattr(args, option) is not None:
            if option not in inspect.signature(mod.run).parameters:
                p.error(f"{args.name} has no --{option} option")
            kwargs[option] = getattr(args, option)
    from runtime.errors import BadInputError
    from runtime.precision import resolve

    precision = resolve(args.dtype)
    if "dtype" in inspect.signature(mod.run).parameters:
        kwargs["dtype"] = precision.dtype
    # the others run no model (env) or every precision themselves (precision), and report their own dtype
    try:
        result = mod.run(quick=args.quick, **kwargs)
    except BadInputError as e:
        p.error(str(e))
    result.setdefault("dtype", precision.dtype)
    result.setdefault("dtype_reason", precision.reason)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"benchmark {args.name}{' (quick)' if args.quick else ''}, {result['dtype']}")
    for col in ("metric", "ours", "reference"):
        t.add_column(col, justify="right" if col != "metric" else "left")
    for row in mod.table(result):
        t.add_row(*row)
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
