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
import torch.nn.functional as F

from runtime.arrays import to_numpy
from runtime.lerobot_format import LeRobotFormat
from runtime.model import Pi05
from runtime.observation import Observation, ObservationSpec, STATE_KEY
from runtime.sources import EMBEDDED, EMBEDDED_CAMERAS, EMBEDDED_XVLA, check_model, checkpoint_features, location  # noqa: F401
from runtime.preprocess import Normalizer, Tokenizer, build_prompt, discretize_state, load_tokenizer, tokenize

ACTION_KEY = "action"


@dataclass
class Bundle:
    model: Pi05  # or runtime.xvla.XVLA (`family` says which)
    tokenizer: Tokenizer  # X-VLA: BART's (a transformers tokenizer)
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
    def family(self) -> str:
        """"pi05" or "xvla" (runtime.pack's names), as packs record it."""
        return "pi05" if isinstance(self.model, Pi05) else "xvla"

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


@dataclass
class ModelInputs:
    images: list[torch.Tensor]  # per camera [B, 3, H, W] in [-1, 1]
    img_masks: list[torch.Tensor]  # per camera bool [B]
    tokens: torch.Tensor  # int64 [B, L]
    masks: torch.Tensor  # bool [B, L]

    def as_args(self):
        return self.images, self.img_masks, self.tokens, self.masks


