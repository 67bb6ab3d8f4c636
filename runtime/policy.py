"""Policies: input transforms + one shared model + output transforms (openpi's `Policy` shape).

`Bundle` is what a checkpoint gives: model, tokenizer, normaliser, observation spec and the
real action dimension. `DensePolicy` runs the plain model; cached policies and baselines wrap
the same bundle and differ only in how they run the model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from runtime.arrays import to_numpy
from runtime.lerobot_format import LeRobotFormat
from runtime.observation import Observation, ObservationSpec
from runtime.preprocess import Normalizer, Tokenizer
from runtime.sources import EMBEDDED, EMBEDDED_CAMERAS, EMBEDDED_XVLA, check_model, location  # noqa: F401

ACTION_KEY = "action"


@dataclass
class Bundle:
    model: torch.nn.Module  # a registered family's model (runtime/family.py)
    tokenizer: Tokenizer  # π0.5: PaliGemma's or the shipped one; X-VLA: BART's (a transformers tokenizer)
    normalizer: Normalizer
    spec: ObservationSpec
    action_dim: int
    source: str = EMBEDDED
    meta: dict = field(default_factory=dict)
    n_action_steps: int | None = None  # actions executed per call (the checkpoint's); None: the whole chunk
    # what the LeRobot that wrote the checkpoint does at a call (runtime/lerobot_format.py); a model built in
    # memory follows LeRobot 0.4's conventions, as rMuscle's own exports do
    format: LeRobotFormat = field(default_factory=lambda: LeRobotFormat("0.4", "built in memory (LeRobot 0.4's conventions)"))

    def __post_init__(self) -> None:
        self.fingerprint()  # from the tensors as loaded: before a cast, or a cache wrapper renames their keys

    @property
    def cfg(self):
        return self.model.cfg

    @property
    def family_spec(self):
        """The model's family (runtime.family.Family); a model of no registered family is refused."""
        from runtime.family import family_of_model

        return family_of_model(self.model)

    @property
    def family(self) -> str:
        """The family's registered name, as packs record it ("pi05", "xvla")."""
        return self.family_spec.name

    @property
    def precision(self):
        """How the model runs (runtime.precision.Precision): as cast by `with_precision`, else as loaded."""
        from runtime.precision import Precision

        return self.meta.get("precision") or Precision(self.cfg.dtype, self.cfg.dtype, "the checkpoint's")

    @property
    def call_every(self) -> int:
        """Frames between policy calls when the robot executes `n_action_steps` of each chunk."""
        return int(self.n_action_steps or self.cfg.chunk_size)

    def fingerprint(self) -> str:
        """Model identity for packs: architecture hash + weights content hash, taken when the bundle is made."""
        if "fingerprint" not in self.meta:
            from runtime.checkpoint import weights_hash

            self.meta["fingerprint"] = f"{self.cfg.fingerprint()}-{weights_hash(self.model)}"
        return self.meta["fingerprint"]


def load_bundle(source: str | Path | Bundle = EMBEDDED, config: str | None = None,
                tokenizer: str | Path | None = None, dtype: str | None = None,
                lerobot_version: str | None = None) -> Bundle:
    """`"embedded"` → the π0.5 shipped with rMuscle, `"embedded-xvla"` → its X-VLA, `"embedded-metaworld"` → the
    π0.5 trained on Meta-World; else a LeRobot pi05
    or xvla checkpoint directory (the family from its config.json's `type`).

    `dtype` ("auto", "float32", "bfloat16"; runtime/precision.py) casts the loaded model to run in
    that precision; None keeps the checkpoint's. Nothing falls back silently: a checkpoint without
    a tokenizer needs `tokenizer` (PaliGemma's SentencePiece `tokenizer.model`), and one whose
    config normalises state or actions needs the statistics LeRobot saves beside it
    (`policy_preprocessor*`). `lerobot_version` ("0.4" | "0.5" | "0.6") settles which LeRobot wrote a
    checkpoint whose files cannot tell (runtime/lerobot_format.py); the bundle's `format` says what it changes."""
    if isinstance(source, Bundle):
        return source if dtype is None else with_precision(source, dtype)
    family = check_model(source, config, tokenizer, lerobot_version)  # from the files, before any tensor is read
    if str(source) in family.embedded_names():
        bundle = embedded_bundle(str(source))
        return bundle if dtype is None else with_precision(bundle, dtype)
    if dtype is not None:
        return with_precision(load_bundle(source, config, tokenizer, lerobot_version=lerobot_version), dtype)
    bundle = family.load_bundle(Path(source), config, tokenizer, lerobot_version)
    # how to load it again, for the datasets and packs made with it (runtime.sources.location: from anywhere)
    bundle.meta["load_options"] = {"config": config, "tokenizer": location(tokenizer) if tokenizer else None,
                                   "lerobot_version": lerobot_version}
    return bundle


def with_precision(bundle: Bundle, dtype: str) -> Bundle:
    """`bundle` run in `dtype` (resolved by runtime.precision; "auto" included), in place. The
    fingerprint stays the checkpoint's: the bundle took it when it was made, so a pack names the model
    it was built from whatever precision either side runs in (the pack records its own)."""
    from runtime.precision import resolve

    precision = resolve(dtype)
    if precision.dtype != bundle.cfg.dtype:
        bundle.model.to_precision(precision.dtype)
    bundle.meta["precision"] = precision
    return bundle


