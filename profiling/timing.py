"""Timing helpers for benchmarks: medians/p90 of repeated calls, and per-module time shares."""

from __future__ import annotations

import contextlib
import platform
import statistics
import time
from typing import Iterator

import torch


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def p90(xs: list[float]) -> float:
    xs = sorted(xs)
    return float(xs[min(len(xs) - 1, int(round(0.9 * (len(xs) - 1))))])


class ModuleTimer:
    """Adds up wall time spent inside given modules (CPU: synchronous, so wall time is honest)."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    @contextlib.contextmanager
    def track(self, modules: dict[str, list[torch.nn.Module]]) -> Iterator[ModuleTimer]:
        handles = []
        starts: dict[int, float] = {}
        for label, mods in modules.items():
            self.totals.setdefault(label, 0.0)
            for m in mods:
                handles.append(m.register_forward_pre_hook(lambda mod, _a: starts.__setitem__(id(mod), time.perf_counter())))
                handles.append(m.register_forward_hook(
                    lambda mod, _a, _o, label=label: self.totals.__setitem__(
                        label, self.totals[label] + 1e3 * (time.perf_counter() - starts.pop(id(mod))))))
        try:
            yield self
        finally:
            for h in handles:
                h.remove()


def machine() -> dict:
    from runtime.precision import native_bf16

    return {"cpu": platform.processor() or platform.machine(), "cpu_model": _cpu_model(), "cores": torch.get_num_threads(),
            "native_bf16": native_bf16(), "torch": torch.__version__, "python": platform.python_version()}


def _cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.partition(":")[2].strip() for ln in f if ln.startswith("model name")), None)
    except OSError:
        return None
