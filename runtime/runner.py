"""A policy call's steps that differ by family, behind one interface (`Runner`).

`runtime.family.runner_for(bundle)` gives a bundle's runner. The dense policy, the deploy engine, the pack builder
and the baselines call it and never ask which family they hold:

* `front(obs)`: the part every path runs (π0.5: SigLIP to the retrieval layer; X-VLA: Florence-2) → the model's
  inputs and the retrieval key, laid out as the pack's `entries/features` row;
* `run(front, entry, ratios, noise)`: the cached call (or dense, with no entry);
* `finish(actions, obs)`: model space → the robot's targets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from runtime.observation import Observation


@dataclass
class Front:
    """One call's inputs after the part every path runs (SigLIP to the retrieval layer, or Florence-2)."""

    inputs: Any  # the family's model inputs (batch 1)
    key: np.ndarray  # float32 [F]: the retrieval query, laid out as the pack's `entries/features` row
    front_ms: float


@dataclass
class Capture:
    """One dense call with its FFNs recorded (profiling's coverage): per cached layer the context rows' FFN input
    and output, and the action FFNs' neuron contributions."""

    key: np.ndarray  # float32 [F]: the retrieval key
    x: list[torch.Tensor]  # per layer [P, D]: the context rows' FFN input
    y: list[torch.Tensor]  # per layer [P, D]: their FFN output
    contributions: torch.Tensor  # [T, layers, F]


@dataclass
class FidelityCall:
    """One stored entry run densely, resampled and cached against a reference entry (validate's fidelity check):
    model-space chunks [1, C, ≥A] after the family's output transform, and per cached layer what the Context and
    Action Caches choose from."""

    dense: torch.Tensor
    resampled: torch.Tensor  # dense from other noise: the spread the cache's error is judged against
    approx: torch.Tensor  # cached, from the reference
    x: list[torch.Tensor]  # per cached layer [P, D]: the context rows' FFN input
    y: list[torch.Tensor]
    x_ref: list[torch.Tensor]  # the reference's
    y_ref: list[torch.Tensor]
    contributions: torch.Tensor  # [T, layers, F] of the dense call
    masks: list  # the reference's [layer][group] neuron masks


@dataclass
class RunStats:
    rows_recomputed: list[int]  # per VLM layer (π0.5) or block (X-VLA): rows recomputed (most over steps)
    visual_rows: int  # visual/context rows the Context Cache chooses among
    neurons_used: list[int]  # per expert layer or block: fewest neurons evaluated at a step
    prefill_ms: float
    denoise_ms: float
    gather_ms: float
    steps_skipped: list[int] = field(default_factory=list)  # denoising steps that reused the previous prediction


def tensor_bytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


class Runner:
    """What every family's runner shares: the bundle, its model and family, the cache driver over it. A family's
    runner (runtime/<family>/runner.py) adds `front`, `noise`, `dense`, `run`, `calibrate`, `spot_check`, the pack
    builder's `pack_entry`/`pack_attrs`, profile's `capture`, validate's `fidelity_call`/`consistency`, and the
    baselines' `entry_from_call`, `flow_state`, `resume` (docs/adding_a_family.md)."""

    def __init__(self, bundle, cached):
        self.bundle, self.model, self.cached = bundle, bundle.model, cached
        self.family = bundle.family_spec  # asked of the registry once, not at every reconstruction

    def check_skip_steps(self, n: int) -> None:
        """Refuse a step-skipping request this family's entries cannot serve."""
        from runtime.errors import ConfigError

        if n < 0:
            raise ConfigError(f"skip_steps {n}: give 0 or more steps")
        if n and not self.family.skips_steps:
            raise ConfigError(f"skip_steps {n}: {self.family.label} entries hold no per-step predictions of their "
                              "reference to choose skipped steps from; serve it with skip_steps 0")

    def prepare(self, entry, rho_n: float) -> float:
        """Gather an entry's masked weights (idempotent, in a gap) → ms spent."""
        return self.cached.prepare(entry, rho_n)

    def read(self, pack, i: int):
        """Entry i's stored inputs (raises on a damaged chunk or value)."""
        return self.family.read_entry(pack, i)

    def rebuild(self, stored, rho_n: float, i: int):
        """Stored inputs → a full reference entry of this model (one dense prefill or replay)."""
        return self.family.rebuild_entry(self.model, stored, rho_n, i)

    def held_bytes(self, entry) -> int:
        """An entry's bytes in memory, the weights gathered for its masks included."""
        return entry.nbytes() + tensor_bytes(t for w in entry._gathered.values() for t in w.weights())

    def retrieval_keys(self, observations: list[Observation], batch: int = 32) -> np.ndarray:
        """The retrieval key of each observation → float32 [N, F] (clustering's model features)."""
        return np.stack([self.front(o).key for o in observations])

    def finish(self, actions: torch.Tensor, obs: Observation) -> np.ndarray:
        """Model-space chunk → the robot's targets for the call `obs` (its dims, unnormalised, relative joints
        made absolute with the call's own state)."""
        from runtime.policy import finish_actions

        return finish_actions(self.bundle, actions, [obs.state])
