"""Time to a refusal: how long a bad command line takes to be told so, beside `import torch`.

Each command runs as a user would type it, in a fresh `rmuscle` process; the figure is the median wall
time to its exit. A refusal should cost no more than the interpreter's start plus the check itself.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from profiling.timing import machine


def _rmuscle(*args: str) -> list[str]:
    return [sys.executable, "-m", "rmuscle_cli.main", *args]


def cases(ds: Path, tmp: Path) -> dict[str, list[str]]:
    """The bad command lines, by what is wrong with them (each must exit 2)."""
    return {
        "missing dataset": _rmuscle("build-pack", str(tmp / "nope"), "--out", str(tmp / "a.zarr")),
        "unknown flag value": _rmuscle("build-pack", str(ds), "--out", str(tmp / "b.zarr"), "--arms", "7+x"),
        "missing episode": _rmuscle("label", str(ds), "--episodes", "7", "--success"),
        "wrong model": _rmuscle("profile", str(ds), "--model", str(tmp), "--out", str(tmp / "p.json")),
        "bad camera name": _rmuscle("build-pack", str(ds), "--out", str(tmp / "c.zarr"), "--camera-map", "top=nonexistent"),
    }


def _timed(cmd: list[str]) -> tuple[float, int, str]:
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    return time.perf_counter() - t, r.returncode, (r.stderr.strip().splitlines() or [""])[-1]


def run(quick: bool = False) -> dict:
    reps = 1 if quick else 3
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ds = tmp / "ds"
        rec = subprocess.run(_rmuscle("record", "--task", "bottle_to_pad", "--out", str(ds), "--episodes-per-region", "1",
                                      "--json"), capture_output=True, text=True)
        if rec.returncode != 0:
            raise RuntimeError(f"recording the benchmark's dataset failed: {rec.stderr.strip()[-300:]}")
        torch_s = statistics.median(_timed([sys.executable, "-c", "import torch"])[0] for _ in range(reps))
        out: dict = {"machine": machine(), "import_torch_s": torch_s, "budget_s": torch_s + 1.5, "cases": {},
                     "dtype": "none", "dtype_reason": "a refusal runs no model"}
        for name, cmd in cases(ds, tmp).items():
            runs = [_timed(cmd) for _ in range(reps)]
            out["cases"][name] = {"seconds": statistics.median(r[0] for r in runs), "exit_code": runs[0][1],
                                  "message": runs[0][2], "command": " ".join(["rmuscle", *cmd[3:]]).replace(str(tmp), "TMP")}
    out["worst_s"] = max(c["seconds"] for c in out["cases"].values())
    out["within_budget"] = all(c["seconds"] <= out["budget_s"] and c["exit_code"] == 2 for c in out["cases"].values())
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    rows = [("import torch", f"{r['import_torch_s']:.2f} s", f"budget {r['budget_s']:.2f} s")]
    rows += [(f"{name} (exit {c['exit_code']})", f"{c['seconds']:.2f} s", c["message"][:90]) for name, c in r["cases"].items()]
    return rows
