"""Policies: input transforms + one shared model + output transforms (openpi's `Policy` shape).

`Bundle` is what a checkpoint gives: model, tokenizer, normaliser, observation spec and the
real action dimension. `DensePolicy` runs the plain model; cached policies and baselines wrap
the same bundle and differ only in how they run the model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from runtime.model import Pi05
from runtime.observation import Observation, ObservationSpec, STATE_KEY
from runtime.preprocess import Normalizer, Tokenizer, build_prompt, discretize_state, load_tokenizer, tokenize

ACTION_KEY = "action"
EMBEDDED = "embedded"
EMBEDDED_CAMERAS = ("cam_high", "cam_wrist")  # the workstation's cameras the embedded model sees


@dataclass
class Bundle:
    model: Pi05
    tokenizer: Tokenizer
    normalizer: Normalizer
    spec: ObservationSpec
    action_dim: int
    source: str = EMBEDDED
    meta: dict = field(default_factory=dict)

    @property
    def cfg(self):
        return self.model.cfg

    def fingerprint(self) -> str:
        """Model identity for packs: architecture hash + weights content hash."""
        if "fingerprint" not in self.meta:
            from runtime.checkpoint import weights_hash

            self.meta["fingerprint"] = f"{self.cfg.fingerprint()}-{weights_hash(self.model)}"
        return self.meta["fingerprint"]


@dataclass
class ModelInputs:
    images: list[torch.Tensor]  # per camera [B, 3, H, W] in [-1, 1]
    img_masks: list[torch.Tensor]  # per camera bool [B]
    tokens: torch.Tensor  # int64 [B, L]
    masks: torch.Tensor  # bool [B, L]

    def as_args(self):
        return self.images, self.img_masks, self.tokens, self.masks


def load_bundle(source: str | Path = EMBEDDED, config: str | None = None, tokenizer: str | Path | None = None) -> Bundle:
    """`"embedded"` → the model shipped with rMuscle; else a LeRobot pi05 checkpoint directory."""
    if str(source) == EMBEDDED:
        return embedded_bundle()
    from runtime.checkpoint import read_lerobot_config
    from runtime.preprocess import load_normalizer

    path = Path(source)
    model = Pi05.from_checkpoint(path, config=config)
    conf = read_lerobot_config(path)
    cams = tuple(k.removeprefix("observation.images.") for k, f in conf.get("input_features", {}).items()
                 if f.get("type") == "VISUAL") or None
    state_dim = (conf.get("input_features", {}).get("observation.state") or {}).get("shape", [model.cfg.max_state_dim])[0]
    action_dim = (conf.get("output_features", {}).get(ACTION_KEY) or {}).get("shape", [model.cfg.max_action_dim])[0]
    tok_file = tokenizer or next((p for p in (path / "tokenizer.json", path / "tokenizer.model") if p.is_file()), None)
    return Bundle(model, load_tokenizer(tok_file), load_normalizer(path, conf),
                  ObservationSpec.for_model(model.cfg, state_dim, cams), int(action_dim), source=str(path))


EMBEDDED_DIR = Path(__file__).parent / "assets" / "embedded"


def embedded_bundle() -> Bundle:
    """The embedded default: the trained `tiny` policy shipped in runtime/assets/embedded.

    (A source tree without those weights falls back to seeded random weights, so the tools
    still run; `training.json` there says how the shipped ones were made.)
    """
    if (EMBEDDED_DIR / "model.safetensors").is_file():
        bundle = load_bundle(EMBEDDED_DIR)
        bundle.source = EMBEDDED
        return bundle
    model = Pi05.from_config("tiny", seed=0)
    spec = ObservationSpec.for_model(model.cfg, 14, cameras=EMBEDDED_CAMERAS)
    return Bundle(model, load_tokenizer(None), Normalizer.identity(), spec, action_dim=14)


def prepare_inputs(bundle: Bundle, observations: list[Observation]) -> ModelInputs:
    """Observations → model inputs: images to [-1, 1] CHW, state normalised → bins → prompt → tokens."""
    images, masks = [], []
    for cam in bundle.spec.cameras:
        batch = np.stack([o.images[cam] for o in observations])  # [B, H, W, 3] uint8
        img = torch.from_numpy(batch).permute(0, 3, 1, 2).float() / 255.0 * 2.0 - 1.0  # [B, 3, H, W]
        images.append(img)
        masks.append(torch.ones(len(observations), dtype=torch.bool))
    tokens, tmask = prompt_tokens(bundle, [o.state for o in observations], [o.prompt for o in observations])
    return ModelInputs(images, masks, torch.from_numpy(tokens), torch.from_numpy(tmask))


def prompt_tokens(bundle: Bundle, states: list[np.ndarray], tasks: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Raw states + task texts → prompt tokens int64 [B, L] and mask bool [B, L] (state normalised,
    discretised into the prompt, tokenized)."""
    cfg = bundle.cfg
    state = np.stack([bundle.normalizer.normalize(STATE_KEY.replace("/", "."), s) for s in states])
    bins = discretize_state(np.clip(state, -1.0, 1.0), cfg.max_state_dim)
    prompts = [build_prompt(t, b) for t, b in zip(tasks, bins)]
    return tokenize(prompts, bundle.tokenizer, cfg.tokenizer_max_length)


def finish_actions(bundle: Bundle, actions: torch.Tensor) -> np.ndarray:
    """Model output [B, C, A] → unnormalised actions [B, C, action_dim]."""
    a = actions[..., : bundle.action_dim].float().cpu().numpy()
    return bundle.normalizer.unnormalize(ACTION_KEY, a)


class DensePolicy:
    """The plain model: every call computes the full prefill and all denoise steps."""

    name = "vanilla"

    def __init__(self, bundle: Bundle, seed: int = 0):
        self.bundle = bundle
        self.seed = seed
        self.reset()

    def noise(self) -> torch.Tensor:
        """Fresh flow noise each call, from a generator that `reset()` reseeds (reproducible episodes)."""
        cfg = self.bundle.cfg
        return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=self._gen)

    def infer(self, obs: Observation, episode_start: bool = False) -> dict:
        if episode_start:
            self.reset()
        t0 = time.perf_counter()
        inputs = prepare_inputs(self.bundle, [obs])
        with torch.inference_mode():
            t1 = time.perf_counter()
            prefix = self.bundle.model.prefill(*inputs.as_args())
            t2 = time.perf_counter()
            actions = self.bundle.model.denoise(prefix, self.noise())
            t3 = time.perf_counter()
        out = finish_actions(self.bundle, actions)[0]
        return {"actions": out, "policy_timing": {
            "preprocess_ms": 1e3 * (t1 - t0), "prefill_ms": 1e3 * (t2 - t1), "denoise_ms": 1e3 * (t3 - t2),
            "infer_ms": 1e3 * (time.perf_counter() - t0)}}

    def reset(self) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)
