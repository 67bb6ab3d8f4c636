"""Ratios and presets: the cache's arithmetic, with no torch import (CLI-fast). Each family's entry size is its
config module's (runtime/<family>/config.py, torch-free too)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from runtime.errors import CacheEntryError


@dataclass(frozen=True)
class Ratios:
    rho_p: float  # fraction of visual rows recomputed per VLM layer
    rho_n: float  # fraction of expert FFN neurons evaluated at non-anchor steps

    def __post_init__(self) -> None:
        for name in ("rho_p", "rho_n"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0.0 < v <= 1.0 or math.isnan(v):
                raise CacheEntryError(f"{name} must be in (0, 1], got {v!r}")


PRESETS = {"fast": Ratios(0.2, 0.25), "default": Ratios(0.4, 0.5), "slow": Ratios(0.6, 0.75)}


def top_count(rho: float, n: int) -> int:
    """⌈ρ·n⌉, guarding against float noise such as 0.6·5 = 3.0000000000000004."""
    return min(n, max(1, math.ceil(round(rho * n, 9))))


def groups_for(num_steps: int, num_groups: int = 2) -> list[list[int]]:
    """Consecutive step groups; each group's first step is its dense anchor ({0–4}, {5–9})."""
    bounds = [round(g * num_steps / num_groups) for g in range(num_groups + 1)]
    return [list(range(bounds[g], bounds[g + 1])) for g in range(num_groups) if bounds[g] < bounds[g + 1]]




