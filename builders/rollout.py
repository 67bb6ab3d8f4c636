"""Closed-loop episodes on the workstation with any actor: the scripted expert, a runtime
policy (embedded model, checkpoint, cached or baseline), or a remote openpi server.

The robot asks the policy for an action chunk every `n_action_steps` steps and executes
that many actions of it (openpi/LeRobot's action-chunk execution).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from builders.workstation import StationConfig, Workstation
from runtime.observation import Observation


class Actor(Protocol):
    name: str

    def start(self, station: Workstation, seed: int) -> None: ...

    def act(self, obs: dict, t: int, n: int) -> tuple[np.ndarray, dict]: ...


class ExpertActor:
    """The scripted expert (privileged, closed-loop): its chunk is its own rollout from the current state."""

    name = "expert"

    def start(self, station: Workstation, seed: int) -> None:
        self.expert = station.expert()

    def act(self, obs: dict, t: int, n: int) -> tuple[np.ndarray, dict]:
        return self.expert.chunk(n), {}


class PolicyActor:
    """Any runtime policy with `infer(Observation) -> {"actions": [C, D], ...}` and `reset()`."""

    def __init__(self, policy, name: str | None = None):
        self.policy = policy
        self.name = name or getattr(policy, "name", "policy")

    def start(self, station: Workstation, seed: int) -> None:
        self.policy.reset()

    def act(self, obs: dict, t: int, n: int) -> tuple[np.ndarray, dict]:
        out = self.policy.infer(Observation(obs["images"], obs["state"], obs["task"]))
        info = {k: v for k, v in out.items() if k != "actions"}
        return np.asarray(out["actions"], dtype=np.float32), info


@dataclass
class Frame:
    images: dict[str, np.ndarray]
    state: np.ndarray
    action: np.ndarray
    call: int  # policy-call index within the episode, -1 between calls


@dataclass
class Episode:
    task: str
    instruction: str
    seed: int
    region: int
    success: bool
    steps: int
    calls: int
    frames: list[Frame] = field(default_factory=list)
    stalled: bool = False  # the policy reported the robot stalled: the episode ends as a failure (paper §4.2)
    call_ms: list[float] = field(default_factory=list)
    call_info: list[dict] = field(default_factory=list)


def run_episode(config: StationConfig, actor: Actor, seed: int, region: int, n_action_steps: int,
                keep_frames: bool = True, on_step: Callable[[int], None] | None = None) -> Episode:
    """One episode on `config`'s station (synthetic or Meta-World: anything with `make()`)."""
    station = config.make()
    try:
        return _run(station, actor, seed, region, n_action_steps, keep_frames, on_step)
    finally:
        station.close()


def _run(station, actor: Actor, seed: int, region: int, n_action_steps: int, keep_frames: bool,
         on_step: Callable[[int], None] | None) -> Episode:
    config = station.config
    obs = station.reset(seed, region)
    actor.start(station, seed)
    ep = Episode(config.task, station.instruction, seed, station.region, False, 0, 0)
    chunk, pos = None, 0
    for t in range(config.max_steps):
        call = -1
        if chunk is None or pos >= min(n_action_steps, len(chunk)):
            t0 = time.perf_counter()
            chunk, info = actor.act(obs, t, n_action_steps)
            ep.call_ms.append(1e3 * (time.perf_counter() - t0))
            ep.call_info.append(info)
            call, pos = ep.calls, 0
            ep.calls += 1
            if (info.get("rmuscle") or {}).get("stalled"):
                ep.stalled = True
                break
        action = chunk[pos]
        pos += 1
        if keep_frames:
            ep.frames.append(Frame(obs["images"], obs["state"], action.copy(), call))
        obs, done = station.step(action)
        ep.steps = t + 1
        if on_step:
            on_step(t)
        if station.success():
            ep.success = True
            break
        if done:
            break
    return ep
