"""Typed observations: the one place a loose dict becomes model input.

Three wire forms are accepted, as robots send them:

* openpi's flat keys: `observation/images/<camera>`, `observation/state`, `prompt`;
* openpi's nested form (its ALOHA client): `images: {<camera>: …}`, `state`, `prompt`;
* LeRobot's dotted keys: `observation.images.<camera>`, `observation.state`, `task` (or `prompt`).

Images are uint8, HWC or CHW, at any size: they are kept native here (recording stores them so)
and resized with padding to the model's input once, in `runtime.policy.prepare_inputs`.
`Observation.from_wire` checks keys, dtypes, shapes and values, raising `ObservationError`;
nothing after it sees a raw dict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.errors import ObservationError

IMAGE_PREFIX = "observation/images/"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
DOTTED_IMAGE_PREFIX, DOTTED_STATE_KEY, DOTTED_TASK_KEY = "observation.images.", "observation.state", "task"
MAX_PROMPT_CHARS = 4096  # far below the frame limit: a tokenizer's regex holds the GIL for the whole text
MAX_IMAGE_SIDE = 4096
FORMS = {
    "openpi_flat": {"images": IMAGE_PREFIX + "<camera>", "state": STATE_KEY, "prompt": PROMPT_KEY},
    "openpi_nested": {"images": "images: {<camera>: array}", "state": "state", "prompt": PROMPT_KEY},
    "lerobot": {"images": DOTTED_IMAGE_PREFIX + "<camera>", "state": DOTTED_STATE_KEY,
                "prompt": f"{DOTTED_TASK_KEY} (or {PROMPT_KEY})"},
}


@dataclass(frozen=True)
class ObservationSpec:
    cameras: tuple[str, ...]
    image_size: int  # the model's input; other sizes are resized with padding
    state_dim: int
    # (robot camera, checkpoint camera) pairs where the robot names a camera differently (`serve --camera-map`)
    camera_map: tuple[tuple[str, str], ...] = ()

    def wire_name(self, camera: str) -> str:
        """The name a client sends checkpoint camera `camera` under."""
        return next((robot for robot, ckpt in self.camera_map if ckpt == camera), camera)

    def with_camera_map(self, mapping: dict[str, str]) -> ObservationSpec:
        """This spec with the robot's names for some cameras ({robot camera: checkpoint camera}); a name the
        checkpoint lacks, or two robot cameras for one, is refused naming the checkpoint's cameras."""
        from dataclasses import replace

        unknown = sorted(set(mapping.values()) - set(self.cameras))
        if unknown:
            raise ValueError(f"--camera-map names checkpoint cameras {unknown} the model lacks (it has {list(self.cameras)})")
        if len(set(mapping.values())) < len(mapping):
            raise ValueError(f"--camera-map maps two robot cameras onto one checkpoint camera: {mapping}")
        return replace(self, camera_map=tuple(sorted(mapping.items())))

    def as_dict(self) -> dict:
        """Flat key → {"shape", "dtype", …}; what a client needs to build a valid observation (the shape
        given is the model's input size; any size and CHW are accepted too)."""
        s = self.image_size
        spec = {IMAGE_PREFIX + self.wire_name(c): {"shape": [s, s, 3], "dtype": "uint8", "layouts": ["HWC", "CHW"],
                                                   "any_size": True} for c in self.cameras}
        spec[STATE_KEY] = {"shape": [self.state_dim], "dtype": "float32"}
        spec[PROMPT_KEY] = {"shape": [], "dtype": "string", "max_chars": MAX_PROMPT_CHARS}
        return spec


@dataclass(frozen=True)
class Observation:
    images: dict[str, np.ndarray]  # camera → uint8 [H, W, 3], native size
    state: np.ndarray  # float32 [Ds], raw (unnormalised)
    prompt: str

    @classmethod
    def from_wire(cls, d: object, spec: ObservationSpec) -> Observation:
        if not isinstance(d, dict):
            raise ObservationError(f"observation must be a map of keys to arrays, got {type(d).__name__}")
        form, images, state, prompt = _split_form(d, spec)
        out = {cam: _image(images[cam], name) for cam, name in zip(spec.cameras, _image_names(form, spec))}
        key = FORMS[form]["state"]
        if not isinstance(state, np.ndarray) or state.dtype.kind != "f" or state.shape != (spec.state_dim,):
            got = f"{state.dtype} {state.shape}" if isinstance(state, np.ndarray) else type(state).__name__
            raise ObservationError(f"{key} must be float [{spec.state_dim}], got {got}")
        with np.errstate(over="ignore", invalid="ignore"):
            state32 = state.astype(np.float32)
        if not np.all(np.isfinite(state32)):  # after the cast: 1e300 in float64 is inf in float32
            raise ObservationError(f"{key} holds NaN or inf (or values beyond float32); send finite joint values")
        if not isinstance(prompt, str) or not prompt.strip():
            raise ObservationError(f"{FORMS[form]['prompt']} must be a non-empty string")
        if len(prompt) > MAX_PROMPT_CHARS:
            raise ObservationError(f"prompt of {len(prompt)} characters exceeds the {MAX_PROMPT_CHARS}-character limit")
        return cls(out, state32, prompt)

    def to_wire(self) -> dict:
        d = {IMAGE_PREFIX + c: img for c, img in self.images.items()}
        d[STATE_KEY] = self.state
        d[PROMPT_KEY] = self.prompt
        return d


