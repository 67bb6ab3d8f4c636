"""Model configs: one dataclass and a table of named sizes (no torch import here).

`from_name("tiny")` for tests, `"bench"` for CPU benchmarks with the real per-layer widths,
`"pi05"` for the real model. Sizes are data: tests, benchmarks and production differ by one
string. `head_dim`, `mlp_dim` and `num_kv_heads` are explicit because π0.5 has
`head_dim != width // num_heads` (expert: width 1024, 8 heads x 256).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from runtime.errors import ConfigError
from runtime.ratios import top_count


@dataclass(frozen=True)
class VisionConfig:
    """SigLIP vision tower."""

    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    patch_size: int
    image_size: int
    layer_norm_eps: float = 1e-6

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def __post_init__(self) -> None:
        _check_positive(self, "width", "depth", "num_heads", "mlp_dim", "patch_size", "image_size")
        if self.width % self.num_heads:
            raise ConfigError(f"vision width {self.width} is not divisible by num_heads {self.num_heads}")
        if self.image_size % self.patch_size:
            raise ConfigError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")


@dataclass(frozen=True)
class GemmaConfig:
    """One Gemma tower: the VLM (Gemma-2B shape) or the action expert (Gemma-300M shape)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self) -> None:
        _check_positive(self, "width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
        if self.num_heads % self.num_kv_heads:
            raise ConfigError(f"num_heads {self.num_heads} is not divisible by num_kv_heads {self.num_kv_heads}")


@dataclass(frozen=True)
class Pi05Config:
    name: str
    vision: VisionConfig
    vlm: GemmaConfig
    expert: GemmaConfig
    vocab_size: int
    num_cameras: int
    tokenizer_max_length: int
    chunk_size: int
    max_action_dim: int
    max_state_dim: int
    num_steps: int = 10
    # 1-based index of the SigLIP layer whose output is the retrieval feature (paper: 15 of 27).
    feature_layer: int = 1
    rms_norm_eps: float = 1e-6
    rope_theta: float = 10_000.0
    min_period: float = 4e-3
    max_period: float = 4.0
    # Weight dtype policy: norms, softmax and the flow update always run in fp32.
    dtype: str = "float32"
    # bf16 runs keep the whole vision tower and projector in fp32 (LeRobot >= 0.5; 0.4 kept only its embeddings)
    vision_fp32: bool = False
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        _check_positive(self, "vocab_size", "num_cameras", "tokenizer_max_length", "chunk_size",
                        "max_action_dim", "max_state_dim", "num_steps")
        if self.vlm.depth != self.expert.depth:
            raise ConfigError(f"{self.name}: VLM depth {self.vlm.depth} != expert depth {self.expert.depth} "
                              "(shared attention pairs the layers one to one)")
        for attr in ("num_heads", "num_kv_heads", "head_dim"):
            if getattr(self.vlm, attr) != getattr(self.expert, attr):
                raise ConfigError(f"{self.name}: VLM and expert must share {attr} for shared attention")
        if not 1 <= self.feature_layer <= self.vision.depth:
            raise ConfigError(f"{self.name}: feature_layer {self.feature_layer} outside 1..{self.vision.depth}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"{self.name}: dtype {self.dtype!r} is not float32 or bfloat16")

    # -- derived sizes -------------------------------------------------------------------
    @property
    def num_visual_tokens(self) -> int:  # P
        return self.num_cameras * self.vision.tokens_per_image

    @property
    def prefix_len(self) -> int:  # S = P + L
        return self.num_visual_tokens + self.tokenizer_max_length

    # -- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("extra")
        if not d["vision_fp32"]:  # absent when off, so the configs (and fingerprints) written before it stay valid
            d.pop("vision_fp32")
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pi05Config:
        d = dict(d)
        try:
            d["vision"] = VisionConfig(**d["vision"])
            d["vlm"] = GemmaConfig(**d["vlm"])
            d["expert"] = GemmaConfig(**d["expert"])
            return cls(**d)
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"config dict is not a Pi05Config ({exc}); write it with Pi05Config.to_dict()") from exc

    def fingerprint(self) -> str:
        """Stable hash of the architecture (not the weights)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def replace(self, **overrides: Any) -> Pi05Config:
        return dataclasses.replace(self, **overrides)


def _check_positive(obj: Any, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not isinstance(v, int) or v <= 0:
            raise ConfigError(f"{type(obj).__name__}.{n} must be a positive int, got {v!r}")


# Real π0.5 sizes. Sources: LeRobot 0.4.4 `modeling_pi05.get_gemma_config` (gemma_2b, gemma_300m:
# width/depth/mlp/heads/kv heads/head_dim), its PaliGemma config edits (SigLIP MLP 4304,
# projection 2048, vocab 257152, image 224), PI05Config (chunk 50, max dims 32, 10 steps,
# tokenizer_max_length 200), HF SiglipVisionConfig for so400m/14 (width 1152, 27 layers, 16 heads).
_PI05_VISION = VisionConfig(width=1152, depth=27, num_heads=16, mlp_dim=4304, patch_size=14, image_size=224)
_GEMMA_2B = GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256)
_GEMMA_300M = GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256)

_TINY = Pi05Config(
    name="tiny",
    vision=VisionConfig(width=32, depth=2, num_heads=2, mlp_dim=64, patch_size=14, image_size=56),
    vlm=GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16),
    vocab_size=1024, num_cameras=2, tokenizer_max_length=48, chunk_size=10,
    max_action_dim=16, max_state_dim=16, feature_layer=1,
)

CONFIGS: dict[str, Pi05Config] = {
    "pi05": Pi05Config(
        name="pi05", vision=_PI05_VISION, vlm=_GEMMA_2B, expert=_GEMMA_300M, vocab_size=257_152,
        num_cameras=3, tokenizer_max_length=200, chunk_size=50, max_action_dim=32, max_state_dim=32,
        feature_layer=15,
    ),
    # Real per-layer widths, 2 layers per tower: CPU benchmarks see the real FFN share.
    "bench": Pi05Config(
        name="bench",
        vision=dataclasses.replace(_PI05_VISION, depth=2),
        vlm=dataclasses.replace(_GEMMA_2B, depth=2),
        expert=dataclasses.replace(_GEMMA_300M, depth=2),
        vocab_size=257_152, num_cameras=3, tokenizer_max_length=200, chunk_size=50,
        max_action_dim=32, max_state_dim=32, feature_layer=1,
    ),
    # Tests: seconds on CPU, structurally faithful (8 query heads, 1 KV head, head_dim != width/heads).
    "tiny": _TINY,
    # The embedded policy's candidate successor: twice the depth and a 4x wider expert. The caches
    # move its actions less than resampling the flow noise does, unlike tiny's (docs/benchmark_history.md: embedded).
    "tiny_deep": _TINY.replace(name="tiny_deep", vlm=dataclasses.replace(_TINY.vlm, depth=4),
                               expert=dataclasses.replace(_TINY.expert, depth=4, mlp_dim=256)),
    # tiny with a 4x wider expert FFN (64 -> 256 neurons), to test whether a wider expert alone makes
    # the Action Cache cost nothing: its dense policy came out weaker (docs/benchmark_history.md: embedded).
    "tiny_wide": _TINY.replace(name="tiny_wide", expert=dataclasses.replace(_TINY.expert, mlp_dim=256)),
}


def from_name(name: str, **overrides: Any) -> Pi05Config:
    try:
        cfg = CONFIGS[name]
    except KeyError:
        raise ConfigError(f"unknown model config {name!r}; choose one of {sorted(CONFIGS)}") from None
    return cfg.replace(**overrides) if overrides else cfg


def resolve(name_or_config: str | Pi05Config) -> Pi05Config:
    if isinstance(name_or_config, Pi05Config):
        return name_or_config
    return from_name(name_or_config)


# ----------------------------------------------------------------------------- entry sizes
def live_vlm_layers(cfg: Pi05Config) -> int:
    """VLM layers whose FFN runs in a prefill: all but the last (whose output nothing reads)."""
    return cfg.vlm.depth - 1


def entry_nbytes(cfg: Pi05Config, bytes_per_value: int = 2, rho_n: float = 0.5, num_groups: int = 2) -> int:
    """M_entry: x̄ and ȳ of the visual rows per live VLM layer, plus int32 masks per expert layer/group."""
    states = 2 * live_vlm_layers(cfg) * cfg.num_visual_tokens * cfg.vlm.width * bytes_per_value
    masks = cfg.expert.depth * num_groups * top_count(rho_n, cfg.expert.mlp_dim) * 4
    return states + masks