def embedded_bundle(name: str = EMBEDDED) -> Bundle:
    """An embedded policy: the trained π0.5 shipped in runtime/assets/embedded, the X-VLA in
    assets/embedded_xvla, the π0.5 trained on Meta-World in assets/embedded_metaworld (`training.json` beside each
    says how it was made): its family's `embedded_path(name)`. Missing weights are a broken install, refused."""
    from runtime.family import family_of_embedded

    where = family_of_embedded(name).embedded_path(name)
    if not (where / "model.safetensors").is_file():
        from runtime.errors import CheckpointError

        raise CheckpointError(f"the embedded policy's weights are missing from {where}; reinstall rMuscle "
                              "(pip install -e .) or pass --model CHECKPOINT_DIR")
    bundle = load_bundle(where)
    bundle.source = name
    return bundle


def finish_actions(bundle: Bundle, actions: torch.Tensor, states: list[np.ndarray]) -> np.ndarray:
    """Model output [B, C, A] → the robot's targets [B, C, action_dim]: unnormalised, then, for a checkpoint
    with relative actions, each call's raw state added on its relative joints (LeRobot's
    `absolute_actions_processor`, in float32 as it does)."""
    a = bundle.normalizer.unnormalize(ACTION_KEY, to_numpy(actions[..., : bundle.action_dim]))
    mask = bundle.format.relative_joints
    if mask is not None:
        offset = np.stack([np.asarray(s, np.float32)[: len(mask)] for s in states]) * np.asarray(mask, np.float32)
        a = a.copy()
        a[..., : len(mask)] += offset[:, None, :]
    return a


def padded_history(states: list[np.ndarray], length: int) -> np.ndarray:
    """The last `length` joint states, oldest first ([L, D]), padded at the front with the first one:
    retrieval's rerank key, as packs store it and deploy builds it."""
    states = list(states)[-length:]
    return np.stack([states[0]] * (length - len(states)) + states)


class Policy(Protocol):
    """What the server, the evaluation and the recorder drive: openpi's `infer`/`reset`, plus `settle`
    (let background work use the time the robot executes a chunk) and `close`."""

    name: str

    def infer(self, obs: Observation, episode_start: bool = False) -> dict: ...

    def reset(self) -> None: ...

    def settle(self, timeout_ms: float | None = None) -> bool: ...

    def close(self) -> None: ...


class PolicyBase:
    """`Policy`'s defaults: nothing to reset, settle or close."""

    name = "policy"

    def reset(self) -> None:
        pass

    def settle(self, timeout_ms: float | None = None) -> bool:
        return True

    def close(self) -> None:
        pass


class DensePolicy(PolicyBase):
    """The plain model: every call computes the full prefill and all denoise steps (Vanilla).

    `step_hook` (the baselines' way in) is handed to the sampler: see `Pi05.denoise`, `XVLA.denoise`. The reply's
    `vit_ms` is the front every path runs (SigLIP to the retrieval layer; X-VLA's Florence-2), `prefill_ms` the rest
    of the prefill (X-VLA has none), as in the cached policy's reply."""

    name = "vanilla"

    def __init__(self, bundle: Bundle, seed: int = 0, step_hook=None, name: str | None = None):
        from runtime.family import runner_for

        self.bundle = bundle
        self.seed = seed
        self.step_hook = step_hook
        self.name = name or self.name
        self._runner = runner_for(bundle)
        self.reset()

    def noise(self) -> torch.Tensor:
        """Fresh flow noise each call, from a generator that `reset()` reseeds (reproducible episodes)."""
        return self._runner.noise(self._gen)

    def infer(self, obs: Observation, episode_start: bool = False, noise: torch.Tensor | None = None) -> dict:
        """One call → {"actions": the robot's targets [chunk, action_dim], "policy_timing"}. `noise` replaces
        the generator's draw (the episode's generator does not advance then)."""
        if episode_start:
            self.reset()
        noise = self.noise() if noise is None else noise
        t0 = time.perf_counter()
        front = self._runner.front(obs)
        actions, prefill_ms, denoise_ms = self._runner.dense(front, noise, self.step_hook)
        infer_ms = 1e3 * (time.perf_counter() - t0)
        return {"actions": self._runner.finish(actions, obs)[0], "policy_timing": {
            "preprocess_ms": infer_ms - front.front_ms - prefill_ms - denoise_ms, "vit_ms": front.front_ms,
            "prefill_ms": prefill_ms, "denoise_ms": denoise_ms, "infer_ms": infer_ms}}

    def reset(self) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)


def predict_chunk(bundle: Bundle, observation: Observation | dict, noise: torch.Tensor | np.ndarray | None = None,
                  ) -> np.ndarray:
    """One observation → the robot-space action chunk float32 [chunk, action_dim], after every output transform
    the checkpoint asks for (unnormalise; relative joints made absolute with the observation's state).

    `observation`: an `Observation`, or a wire dict in any form `Observation.from_wire` takes (LeRobot's
    `observation.images.<cam>` / `observation.state` / `task` included), images uint8 at native size. `noise`
    (float32 [1, chunk, max_action_dim]) makes the call deterministic; None draws it from torch's global
    generator. The dense model runs: the one path every cached call is checked against."""
    obs = observation if isinstance(observation, Observation) else Observation.from_wire(observation, bundle.spec)
    policy = DensePolicy(bundle, seed=int(torch.randint(0, 2**31 - 1, ())))  # its draw, when no noise is given
    return policy.infer(obs, noise=None if noise is None else torch.as_tensor(noise, dtype=torch.float32))["actions"]
