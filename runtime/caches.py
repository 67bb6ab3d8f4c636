"""Cache arithmetic every family shares (paper §4.1): row drift and selection for the Context Cache,
neuron contributions and group masks for the Action Cache, pass-through of wrappers, and the calibration
records that say whether a cache pays on this machine. The families' cache wrappers (runtime/<family>/caches.py)
are built on these."""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from runtime.ratios import Ratios, top_count


EPS = 1e-6


def drift(x: Tensor, x_ref: Tensor) -> Tensor:
    """Per-row relative input drift. x, x_ref [P, D] → [P]."""
    num = (x - x_ref).float().square().mean(-1).sqrt()
    den = x.float().square().mean(-1).sqrt().clamp_min(EPS)
    return num / den


def select_rows(d: Tensor, k: int) -> Tensor:
    """Indices of the k largest drifts, ascending (contiguous gathers)."""
    return torch.topk(d, k, sorted=False).indices.sort().values


class PassThrough:
    """Context manager: these cache wrappers pass through (their call state set aside, then restored)."""

    def __init__(self, wrappers: list[nn.Module]):
        self.wrappers = wrappers

    def __enter__(self):
        self.saved = [w.state for w in self.wrappers]
        for w in self.wrappers:
            w.state = None

    def __exit__(self, *exc):
        for w, s in zip(self.wrappers, self.saved):
            w.state = s


def contributions(h: Tensor, w_down: Tensor) -> Tensor:
    """Wanda score per neuron: h [..., R, F], W_down [D, F] → (Σ_r |h|)·‖W_down[:, n]‖₂, [..., F]."""
    return h.abs().sum(-2) * w_down.norm(dim=0)


def group_mask(c: Tensor, k: int) -> Tensor:
    """One layer, one group: c [steps, F] → the ranked top-k of the union of per-step top-k."""
    per_step = torch.topk(c, k, dim=-1).indices  # [steps, k]
    union = torch.unique(per_step)  # candidates
    summed = c[:, union].sum(0)
    order = torch.argsort(summed, descending=True, stable=True)[:k]
    return union[order]


def build_masks(c: Tensor, rho_n: float, groups: list[list[int]]) -> list[list[Tensor]]:
    """contributions [T, layers, F] → masks[layer][group], ranked (most important first)."""
    k = top_count(rho_n, c.shape[-1])
    return [[group_mask(c[steps, layer], k) for steps in groups] for layer in range(c.shape[1])]


@dataclass(frozen=True)
class PhaseCheck:
    """One cache's FFN at the served shapes: cached against dense, median ms of a few runs."""

    cached_ms: float
    dense_ms: float

    @property
    def pays(self) -> bool:
        return self.cached_ms < self.dense_ms

    def as_dict(self) -> dict:
        return {"cached_ms": self.cached_ms, "dense_ms": self.dense_ms, "on": self.pays}


@dataclass(frozen=True)
class Calibration:
    """Whether each cache is faster than dense at `ratios` on this machine, in this precision; a cache
    that is not runs dense for calls at those ratios (a bf16 GEMM oneDNN emulates can be slower masked)."""

    ratios: Ratios
    context: PhaseCheck
    action: PhaseCheck

    def as_dict(self) -> dict:
        return {"rho_p": self.ratios.rho_p, "rho_n": self.ratios.rho_n, "context": self.context.as_dict(),
                "action": self.action.as_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        """`as_dict`'s inverse: a calibration measured elsewhere (once, by a run's driver) and handed on."""
        phase = lambda p: PhaseCheck(float(p["cached_ms"]), float(p["dense_ms"]))  # noqa: E731
        return cls(Ratios(float(d["rho_p"]), float(d["rho_n"])), phase(d["context"]), phase(d["action"]))

    def describe(self) -> str:
        off = [f"{name} cache off (cached {c.cached_ms:.2f} ms ≥ dense {c.dense_ms:.2f} ms)"
               for name, c in (("context", self.context), ("action", self.action)) if not c.pays]
        return f"at rho_p {self.ratios.rho_p}, rho_n {self.ratios.rho_n}: " + ("; ".join(off) if off else "both caches pay")


def median_ms(fn, reps: int = 3) -> float:
    """Median wall ms of `reps` runs of `fn` after one warm-up."""
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t))
    return sorted(times)[len(times) // 2]
