"""X-VLA's sizes: the config dataclass every X-VLA checkpoint's config.json fills, and the named sizes.

No torch here: a pack's `model_config` is read, and a command's arguments checked, without loading it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any

from runtime.errors import CheckpointError, ConfigError
from runtime.ratios import top_count


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class XVLAConfig:
    """Every size an X-VLA checkpoint's config.json records (LeRobot's XVLAConfig names)."""

    name: str
    florence: dict[str, Any]  # LeRobot's `florence_config`: vision_config (DaViT), text_config (BART), projection_dim
    hidden_size: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_domains: int = 30
    len_soft_prompts: int = 32
    dim_time: int = 32
    max_len_seq: int = 512
    use_hetero_proj: bool = False
    action_mode: str = "ee6d"
    action_dim: int | None = None  # the robot's, for action_mode "auto" (None: max_action_dim)
    max_action_dim: int = 20
    chunk_size: int = 32
    num_steps: int = 10
    use_proprio: bool = True
    max_state_dim: int = 32
    tokenizer_max_length: int = 64
    num_image_views: int = 3
    image_size: int = 224  # views reach the model at image_size x image_size (resize_imgs_with_padding)
    dtype: str = "float32"

    def __post_init__(self) -> None:
        for n in ("hidden_size", "depth", "num_heads", "num_domains", "dim_time", "max_len_seq", "chunk_size",
                  "num_steps", "max_state_dim", "tokenizer_max_length", "num_image_views", "image_size"):
            v = getattr(self, n)
            if not isinstance(v, int) or v <= 0:
                raise ConfigError(f"XVLAConfig.{n} must be a positive int, got {v!r}")
        if self.hidden_size % self.num_heads:
            raise ConfigError(f"{self.name}: hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}")
        if not {"vision_config", "text_config"} <= set(self.florence):
            raise ConfigError(f"{self.name}: florence_config needs vision_config and text_config")
        if self.dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"{self.name}: dtype {self.dtype!r} is not float32 or bfloat16")

    @property
    def mlp_dim(self) -> int:  # F
        return int(self.hidden_size * self.mlp_ratio)

    @property
    def projection_dim(self) -> int:  # Dp
        return int(self.florence.get("projection_dim", 1024))

    @property
    def dim_proprio(self) -> int:
        return self.max_state_dim if self.use_proprio else 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> XVLAConfig:
        try:
            return cls(**d)
        except TypeError as exc:
            raise ConfigError(f"config dict is not an XVLAConfig ({exc}); write it with XVLAConfig.to_dict()") from exc

    def fingerprint(self) -> str:
        """Stable hash of the architecture (not the weights)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def replace(self, **overrides: Any) -> XVLAConfig:
        return dataclasses.replace(self, **overrides)

    @classmethod
    def from_lerobot(cls, conf: dict[str, Any], name: str = "checkpoint") -> XVLAConfig:
        """LeRobot's XVLAPolicy `config.json` → our config (every size is in it)."""
        feats = conf.get("input_features") or {}
        views = sum(1 for f in feats.values() if f.get("type") == "VISUAL")
        views = max(conf.get("num_image_views") or 0, views + int(conf.get("empty_cameras") or 0))
        action = (conf.get("output_features") or {}).get("action") or {}
        sizes = conf.get("resize_imgs_with_padding")
        if sizes is None:  # views are used at their recorded size: all must share one square size
            shapes = {tuple(f["shape"][1:]) for f in feats.values() if f.get("type") == "VISUAL"}
            if len(shapes) != 1 or len(set(next(iter(shapes)))) != 1:
                raise CheckpointError(f"{name}: camera shapes {sorted(shapes)} without resize_imgs_with_padding; "
                                      "rMuscle runs X-VLA on square views of one size: set resize_imgs_with_padding")
            sizes = next(iter(shapes))
        if int(sizes[0]) != int(sizes[1]):
            raise CheckpointError(f"{name}: resize_imgs_with_padding {sizes} is not square; Florence-2's image "
                                  "position embedding needs square feature maps")
        keys = {f.name for f in dataclasses.fields(cls)} - {"name", "florence", "action_dim", "num_steps",
                                                              "num_image_views", "image_size"}
        try:
            return cls(name=name, florence=conf["florence_config"], num_steps=conf.get("num_denoising_steps", 10),
                       action_dim=action.get("shape", [None])[-1], num_image_views=views or 1, image_size=int(sizes[0]),
                       **{k: conf[k] for k in keys if k in conf})
        except KeyError as exc:
            raise CheckpointError(f"{name}: config.json lacks {exc}; it is not an XVLAPolicy config") from exc