def _split_form(d: dict, spec: ObservationSpec) -> tuple[str, dict, object, object]:
    """Which of the three forms `d` is, and its images (checkpoint camera → array), state and prompt."""
    wire = {c: spec.wire_name(c) for c in spec.cameras}
    if isinstance(d.get("images"), dict) or "state" in d:
        form = "openpi_nested"
        raw = d.get("images")
        if not isinstance(raw, dict):
            raise ObservationError("observation has 'state' but no 'images' map; send images: {camera: array}")
        sent = {(k.decode("utf-8", "replace") if isinstance(k, bytes) else k): v for k, v in raw.items()}
        state, prompt = d.get("state"), d.get(PROMPT_KEY)
        others = (["state"] if state is None else []) + ([PROMPT_KEY] if prompt is None else [])
    else:
        form = "lerobot" if any(isinstance(k, str) and k.startswith(DOTTED_IMAGE_PREFIX) for k in d) \
            or DOTTED_STATE_KEY in d else "openpi_flat"
        prefix = DOTTED_IMAGE_PREFIX if form == "lerobot" else IMAGE_PREFIX
        sent = {k.removeprefix(prefix): v for k, v in d.items() if isinstance(k, str) and k.startswith(prefix)}
        if form == "lerobot":
            state, prompt = d.get(DOTTED_STATE_KEY), d.get(DOTTED_TASK_KEY, d.get(PROMPT_KEY))
            others = ([DOTTED_STATE_KEY] if state is None else []) + ([DOTTED_TASK_KEY] if prompt is None else [])
        else:
            state, prompt = d.get(STATE_KEY), d.get(PROMPT_KEY)
            others = ([STATE_KEY] if state is None else []) + ([PROMPT_KEY] if prompt is None else [])
    names = _image_names(form, spec)
    missing = [n for c, n in zip(spec.cameras, names) if wire[c] not in sent]
    if missing:
        raise ObservationError(f"observation lacks cameras {missing}{' and ' + str(others) if others else ''}: it sent "
                               f"cameras {sorted(sent)}, the model expects {[wire[c] for c in spec.cameras]} (the "
                               "metadata's observation_spec; `rmuscle serve --camera-map ROBOT=CHECKPOINT` renames)")
    if others:
        raise ObservationError(f"observation is missing keys {others}; the metadata's observation_spec lists them")
    return form, {c: sent[wire[c]] for c in spec.cameras}, state, prompt


def _image_names(form: str, spec: ObservationSpec) -> list[str]:
    pattern = {"openpi_flat": IMAGE_PREFIX + "{}", "openpi_nested": "images.{}", "lerobot": DOTTED_IMAGE_PREFIX + "{}"}[form]
    return [pattern.format(spec.wire_name(c)) for c in spec.cameras]


def _image(img: object, name: str) -> np.ndarray:
    """uint8 HWC or CHW (3 channels, any size) → uint8 [H, W, 3]."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or 3 not in (img.shape[0], img.shape[-1]):
        got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
        raise ObservationError(f"{name} must be uint8 [H, W, 3] or [3, H, W], got {got}")
    hwc = img if img.shape[-1] == 3 else np.ascontiguousarray(img.transpose(1, 2, 0))
    if min(hwc.shape[:2]) < 1 or max(hwc.shape[:2]) > MAX_IMAGE_SIDE:
        raise ObservationError(f"{name} is {hwc.shape[0]}x{hwc.shape[1]}; sides must be 1..{MAX_IMAGE_SIDE} pixels")
    return hwc


def fake_observation(spec: ObservationSpec, rng: np.random.Generator, prompt: str = "move the bottle to the pad",
                     size: tuple[int, int] | None = None) -> Observation:
    """A valid random observation built from the spec (tests, examples, the demo); `size` (H, W)
    other than the model's input makes a native-sized camera frame."""
    h, w = size or (spec.image_size, spec.image_size)
    images = {c: rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for c in spec.cameras}
    state = rng.uniform(-1, 1, size=spec.state_dim).astype(np.float32)
    return Observation(images, state, prompt)
