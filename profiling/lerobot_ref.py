"""LeRobot 0.4.4's π0.5 built at any of our named sizes: the reference for parity tests and
the baseline for benchmarks.

LeRobot hardcodes the real sizes; the recipe (DESIGN.md) patches four module globals while
the model is built: the transformers-present flag, `get_gemma_config`, and the two HF model
classes whose configs need their SigLIP sizes, projector width and vocabularies edited.
The patches are undone when the build returns, so nothing else in the process changes.
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Iterator

import torch

from runtime.pi05.config import Pi05Config


def _import_pi05():
    import lerobot.utils.import_utils as iu

    # The fork installs as `transformers-openpi`, which LeRobot's distribution check misses.
    iu._transformers_available = True
    from lerobot.policies.pi05 import configuration_pi05, modeling_pi05

    if modeling_pi05.CONFIG_MAPPING is None:  # imported before the flag (by `lerobot.policies`, e.g. for X-VLA)
        import importlib

        modeling_pi05 = importlib.reload(modeling_pi05)
    return configuration_pi05, modeling_pi05


def _patched_sizes(cfg: Pi05Config):
    return patched_pi05_sizes(cfg, _import_pi05()[1])


@contextlib.contextmanager
def patched_pi05_sizes(cfg: Pi05Config, mp, classes: tuple[str, str] = ("PaliGemmaForConditionalGeneration",
                                                                           "GemmaForCausalLM")) -> Iterator[None]:
    """LeRobot's `modeling_pi05` module `mp` building our sizes: its Gemma-config helper and the two HF classes
    it builds (0.4.4's names by default; 0.6.1 builds `PaliGemmaForConditionalGenerationWithPiGemma` and
    `PiGemmaForCausalLM`), patched until the block ends."""
    saved = (mp.get_gemma_config, getattr(mp, classes[0]), getattr(mp, classes[1]))
    towers = {"gemma_2b": cfg.vlm, "gemma_300m": cfg.expert}

    def get_gemma_config(variant: str):
        t = towers[variant]
        return mp.GemmaConfig(width=t.width, depth=t.depth, mlp_dim=t.mlp_dim, num_heads=t.num_heads,
                              num_kv_heads=t.num_kv_heads, head_dim=t.head_dim)

    def paligemma(config):
        v = config.vision_config
        v.hidden_size, v.num_hidden_layers = cfg.vision.width, cfg.vision.depth
        v.num_attention_heads, v.intermediate_size = cfg.vision.num_heads, cfg.vision.mlp_dim
        v.patch_size, v.image_size = cfg.vision.patch_size, cfg.vision.image_size
        v.projection_dim = cfg.vlm.width
        config._vocab_size = cfg.vocab_size
        config.image_token_index = cfg.vocab_size
        config.text_config.vocab_size = cfg.vocab_size
        return saved[1](config=config)

    def gemma_causal_lm(config):
        config.vocab_size = cfg.vocab_size
        return saved[2](config=config)

    mp.get_gemma_config = get_gemma_config
    setattr(mp, classes[0], paligemma)
    setattr(mp, classes[1], gemma_causal_lm)
    try:
        yield
    finally:
        mp.get_gemma_config = saved[0]
        setattr(mp, classes[0], saved[1])
        setattr(mp, classes[1], saved[2])


def lerobot_config(cfg: Pi05Config, action_dim: int | None = None, state_dim: int | None = None):
    """A `PI05Config` whose features and sizes match our config."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    cp, _ = _import_pi05()
    inputs = {f"observation.images.cam{i}": PolicyFeature(type=FeatureType.VISUAL,
                                                         shape=(3, cfg.vision.image_size, cfg.vision.image_size))
              for i in range(cfg.num_cameras)}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim or cfg.max_state_dim,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim or cfg.max_action_dim,))}
    return cp.PI05Config(
        input_features=inputs, output_features=outputs, chunk_size=cfg.chunk_size, n_action_steps=cfg.chunk_size,
        max_state_dim=cfg.max_state_dim, max_action_dim=cfg.max_action_dim, num_inference_steps=cfg.num_steps,
        image_resolution=(cfg.vision.image_size, cfg.vision.image_size), tokenizer_max_length=cfg.tokenizer_max_length,
        min_period=cfg.min_period, max_period=cfg.max_period, dtype=cfg.dtype, device="cpu",
    )