# Real sizes. Sources: the released X-VLA-0.9B config (huggingface.co/2toINF/X-VLA-WidowX,
# config.json: hidden 1024, depth 24, 16 heads, mlp_ratio 4, 30 domains, 32 soft prompts,
# dim_time 32, max_len_seq 512, ee6d), its Florence-2-large backbone (microsoft/Florence-2-large
# config.json: DaViT dim_embed 256/512/1024/2048, heads = groups 8/16/32/64, depths 1/1/9/1,
# window 12, projection 1024; BART-large encoder 12 x 1024, FFN 4096, 16 heads, vocab 51289),
# LeRobot 0.4.4's XVLAConfig defaults (chunk 32, 10 steps, max_state_dim 32, tokenizer 64).
_DAVIT_LARGE = {
    "model_type": "davit", "drop_path_rate": 0.1, "patch_size": [7, 3, 3, 3], "patch_stride": [4, 2, 2, 2],
    "patch_padding": [3, 1, 1, 1], "patch_prenorm": [False, True, True, True], "dim_embed": [256, 512, 1024, 2048],
    "num_heads": [8, 16, 32, 64], "num_groups": [8, 16, 32, 64], "depths": [1, 1, 9, 1], "window_size": 12,
    "projection_dim": 1024, "visual_temporal_embedding": {"type": "COSINE", "max_temporal_embeddings": 100},
    "image_pos_embed": {"type": "learned_abs_2d", "max_pos_embeddings": 50},
    "image_feature_source": ["spatial_avg_pool", "temporal_avg_pool"],
}
_BART_LARGE = {"vocab_size": 51289, "d_model": 1024, "encoder_layers": 12, "decoder_layers": 12, "encoder_ffn_dim": 4096,
               "decoder_ffn_dim": 4096, "encoder_attention_heads": 16, "decoder_attention_heads": 16,
               "max_position_embeddings": 4096, "activation_function": "gelu"}
_FLORENCE_LARGE = {"projection_dim": 1024, "vocab_size": 51289, "vision_config": _DAVIT_LARGE, "text_config": _BART_LARGE}

_TINY_FLORENCE = {
    "projection_dim": 32, "vocab_size": 1024,
    "vision_config": {**_DAVIT_LARGE, "drop_path_rate": 0.0, "dim_embed": [8, 16, 32, 32], "num_heads": [1, 2, 4, 4],
                      "num_groups": [1, 2, 4, 4], "depths": [1, 1, 1, 1], "window_size": 2, "projection_dim": 32},
    "text_config": {**_BART_LARGE, "vocab_size": 1024, "d_model": 32, "encoder_layers": 1, "decoder_layers": 1,
                    "encoder_ffn_dim": 64, "decoder_ffn_dim": 64, "encoder_attention_heads": 2,
                    "decoder_attention_heads": 2, "max_position_embeddings": 128},
}

XVLA_CONFIGS: dict[str, XVLAConfig] = {
    "xvla": XVLAConfig(name="xvla", florence=_FLORENCE_LARGE),
    # Real per-layer widths, few layers: DaViT-large one block per stage, one BART encoder layer,
    # two transformer blocks (1024 wide, 16 heads, FFN 4096) over the real sequence.
    "xvla_bench": XVLAConfig(
        name="xvla_bench", depth=2,
        florence={**_FLORENCE_LARGE, "vision_config": {**_DAVIT_LARGE, "depths": [1, 1, 1, 1]},
                  "text_config": {**_BART_LARGE, "encoder_layers": 1, "decoder_layers": 1}}),
    # Tests: a second on CPU, every stage present (2 views, soft prompts, proprio, auto action space).
    "xvla_tiny": XVLAConfig(
        name="xvla_tiny", florence=_TINY_FLORENCE, hidden_size=32, depth=2, num_heads=2, num_domains=3,
        len_soft_prompts=4, max_len_seq=128, action_mode="auto", action_dim=6, max_action_dim=20, chunk_size=8,
        max_state_dim=8, tokenizer_max_length=12, num_image_views=2, image_size=64),
    # The embedded X-VLA (examples/train_embedded.py --family xvla): the workstation's two 56-px
    # cameras and 14 joints, a 10-step chunk as the embedded π0.5's; small enough to train on 2 cores.
    "xvla_embedded": XVLAConfig(
        name="xvla_embedded", hidden_size=64, depth=4, num_heads=4, num_domains=3, len_soft_prompts=8,
        max_len_seq=128, action_mode="auto", action_dim=14, max_action_dim=20, chunk_size=10, max_state_dim=16,
        tokenizer_max_length=16, num_image_views=2, image_size=56,
        florence={**_TINY_FLORENCE, "projection_dim": 64,
                  "vision_config": {**_TINY_FLORENCE["vision_config"], "dim_embed": [16, 32, 64, 64],
                                    "num_heads": [1, 2, 4, 4], "num_groups": [1, 2, 4, 4], "projection_dim": 64},
                  "text_config": {**_TINY_FLORENCE["text_config"], "vocab_size": 512, "d_model": 64,
                                  "encoder_ffn_dim": 128, "decoder_ffn_dim": 128}, "vocab_size": 512}),
}


def xvla_config(name_or_config: str | XVLAConfig) -> XVLAConfig:
    if isinstance(name_or_config, XVLAConfig):
        return name_or_config
    try:
        return XVLA_CONFIGS[name_or_config]
    except KeyError:
        raise ConfigError(f"unknown X-VLA config {name_or_config!r}; choose one of {sorted(XVLA_CONFIGS)}") from None


def xvla_entry_nbytes(cfg: XVLAConfig, context_rows: int, bytes_per_value: int = 4, rho_n: float = 0.5,
                      num_groups: int = 2) -> int:
    """M_entry of X-VLA: the ranked rows entering block 0 (the `context_rows` and the soft prompts), their keys and
    values at every later block and step, plus int64 masks per block/group and the float32 change per step."""
    ranked = context_rows + cfg.len_soft_prompts
    states = (2 * (cfg.depth - 1) * cfg.num_steps + 1) * ranked * cfg.hidden_size * bytes_per_value
    return states + cfg.depth * num_groups * top_count(rho_n, cfg.mlp_dim) * 8 + 4 * cfg.num_steps
