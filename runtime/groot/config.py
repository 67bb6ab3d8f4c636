"""GR00T N1.6's sizes: the action head's (Isaac-GR00T's `Gr00tN1d6Config`, the fields its action head reads) and
the Eagle backbone's language model (Qwen3-1.7B cut to its first `llm_layers` = `select_layer` layers, width
`backbone_embedding_dim`) and vision tower (SigLIP2 at native aspect, its 16 × 16 position grid resized to each
image's patch grid, then a 2 × 2 pixel-unshuffle and an MLP connector to the LLM's width), and the named sizes.

No torch here: a command's arguments are checked without loading it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any

from runtime.errors import ConfigError


@dataclass(frozen=True)
class GrootConfig:
    name: str
    hidden_size: int = 1024  # the DiT's output width and the action decoder's hidden width
    input_embedding_dim: int = 1536  # state/action token width; the DiT's inner width (heads × head_dim)
    backbone_embedding_dim: int = 2048  # the VLM tokens' width (cross-attention keys and values come from it)
    num_layers: int = 32  # DiT blocks: odd self-attend, even cross-attend (idx % 4 == 0 text, == 2 image)
    num_heads: int = 32
    head_dim: int = 48
    attend_text_every_n_blocks: int = 2
    max_state_dim: int = 29
    max_action_dim: int = 29
    action_horizon: int = 16
    max_seq_len: int = 1024  # the action tokens' learned position embeddings
    max_num_embodiments: int = 32
    num_inference_timesteps: int = 4
    num_timestep_buckets: int = 1000
    use_vlln: bool = True  # a LayerNorm over the VLM tokens before the head
    add_pos_embed: bool = True
    norm_eps: float = 1e-5
    # Eagle's Qwen3 (its width is backbone_embedding_dim): the first llm_layers of Qwen3-1.7B's 28
    llm_layers: int = 16
    llm_heads: int = 16
    llm_kv_heads: int = 8
    llm_head_dim: int = 128
    llm_mlp_dim: int = 6144
    vocab_size: int = 151936
    rope_theta: float = 1_000_000.0
    rms_eps: float = 1e-6
    # Eagle's SigLIP2 vision tower (its last layer, after post_layernorm) and the connector `mlp1`
    vit_hidden: int = 1152
    vit_layers: int = 27
    vit_heads: int = 16
    vit_mlp_dim: int = 4304
    patch_size: int = 14
    vit_grid: int = 16  # the learned position embeddings' grid side (num_patches = vit_grid²)
    unshuffle: int = 2  # pixel-unshuffle factor: each output token holds unshuffle² patches
    vit_eps: float = 1e-6
    dtype: str = "float32"

    def __post_init__(self) -> None:
        for n in ("hidden_size", "input_embedding_dim", "backbone_embedding_dim", "num_layers", "num_heads", "head_dim",
                  "attend_text_every_n_blocks", "max_state_dim", "max_action_dim", "action_horizon", "max_seq_len",
                  "max_num_embodiments", "num_inference_timesteps", "num_timestep_buckets", "llm_layers", "llm_heads",
                  "llm_kv_heads", "llm_head_dim", "llm_mlp_dim", "vocab_size", "vit_hidden", "vit_layers", "vit_heads",
                  "vit_mlp_dim", "patch_size", "vit_grid", "unshuffle"):
            v = getattr(self, n)
            if not isinstance(v, int) or v <= 0:
                raise ConfigError(f"GrootConfig.{n} must be a positive int, got {v!r}")
        if self.num_heads * self.head_dim != self.input_embedding_dim:
            raise ConfigError(f"{self.name}: num_heads × head_dim ({self.num_heads} × {self.head_dim}) must equal "
                              f"input_embedding_dim {self.input_embedding_dim} (Isaac-GR00T's DiT inner width)")
        if self.llm_heads % self.llm_kv_heads:
            raise ConfigError(f"{self.name}: llm_heads {self.llm_heads} is not a multiple of llm_kv_heads {self.llm_kv_heads}")
        if self.action_horizon + 1 > self.max_seq_len:
            raise ConfigError(f"{self.name}: action_horizon {self.action_horizon} exceeds max_seq_len {self.max_seq_len}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"{self.name}: dtype {self.dtype!r} is not float32 or bfloat16")

    @property
    def mlp_dim(self) -> int:  # F: the DiT FFN's hidden width (diffusers' FeedForward, ×4)
        return 4 * self.input_embedding_dim

    @property
    def chunk_size(self) -> int:  # action rows per call (the shared code's name for the horizon)
        return self.action_horizon

    @property
    def num_steps(self) -> int:
        return self.num_inference_timesteps

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GrootConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"a GR00T config does not take {unknown}; rebuild the pack with this rMuscle")
        return cls(**d)

    def cross_attends_text(self, idx: int) -> bool:
        """Whether even block `idx` cross-attends to the text (non-image) tokens; else to the image tokens."""
        return idx % (2 * self.attend_text_every_n_blocks) == 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def fingerprint(self) -> str:
        """Stable hash of the architecture (not the weights)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def replace(self, **overrides: Any) -> GrootConfig:
        return dataclasses.replace(self, **overrides)


GROOT_CONFIGS: dict[str, GrootConfig] = {
    # Tests: seconds on CPU, every structure present (text and image cross-attention, self-attention, 3 embodiments).
    "groot_tiny": GrootConfig(name="groot_tiny", hidden_size=32, input_embedding_dim=48, backbone_embedding_dim=40,
                              num_layers=4, num_heads=2, head_dim=24, max_state_dim=8, max_action_dim=8,
                              action_horizon=8, max_seq_len=64, max_num_embodiments=3, llm_layers=2, llm_heads=4,
                              llm_kv_heads=2, llm_head_dim=8, llm_mlp_dim=64, vocab_size=96, vit_hidden=16,
                              vit_layers=2, vit_heads=2, vit_mlp_dim=32, patch_size=4, vit_grid=4),
    # The embedded GR00T (examples/train_embedded.py --family groot): the synthetic workstation's robot (two 56-pixel
    # cameras, 14-D state and action), SigLIP2's patch 14, the shipped tokenizer's vocabulary, Isaac-GR00T's
    # `new_embodiment` index 10 among 12 projectors.
    "groot_embedded": GrootConfig(name="groot_embedded", hidden_size=64, input_embedding_dim=64,
                                  backbone_embedding_dim=64, num_layers=4, num_heads=4, head_dim=16, max_state_dim=16,
                                  max_action_dim=16, action_horizon=10, max_seq_len=32, max_num_embodiments=12,
                                  llm_layers=2, llm_heads=4, llm_kv_heads=2, llm_head_dim=16, llm_mlp_dim=128,
                                  vocab_size=384, vit_hidden=32, vit_layers=2, vit_heads=2, vit_mlp_dim=64,
                                  patch_size=14, vit_grid=4),
    # The released widths, few layers of each part: benches on 2 cores (the shares per layer extrapolate to n16).
    "groot_bench": GrootConfig(name="groot_bench", num_layers=8, llm_layers=4, vit_layers=4),
    # The released N1.6 head.
    "groot_n16": GrootConfig(name="groot_n16"),
}


def groot_config(name_or_config: str | GrootConfig) -> GrootConfig:
    if isinstance(name_or_config, GrootConfig):
        return name_or_config
    try:
        return GROOT_CONFIGS[name_or_config]
    except KeyError:
        raise ConfigError(f"unknown GR00T config {name_or_config!r}; choose one of {sorted(GROOT_CONFIGS)}") from None