def build_policy(cfg: Pi05Config, seed: int | None = 0, action_dim: int | None = None, state_dim: int | None = None):
    """LeRobot's `PI05Policy` at our sizes. With `seed`, every parameter is randomised
    (LeRobot zero-inits norms and adaRMS, which would hide them from a parity test)."""
    _, mp = _import_pi05()
    with _patched_sizes(cfg):
        policy = mp.PI05Policy(lerobot_config(cfg, action_dim, state_dim))
    if seed is not None:
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for _, p in sorted(policy.named_parameters()):
                p.copy_(torch.randn(p.shape, generator=gen) * (0.5 / max(1, p.shape[-1]) ** 0.5) + 0.0)
    return policy.eval()


def load_policy(path, cfg: Pi05Config):
    """LeRobot's own `PI05Policy.from_pretrained` on a directory, at our sizes."""
    _, mp = _import_pi05()
    with _patched_sizes(cfg):
        return mp.PI05Policy.from_pretrained(str(path), local_files_only=True).eval()


def as_dataclass_dict(obj) -> dict:
    return dataclasses.asdict(obj)


# ----------------------------------------------------------------------------- X-VLA
def build_xvla_policy(cfg, seed: int | None = 0, state_dim: int | None = None):
    """LeRobot's `XVLAPolicy` at the sizes of our `runtime.xvla.XVLAConfig` (its config.json can
    express every size, so nothing is patched). With `seed`, every parameter is randomised
    (X-VLA zero-inits biases and the DomainAware biases, which would hide them from parity)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from runtime.xvla.checkpoint import lerobot_xvla_config

    XVLAConfig, XVLAPolicy = _import_xvla()

    conf = lerobot_xvla_config(cfg, state_dim)
    feats = lambda d: {k: PolicyFeature(type=FeatureType[f["type"]], shape=tuple(f["shape"])) for k, f in d.items()}  # noqa: E731
    kwargs = {k: v for k, v in conf.items() if k not in ("type", "input_features", "output_features",
                                                           "normalization_mapping", "resize_imgs_with_padding")}
    lconf = XVLAConfig(input_features=feats(conf["input_features"]), output_features=feats(conf["output_features"]),
                       resize_imgs_with_padding=tuple(conf["resize_imgs_with_padding"]), **kwargs)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed or 0)
        policy = XVLAPolicy(lconf)
        # LeRobot's Florence-2 allocates `image_projection` with torch.empty and never initialises it
        # (checkpoints overwrite it): left alone it holds whatever memory did, NaN included.
        proj = policy.model.vlm.image_projection
        with torch.no_grad():
            proj.normal_(std=proj.shape[0] ** -0.5)
    if seed is not None:
        gen = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for _, p in sorted(policy.named_parameters()):
                if p.dtype.is_floating_point:
                    p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float32).to(p.dtype)
                            * (1.0 / max(1, p.shape[-1]) ** 0.5))
            for m in policy.modules():  # LayerNorms near identity, so signals keep their scale through depth
                if isinstance(m, torch.nn.LayerNorm):
                    m.weight.add_(1.0)
    return policy.eval()


def load_xvla_policy(path):
    """LeRobot's own `XVLAPolicy.from_pretrained` (strict) on a directory."""
    return _import_xvla()[1].from_pretrained(str(path), local_files_only=True).eval()


def _import_xvla():
    """LeRobot's XVLAConfig and XVLAPolicy. Its transformers check misses the `transformers-openpi` fork,
    which leaves XVLAConfig's Florence2Config unset (read once, when the module is first imported)."""
    import lerobot.utils.import_utils as iu

    iu._transformers_available = True
    from lerobot.policies.xvla import configuration_florence2, configuration_xvla, modeling_xvla

    if configuration_xvla.Florence2Config is None:  # first imported before the flag was set
        configuration_xvla.Florence2Config = configuration_florence2.Florence2Config
    return configuration_xvla.XVLAConfig, modeling_xvla.XVLAPolicy
