"""Typed observations: the one place a loose dict becomes model input.

Wire keys (flat, as openpi clients send them): `observation/images/<camera>` uint8 [H, W, 3],
`observation/state` float32 [Ds], `prompt` str. `Observation.from_wire` checks keys, dtypes,
shapes and values once, raising `ObservationError`; nothing after it sees a raw dict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.config import Pi05Config
from runtime.errors import ObservationError

IMAGE_PREFIX = "observation/images/"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"


@dataclass(frozen=True)
class ObservationSpec:
    cameras: tuple[str, ...]
    image_size: int
    state_dim: int

    @classmethod
    def for_model(cls, cfg: Pi05Config, state_dim: int | None = None, cameras: tuple[str, ...] | None = None):
        cams = cameras or tuple(f"cam{i}" for i in range(cfg.num_cameras))
        return cls(cams, cfg.vision.image_size, state_dim or cfg.max_state_dim)

    def as_dict(self) -> dict:
        """Flat key → {"shape", "dtype"}; what a client needs to build a valid observation."""
        s = self.image_size
        spec = {IMAGE_PREFIX + c: {"shape": [s, s, 3], "dtype": "uint8"} for c in self.cameras}
        spec[STATE_KEY] = {"shape": [self.state_dim], "dtype": "float32"}
        spec[PROMPT_KEY] = {"shape": [], "dtype": "string"}
        return spec


@dataclass(frozen=True)
class Observation:
    images: dict[str, np.ndarray]  # camera → uint8 [H, W, 3]
    state: np.ndarray  # float32 [Ds], raw (unnormalised)
    prompt: str

    @classmethod
    def from_wire(cls, d: object, spec: ObservationSpec) -> Observation:
        if not isinstance(d, dict):
            raise ObservationError(f"observation must be a map of keys to arrays, got {type(d).__name__}")
        missing = [k for k in spec.as_dict() if k not in d]
        if missing:
            raise ObservationError(f"observation is missing keys {missing}; the metadata's observation_spec lists them")
        images = {}
        s = spec.image_size
        for cam in spec.cameras:
            img = d[IMAGE_PREFIX + cam]
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != (s, s, 3):
                got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
                raise ObservationError(f"{IMAGE_PREFIX + cam} must be uint8 [{s}, {s}, 3], got {got}")
            images[cam] = img
        state = d[STATE_KEY]
        if not isinstance(state, np.ndarray) or state.dtype.kind != "f" or state.shape != (spec.state_dim,):
            got = f"{state.dtype} {state.shape}" if isinstance(state, np.ndarray) else type(state).__name__
            raise ObservationError(f"{STATE_KEY} must be float [{spec.state_dim}], got {got}")
        if not np.all(np.isfinite(state)):
            raise ObservationError(f"{STATE_KEY} holds NaN or inf; send finite joint values")
        prompt = d[PROMPT_KEY]
        if not isinstance(prompt, str) or not prompt.strip():
            raise ObservationError(f"{PROMPT_KEY} must be a non-empty string")
        return cls(images, state.astype(np.float32), prompt)

    def to_wire(self) -> dict:
        d = {IMAGE_PREFIX + c: img for c, img in self.images.items()}
        d[STATE_KEY] = self.state
        d[PROMPT_KEY] = self.prompt
        return d


def fake_observation(spec: ObservationSpec, rng: np.random.Generator, prompt: str = "move the bottle to the pad") -> Observation:
    """A valid random observation built from the spec (tests, examples, the demo)."""
    s = spec.image_size
    images = {c: rng.integers(0, 256, size=(s, s, 3), dtype=np.uint8) for c in spec.cameras}
    state = rng.uniform(-1, 1, size=spec.state_dim).astype(np.float32)
    return Observation(images, state, prompt)