def load_bundle(source: str | Path | Bundle = EMBEDDED, config: str | None = None,
                tokenizer: str | Path | None = None, dtype: str | None = None,
                lerobot_version: str | None = None) -> Bundle:
    """`"embedded"` → the π0.5 shipped with rMuscle, `"embedded-xvla"` → its X-VLA; else a LeRobot pi05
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
    if str(source) in (EMBEDDED, EMBEDDED_XVLA):
        bundle = embedded_bundle(str(source))
        return bundle if dtype is None else with_precision(bundle, dtype)
    if dtype is not None:
        return with_precision(load_bundle(source, config, tokenizer, lerobot_version=lerobot_version), dtype)
    bundle = _checkpoint_bundle(Path(source), family, config, tokenizer, lerobot_version)
    # how to load it again, for the datasets and packs made with it (runtime.sources.location: from anywhere)
    bundle.meta["load_options"] = {"config": config, "tokenizer": location(tokenizer) if tokenizer else None,
                                   "lerobot_version": lerobot_version}
    return bundle


def _checkpoint_bundle(path: Path, family: str, config: str | None, tokenizer: str | Path | None,
                       lerobot_version: str | None) -> Bundle:
    from runtime.checkpoint import load_pi05, read_lerobot_config
    from runtime.preprocess import load_normalizer

    if family == "xvla":
        return xvla_bundle(path, tokenizer, lerobot_version)
    model, fmt = load_pi05(path, config, lerobot_version)
    conf = read_lerobot_config(path)
    cams, state_dim, action_dim = checkpoint_features(conf, model.cfg.max_state_dim, model.cfg.max_action_dim)
    return Bundle(model, checkpoint_tokenizer(path, tokenizer, model.cfg.vocab_size), load_normalizer(path, conf),
                  ObservationSpec.for_model(model.cfg, state_dim, cams or None), action_dim, source=location(path),
                  n_action_steps=conf.get("n_action_steps"), format=fmt)


def xvla_bundle(path: Path, tokenizer: str | Path | None, lerobot_version: str | None = None) -> Bundle:
    """A LeRobot XVLAPolicy checkpoint: the model, BART's tokenizer (`tokenizer`, else the checkpoint's own
    tokenizer.json or vocab.json + merges.txt; never downloaded), the normaliser and the domain id its
    `policy_preprocessor.json` holds (LeRobot's default 0 when it names none)."""
    from runtime.errors import CheckpointError
    from runtime.lerobot_format import xvla_format
    from runtime.preprocess import load_normalizer
    from runtime.sources import read_config
    from runtime.xvla import XVLA, load_bart_tokenizer

    model = XVLA.from_checkpoint(path)
    conf = read_config(path)
    tok = load_bart_tokenizer(tokenizer if tokenizer is not None else path)
    vocab = int(model.cfg.florence["text_config"]["vocab_size"])
    if len(tok) > vocab:
        raise CheckpointError(f"tokenizer {tokenizer or path} has {len(tok)} ids, the model's vocabulary {vocab}: it is "
                              "not this checkpoint's tokenizer; pass the one it was trained with (--tokenizer)")
    cams, state_dim, action_dim = checkpoint_features(conf, model.cfg.max_state_dim, model.dim_action)
    if not cams:
        raise CheckpointError(f"{path / 'config.json'} names no VISUAL input feature; X-VLA needs at least one camera")
    spec = ObservationSpec(cams, model.cfg.image_size, state_dim)
    return Bundle(model, tok, load_normalizer(path, conf), spec, action_dim, source=location(path),
                  meta={"domain_id": preprocessor_domain_id(path, model.cfg.num_domains)},
                  n_action_steps=conf.get("n_action_steps"),
                  format=xvla_format(path, conf, model.native_florence, lerobot_version))


def preprocessor_domain_id(path: Path, num_domains: int) -> int:
    """The domain id LeRobot's `xvla_add_domain_id` step in `policy_preprocessor.json` adds (0, its default,
    when the file or step is absent); one outside the model's domains is refused."""
    from runtime.errors import CheckpointError
    from runtime.preprocess import preprocessor_steps

    pipe = path / "policy_preprocessor.json"
    domain = 0
    for step in preprocessor_steps(path):
        if step.get("registry_name") == "xvla_add_domain_id":
            domain = int((step.get("config") or {}).get("domain_id", 0))
    if not 0 <= domain < num_domains:
        raise CheckpointError(f"{pipe}: domain_id {domain} outside the model's 0..{num_domains - 1}; fix the "
                              "xvla_add_domain_id step")
    return domain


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


def checkpoint_tokenizer(path: Path, explicit: str | Path | None, vocab_size: int) -> Tokenizer:
    """`explicit`, else the checkpoint's `tokenizer.model` (SentencePiece) or `tokenizer.json` (the
    embedded family's own vocabulary); never a default. Its ids must fit the model's vocabulary."""
    from runtime.errors import CheckpointError

    found = next((p for p in (path / "tokenizer.model", path / "tokenizer.json") if p.is_file()), None)
    if explicit is None and found is None:
        raise CheckpointError(f"{path} holds no tokenizer (LeRobot's save_pretrained writes none); pass --tokenizer "
                              "PATH to PaliGemma's SentencePiece tokenizer.model, or copy it into the checkpoint directory")
    tok = load_tokenizer(explicit if explicit is not None else found)
    if tok.vocab_size > vocab_size:
        raise CheckpointError(f"tokenizer {explicit or found} has {tok.vocab_size} ids, the model's vocabulary {vocab_size}: "
                              "it is not this checkpoint's tokenizer; pass the one it was trained with (--tokenizer)")
    return tok


EMBEDDED_DIR = Path(__file__).parent / "assets" / "embedded"
EMBEDDED_XVLA_DIR = Path(__file__).parent / "assets" / "embedded_xvla"


def embedded_bundle(name: str = EMBEDDED) -> Bundle:
    """The embedded default: the trained `tiny` policy shipped in runtime/assets/embedded (or the
    `xvla_embedded` X-VLA in assets/embedded_xvla; `training.json` beside each says how it was made).
    Missing weights are a broken install, refused."""
    where = EMBEDDED_DIR if name == EMBEDDED else EMBEDDED_XVLA_DIR
    if not (where / "model.safetensors").is_file():
        from runtime.errors import CheckpointError

        raise CheckpointError(f"the embedded policy's weights are missing from {where}; reinstall rMuscle "
                              "(pip install -e .) or pass --model CHECKPOINT_DIR")
    bundle = load_bundle(where)
    bundle.source = name
    return bundle


def resize_with_pad(images: torch.Tensor, height: int, width: int, value: float = -1.0) -> torch.Tensor:
    """float [B, 3, H, W] in [0, 1] → [B, 3, height, width]: bilinear, aspect kept, centred padding.

    LeRobot's pi05 (`resize_with_pad_torch`, openpi's) on its float path pads with `value` while the image is
    still in [0, 1]: -1.0 in LeRobot 0.4 (-3 at SigLIP's input after the ×2−1), 0.0 from 0.5 on (-1)."""
    B, C, h, w = images.shape
    if (h, w) == (height, width):
        return images
    ratio = max(w / width, h / height)
    rh, rw = max(1, int(h / ratio)), max(1, int(w / ratio))  # a 1×4096 frame keeps a row, never 0
    out = F.interpolate(images, size=(rh, rw), mode="bilinear", align_corners=False).clamp(-1.0, 1.0)  # [B, 3, rh, rw]
    top, left = (height - rh) // 2, (width - rw) // 2
    return F.pad(out, (left, width - rw - left, top, height - rh - top), mode="constant", value=value)


def image_batch(frames: list[np.ndarray], size: int, pad_value: float = -1.0) -> torch.Tensor:
    """uint8 [H, W, 3] frames of one camera (any size, the same for all) → float [B, 3, size, size] in
    [-1, 1] (padding `pad_value`×2−1: the bundle's `format.pad_value`)."""
    x = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0  # [B, 3, H, W] in [0, 1]
    return resize_with_pad(x, size, size, pad_value) * 2.0 - 1.0


def prepare_inputs(bundle: Bundle, observations: list[Observation]) -> ModelInputs:
    """Observations → model inputs: images resized with padding to [-1, 1] CHW, state normalised →
    bins → prompt → tokens."""
    size = bundle.cfg.vision.image_size
    images = [image_batch([o.images[cam] for o in observations], size, bundle.format.pad_value)
              for cam in bundle.spec.cameras]
    masks = [torch.ones(len(observations), dtype=torch.bool) for _ in bundle.spec.cameras]
    tokens, tmask = prompt_tokens(bundle, [o.state for o in observations], [o.prompt for o in observations])
    return ModelInputs(images, masks, torch.from_numpy(tokens), torch.from_numpy(tmask))


def prompt_tokens(bundle: Bundle, states: list[np.ndarray], tasks: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Raw states + task texts → prompt tokens int64 [B, L] and mask bool [B, L] (state normalised,
    discretised into the prompt, tokenized)."""
    cfg = bundle.cfg
    state = np.stack([bundle.normalizer.normalize(STATE_KEY.replace("/", "."), s) for s in states])
    bins = discretize_state(state, cfg.max_state_dim, padded=bundle.format.state_prompt == "padded")
    prompts = [build_prompt(t, b) for t, b in zip(tasks, bins)]
    return tokenize(prompts, bundle.tokenizer, cfg.tokenizer_max_length)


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

    `step_hook` (the baselines' way in) is handed to the sampler: see `Pi05.denoise`, `XVLA.denoise`. An X-VLA
    bundle runs Florence-2 and the full denoising loop (`vit_ms` is Florence-2's time, as in the cached
    policy's reply; X-VLA has no prefill)."""

    name = "vanilla"

    def __init__(self, bundle: Bundle, seed: int = 0, step_hook=None, name: str | None = None):
        self.bundle = bundle
        self.seed = seed
        self.step_hook = step_hook
        self.name = name or self.name
        self._runner = None
        if bundle.family != "pi05":
            from runtime.family import runner_for

            self._runner = runner_for(bundle)
        self.reset()

    def noise(self) -> torch.Tensor:
        """Fresh flow noise each call, from a generator that `reset()` reseeds (reproducible episodes)."""
        if self._runner is not None:
            return self._runner.noise(self._gen)
        cfg = self.bundle.cfg
        return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=self._gen)

    def infer(self, obs: Observation, episode_start: bool = False, noise: torch.Tensor | None = None) -> dict:
        """One call → {"actions": the robot's targets [chunk, action_dim], "policy_timing"}. `noise` replaces
        the generator's draw (the episode's generator does not advance then)."""
        if episode_start:
            self.reset()
        noise = self.noise() if noise is None else noise
        if self._runner is not None:
            return self._infer_with_runner(obs, noise)
        t0 = time.perf_counter()
        inputs = prepare_inputs(self.bundle, [obs])
        with torch.inference_mode():
            t1 = time.perf_counter()
            prefix = self.bundle.model.prefill(*inputs.as_args())
            t2 = time.perf_counter()
            actions = self.bundle.model.denoise(prefix, noise, step_hook=self.step_hook)
            t3 = time.perf_counter()
        out = finish_actions(self.bundle, actions, [obs.state])[0]
        return {"actions": out, "policy_timing": {
            "preprocess_ms": 1e3 * (t1 - t0), "prefill_ms": 1e3 * (t2 - t1), "denoise_ms": 1e3 * (t3 - t2),
            "infer_ms": 1e3 * (time.perf_counter() - t0)}}

    def _infer_with_runner(self, obs: Observation, noise: torch.Tensor) -> dict:
        t0 = time.perf_counter()
        front = self._runner.front(obs)
        actions, denoise_ms = self._runner.dense(front, noise, self.step_hook)
        infer_ms = 1e3 * (time.perf_counter() - t0)
        return {"actions": self._runner.finish(actions, obs)[0], "policy_timing": {
            "preprocess_ms": infer_ms - front.front_ms - denoise_ms, "vit_ms": front.front_ms,
            "prefill_ms": 0.0, "denoise_ms": denoise_ms, "infer_ms": infer_ms}}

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
