"""The denoise step being computed, shared by a model and the cache wrappers around its FFNs."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FlowState:
    """The denoise step being computed; wrappers such as the Action Cache read it."""

    step: int = -1
    num_steps: int = 0
