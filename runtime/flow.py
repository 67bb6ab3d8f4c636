"""The denoise step being computed, shared by a model and the cache wrappers around its FFNs."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FlowState:
    """The denoise step being computed; wrappers such as the Action Cache read it."""

    step: int = -1
    num_steps: int = 0


class KeepSteps:
    """A sampler hook that computes every step and keeps each step's prediction, in order (`predictions`)."""

    def __init__(self):
        self.predictions: list = []

    def __call__(self, step: int, x_t, predict):
        self.predictions.append(predict())
        return self.predictions[-1]


class ReuseSteps:
    """A sampler hook (`step_hook(step, x_t, predict)`): the steps in `skip` reuse the latest computed prediction
    instead of running the model; step 0 always computes."""

    def __init__(self, skip=()):
        self.skip = frozenset(skip)
        self._last = None

    def reuses(self, step: int) -> bool:
        return step in self.skip

    def __call__(self, step: int, x_t, predict):
        if step == 0 or self._last is None or not self.reuses(step):
            self._last = predict()
        return self._last
