"""GR00T N1.6 (Isaac-GR00T `gr00t/model/gr00t_n1d6/`), natively, in one file: the Eagle backbone's vision tower
(SigLIP2 at native aspect) and connector (2 × 2 pixel-unshuffle, MLP), its language model (Qwen3, the first
`llm_layers` layers; its output after the final norm is the head's `backbone_features`) and the action head (`Gr00tN1d6ActionHead` over `AlternateVLDiT`). Module names follow Isaac-GR00T's (the language model
as `transformers`' Qwen3Model, the head as diffusers' blocks), so its weights load key for key.

A call: the VLM tokens vl [B, S, Dv] (after `vlln`), the state [B, 1, Ds], the embodiment id [B] and the noise x
[B, Hc, A] at t = 0. Each of the `num_inference_timesteps` Euler steps embeds [state token | action tokens] (width
Di), runs the DiT (even blocks cross-attend to the text tokens, idx % 4 == 0, or to the image tokens, idx % 4 == 2;
odd blocks self-attend; AdaLN on the step's time), decodes the action tokens to a velocity and integrates.

The VLM tokens do not change across the steps, so each cross-attention block's keys and values of them are computed
once per call (`hoist`), bit-identical to computing them at every step.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.flow import FlowState
from runtime.groot.config import GrootConfig, groot_config
from runtime.rope import rope, rope_tables


# ----------------------------------------------------------------------------- the backbone's vision tower
def patchify(images: Tensor, patch: int) -> Tensor:
    """images [B, C, H, W] → patches [B, (H/p)·(W/p), p·p·C], row-major, each patch (p, p, C) as SigLIP2's
    image processor flattens it."""
    B, C, H, W = images.shape
    x = images.reshape(B, C, H // patch, patch, W // patch, patch).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(B, (H // patch) * (W // patch), patch * patch * C)


class SiglipEmbeddings(nn.Module):
    def __init__(self, cfg: GrootConfig):
        super().__init__()
        self.grid = cfg.vit_grid
        self.patch_embedding = nn.Linear(3 * cfg.patch_size ** 2, cfg.vit_hidden)
        self.position_embedding = nn.Embedding(cfg.vit_grid ** 2, cfg.vit_hidden)

    def positions(self, h: int, w: int) -> Tensor:
        """The grid × grid position embeddings resized to h × w patches (bilinear, antialiased, in fp32) → [h·w, D]."""
        table = self.position_embedding.weight
        grid = table.reshape(self.grid, self.grid, -1).permute(2, 0, 1)[None].float()
        resized = F.interpolate(grid, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        return resized.reshape(table.shape[-1], h * w).transpose(0, 1).to(table.dtype)

    def forward(self, patches: Tensor, h: int, w: int) -> Tensor:  # [B, h·w, p·p·3] → [B, h·w, D]
        return self.patch_embedding(patches.to(self.patch_embedding.weight.dtype)) + self.positions(h, w)


class SiglipAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q_proj, self.k_proj, self.v_proj = (nn.Linear(width, width) for _ in range(3))
        self.out_proj = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        B, N, D = x.shape
        q, k, v = (p(x).view(B, N, self.heads, D // self.heads).transpose(1, 2) for p in (self.q_proj, self.k_proj, self.v_proj))
        return self.out_proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, D))


class SiglipMLP(nn.Module):
    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(width, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, width)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipLayer(nn.Module):
    def __init__(self, cfg: GrootConfig):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(cfg.vit_hidden, eps=cfg.vit_eps)
        self.self_attn = SiglipAttention(cfg.vit_hidden, cfg.vit_heads)
        self.layer_norm2 = nn.LayerNorm(cfg.vit_hidden, eps=cfg.vit_eps)
        self.mlp = SiglipMLP(cfg.vit_hidden, cfg.vit_mlp_dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class SiglipEncoder(nn.Module):
    def __init__(self, cfg: GrootConfig):
        super().__init__()
        self.layers = nn.ModuleList(SiglipLayer(cfg) for _ in range(cfg.vit_layers))


class SiglipTower(nn.Module):
    """transformers' `Siglip2VisionTransformer` without its pooling head, for images of one patch grid (a call's
    cameras share their size): its last layer after `post_layernorm`. Eagle's copy of SigLIP2 can also window its
    attention and add RoPE; the released Eagle-Block2A-2B-v2 config turns both off (use_windows_attn, use_rope)."""

    def __init__(self, cfg: GrootConfig):
        super().__init__()
        self.patch = cfg.patch_size
        self.embeddings = SiglipEmbeddings(cfg)
        self.encoder = SiglipEncoder(cfg)
        self.post_layernorm = nn.LayerNorm(cfg.vit_hidden, eps=cfg.vit_eps)

    def forward(self, images: Tensor) -> Tensor:
        """images [B, 3, H, W] (normalised, H and W multiples of the patch) → [B, h·w, Dv], h = H/p, w = W/p."""
        h, w = images.shape[-2] // self.patch, images.shape[-1] // self.patch
        x = self.embeddings(patchify(images, self.patch), h, w)
        for layer in self.encoder.layers:
            x = layer(x)
        return self.post_layernorm(x)


def pixel_unshuffle_tokens(x: Tensor, h: int, w: int, factor: int) -> Tensor:
    """Eagle's `pixel_shuffle_back`: patch tokens [B, h·w, C] → [B, (h/f)·(w/f), C·f²] (F.pixel_unshuffle's order)."""
    B, _, C = x.shape
    grid = x.transpose(1, 2).reshape(B, C, h, w)
    return F.pixel_unshuffle(grid, factor).flatten(2).transpose(1, 2)


def connector(cfg: GrootConfig) -> nn.Sequential:
    """Eagle's `mlp1`: LayerNorm, Linear to the LLM's width, GELU, Linear."""
    width = cfg.vit_hidden * cfg.unshuffle ** 2
    return nn.Sequential(nn.LayerNorm(width), nn.Linear(width, cfg.backbone_embedding_dim), nn.GELU(),
                         nn.Linear(cfg.backbone_embedding_dim, cfg.backbone_embedding_dim))


# ----------------------------------------------------------------------------- the backbone's language model
class RMSNorm(nn.Module):
    """Qwen3's RMSNorm: normalised in fp32, the weight applied in the input's dtype."""

    def __init__(self, width: int, eps: float):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(width))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        h = x.float()
        return self.weight * (h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)).to(x.dtype)


class Qwen3Attention(nn.Module):
    """Grouped-query attention with RMSNorm on each head's queries and keys before RoPE."""

    def __init__(self, cfg: GrootConfig):
        super().__init__()
        D, H, Hkv, Dh = cfg.backbone_embedding_dim, cfg.llm_heads, cfg.llm_kv_heads, cfg.llm_head_dim
        self.heads, self.kv_heads, self.head_dim = H, Hkv, Dh
        self.q_proj = nn.Linear(D, H * Dh, bias=False)
        self.k_proj = nn.Linear(D, Hkv * Dh, bias=False)
        self.v_proj = nn.Linear(D, Hkv * Dh, bias=False)
        self.o_proj = nn.Linear(H * Dh, D, bias=False)
        self.q_norm = RMSNorm(Dh, cfg.rms_eps)
        self.k_norm = RMSNorm(Dh, cfg.rms_eps)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor) -> Tensor:  # mask [B, 1, N, N] bool
        B, N, _ = x.shape
        q = self.q_norm(self.q_proj(x).view(B, N, self.heads, self.head_dim)).transpose(1, 2)  # [B, H, N, Dh]
        k = self.k_norm(self.k_proj(x).view(B, N, self.kv_heads, self.head_dim)).transpose(1, 2)  # [B, Hkv, N, Dh]
        v = self.v_proj(x).view(B, N, self.kv_heads, self.head_dim).transpose(1, 2)
        a = F.scaled_dot_product_attention(rope(q, cos, sin), rope(k, cos, sin), v, attn_mask=mask,
                                           enable_gqa=self.heads != self.kv_heads)
        return self.o_proj(a.transpose(1, 2).reshape(B, N, self.heads * self.head_dim))


class Qwen3MLP(nn.Module):
    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)

    def activation(self, x: Tensor) -> Tensor:  # [..., D] → [..., F]
        return F.silu(self.gate_proj(x)) * self.up_proj(x)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(self.activation(x))


class Qwen3Layer(nn.Module):
    def __init__(self, cfg: GrootConfig):
        super().__init__()
        self.input_layernorm = RMSNorm(cfg.backbone_embedding_dim, cfg.rms_eps)
        self.self_attn = Qwen3Attention(cfg)
        self.post_attention_layernorm = RMSNorm(cfg.backbone_embedding_dim, cfg.rms_eps)
        self.mlp = Qwen3MLP(cfg.backbone_embedding_dim, cfg.llm_mlp_dim)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor) -> Tensor:
        x = x + self.self_attn(self.input_layernorm(x), cos, sin, mask)
        return x + self.mlp(self.post_attention_layernorm(x))


class Qwen3Model(nn.Module):
    """Qwen3's decoder cut to its first `llm_layers` layers (Eagle pops the rest), causal, positions 0..N−1 as
    Eagle's forward leaves them (no position ids), keys masked where `attention_mask` is False."""

    def __init__(self, cfg: GrootConfig):
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.backbone_embedding_dim)
        self.layers = nn.ModuleList(Qwen3Layer(cfg) for _ in range(cfg.llm_layers))
        self.norm = RMSNorm(cfg.backbone_embedding_dim, cfg.rms_eps)

    def forward(self, inputs_embeds: Tensor, attention_mask: Tensor) -> Tensor:
        """inputs_embeds [B, N, D], attention_mask [B, N] bool → the last layer's output after the final norm
        [B, N, D] (Eagle's `hidden_states[-1]`)."""
        B, N, _ = inputs_embeds.shape
        causal = torch.ones(N, N, dtype=torch.bool).tril()
        mask = (causal[None] & attention_mask[:, None, :])[:, None]  # [B, 1, N, N]
        cos, sin = rope_tables(torch.arange(N)[None].expand(B, N), self.cfg.llm_head_dim, self.cfg.rope_theta,
                               inputs_embeds.dtype)
        x = inputs_embeds
        for layer in self.layers:
            x = layer(x, cos, sin, mask)
        return self.norm(x)


class EagleBackbone(nn.Module):
    """Eagle-Block2A-2B-v2 as GR00T N1.6 runs it: each image through SigLIP2, unshuffled 2 × 2 and projected by
    `mlp1`, its tokens written over the prompt's image placeholders, then the truncated Qwen3."""

    def __init__(self, cfg: GrootConfig, image_token_index: int):
        super().__init__()
        self.cfg, self.image_token_index = cfg, image_token_index
        self.vision_model = SiglipTower(cfg)
        self.mlp1 = connector(cfg)
        self.language_model = Qwen3Model(cfg)

    def image_tokens(self, images: Tensor) -> Tensor:
        """images [n, 3, H, W] → [n, (H/2p)·(W/2p), D]: 81 tokens for a 252² image at patch 14."""
        p, f = self.cfg.patch_size, self.cfg.unshuffle
        x = pixel_unshuffle_tokens(self.vision_model(images), images.shape[-2] // p, images.shape[-1] // p, f)
        return self.mlp1(x)

    def forward(self, input_ids: Tensor, attention_mask: Tensor, images: Tensor) -> tuple[Tensor, Tensor]:
        """input_ids / attention_mask [B, N] (bool), images [n, 3, H, W] in placeholder order → (backbone_features
        [B, N, D], image_mask [B, N]): the head's inputs."""
        embeds, image_mask = self.embed(input_ids, images)
        return self.language_model(embeds, attention_mask), image_mask

    def embed(self, input_ids: Tensor, images: Tensor) -> tuple[Tensor, Tensor]:
        """The language model's input: token embeddings with the image tokens written over their placeholders."""
        embeds = self.language_model.embed_tokens(input_ids)
        image_mask = input_ids == self.image_token_index
        tokens = self.image_tokens(images).reshape(-1, embeds.shape[-1])
        if int(image_mask.sum()) != tokens.shape[0]:
            from runtime.errors import ObservationError

            raise ObservationError(f"the prompt holds {int(image_mask.sum())} image placeholders, its images make "
                                   f"{tokens.shape[0]} tokens")
        return embeds.masked_scatter(image_mask[..., None], tokens.to(embeds.dtype)), image_mask


# ----------------------------------------------------------------------------- time
def timestep_features(t: Tensor, dim: int = 256) -> Tensor:
    """diffusers' `Timesteps(dim, flip_sin_to_cos=True, downscale_freq_shift=1)`: t [B] → [B, dim], cos first."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32) / (half - 1))
    angles = t[:, None].float() * freqs[None]
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


class TimestepEmbedder(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.linear_1 = nn.Linear(256, width)
        self.linear_2 = nn.Linear(width, width)

    def forward(self, t: Tensor) -> Tensor:  # [B] bucket indices → [B, D]
        x = timestep_features(t).to(self.linear_1.weight.dtype)
        return self.linear_2(F.silu(self.linear_1(x)))


class TimestepEncoder(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.timestep_embedder = TimestepEmbedder(width)

    def forward(self, t: Tensor) -> Tensor:
        return self.timestep_embedder(t)


# ----------------------------------------------------------------------------- DiT
class AdaLayerNorm(nn.Module):
    """LayerNorm without affine, then scale and shift from the time embedding: x·(1 + scale) + shift."""

    def __init__(self, width: int, eps: float):
        super().__init__()
        self.linear = nn.Linear(width, 2 * width)
        self.eps = eps

    def forward(self, x: Tensor, temb: Tensor) -> Tensor:  # x [B, N, D], temb [B, D]
        scale, shift = self.linear(F.silu(temb)).chunk(2, dim=1)
        return F.layer_norm(x, x.shape[-1:], eps=self.eps) * (1 + scale[:, None]) + shift[:, None]


class Attention(nn.Module):
    """diffusers' `Attention` as the DiT uses it: biased projections, keys and values from `context` when given."""

    def __init__(self, width: int, heads: int, head_dim: int, context_width: int | None):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        kv_in = context_width or width
        self.to_q = nn.Linear(width, heads * head_dim)
        self.to_k = nn.Linear(kv_in, heads * head_dim)
        self.to_v = nn.Linear(kv_in, heads * head_dim)
        self.to_out = nn.ModuleList([nn.Linear(heads * head_dim, width)])

    def split(self, x: Tensor) -> Tensor:  # [B, N, H·Dh] → [B, H, N, Dh]
        B, N, _ = x.shape
        return x.view(B, N, self.heads, self.head_dim).transpose(1, 2)

    def kv(self, source: Tensor) -> tuple[Tensor, Tensor]:  # [B, S, Dkv] → keys, values [B, H, S, Dh]
        return self.split(self.to_k(source)), self.split(self.to_v(source))

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor] | None = None, mask: Tensor | None = None) -> Tensor:
        """x [B, N, D]; kv: keys and values (None: x's own); mask [B, S] bool, True where a key is attended."""
        k, v = self.kv(x) if kv is None else kv
        B, N, _ = x.shape
        attn_mask = None if mask is None else mask[:, None, None, :]
        out = F.scaled_dot_product_attention(self.split(self.to_q(x)), k, v, attn_mask=attn_mask)
        return self.to_out[0](out.transpose(1, 2).reshape(B, N, self.heads * self.head_dim))


class GeluProjection(nn.Module):
    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.proj = nn.Linear(width, mlp_dim)

    def forward(self, x: Tensor) -> Tensor:
        return F.gelu(self.proj(x), approximate="tanh")


class FeedForward(nn.Module):
    """diffusers' `FeedForward(activation_fn="gelu-approximate")`: net.0 projects and applies GELU-tanh, net.2 back."""

    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.net = nn.ModuleList([GeluProjection(width, mlp_dim), nn.Identity(), nn.Linear(mlp_dim, width)])

    def activation(self, x: Tensor) -> Tensor:  # [..., D] → [..., F]
        return self.net[0](x)

    def forward(self, x: Tensor) -> Tensor:
        return self.net[2](self.activation(x))


class DiTBlock(nn.Module):
    """Isaac-GR00T's `BasicTransformerBlock` (ada_norm, no positional embedding): x + attn(AdaLN(x, t)), then
    x + ff(LN(x)); a cross-attention block takes its keys and values from the VLM tokens."""

    def __init__(self, cfg: GrootConfig, cross: bool):
        super().__init__()
        D = cfg.input_embedding_dim
        self.cross = cross
        self.eps = cfg.norm_eps
        self.norm1 = AdaLayerNorm(D, cfg.norm_eps)
        self.attn1 = Attention(D, cfg.num_heads, cfg.head_dim, cfg.backbone_embedding_dim if cross else None)
        self.ff = FeedForward(D, cfg.mlp_dim)

    def forward(self, x: Tensor, temb: Tensor, kv: tuple[Tensor, Tensor] | None = None,
                mask: Tensor | None = None) -> Tensor:
        x = x + self.attn1(self.norm1(x, temb), kv, mask)
        return x + self.ff(F.layer_norm(x, x.shape[-1:], eps=self.eps))


class AlternateVLDiT(nn.Module):
    def __init__(self, cfg: GrootConfig):
        super().__init__()
        D = cfg.input_embedding_dim
        self.cfg = cfg
        self.timestep_encoder = TimestepEncoder(D)
        self.transformer_blocks = nn.ModuleList(DiTBlock(cfg, cross=i % 2 == 0) for i in range(cfg.num_layers))
        self.proj_out_1 = nn.Linear(D, 2 * D)
        self.proj_out_2 = nn.Linear(D, cfg.hidden_size)

    def context(self, vl: Tensor, image_mask: Tensor, attention_mask: Tensor) -> list:
        """Per block, what its attention reads of the VLM tokens vl [B, S, Dv]: (keys, values, mask) for a cross block
        (the text tokens at idx % 4 == 0, the image tokens at idx % 4 == 2), None for a self-attention block."""
        text, image = (~image_mask) & attention_mask, image_mask & attention_mask
        return [(*b.attn1.kv(vl), text if self.cfg.cross_attends_text(i) else image) if b.cross else None
                for i, b in enumerate(self.transformer_blocks)]

    def forward(self, x: Tensor, t: Tensor, context: list) -> Tensor:
        """x [B, 1 + Hc, Di], t [B] bucket indices, `context` from `context()` → [B, 1 + Hc, hidden_size]."""
        temb = self.timestep_encoder(t)
        for block, c in zip(self.transformer_blocks, context):
            x = block(x, temb) if c is None else block(x, temb, c[:2], c[2])
        shift, scale = self.proj_out_1(F.silu(temb)).chunk(2, dim=1)
        x = F.layer_norm(x, x.shape[-1:], eps=1e-6) * (1 + scale[:, None]) + shift[:, None]
        return self.proj_out_2(x)


# ----------------------------------------------------------------------------- per-embodiment projections
class CategorySpecificLinear(nn.Module):
    """One weight [in, out] and bias per embodiment; `ids` [B] picks each sample's."""

    def __init__(self, num_categories: int, in_dim: int, out_dim: int):
        super().__init__()
        self.W = nn.Parameter(torch.zeros(num_categories, in_dim, out_dim))
        self.b = nn.Parameter(torch.zeros(num_categories, out_dim))

    def forward(self, x: Tensor, ids: Tensor) -> Tensor:  # [B, N, in] → [B, N, out]
        return torch.bmm(x, self.W[ids]) + self.b[ids].unsqueeze(1)


class CategorySpecificMLP(nn.Module):
    def __init__(self, num_categories: int, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.layer1 = CategorySpecificLinear(num_categories, in_dim, hidden_dim)
        self.layer2 = CategorySpecificLinear(num_categories, hidden_dim, out_dim)

    def forward(self, x: Tensor, ids: Tensor) -> Tensor:
        return self.layer2(F.relu(self.layer1(x, ids)), ids)


def sinusoidal(t: Tensor, dim: int) -> Tensor:
    """The action encoder's time encoding: t [B, N] → [B, N, dim], sin first (float32)."""
    half = dim // 2
    freqs = (-torch.arange(half, dtype=torch.float32) * (torch.log(torch.tensor(10000.0)) / half)).exp()
    angles = t.float().unsqueeze(-1) * freqs
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class MultiEmbodimentActionEncoder(nn.Module):
    """actions [B, Hc, A], the step's bucket t [B] → W3(swish(W2([W1(a) | sin/cos(t)]))) [B, Hc, Di]."""

    def __init__(self, action_dim: int, width: int, num_embodiments: int):
        super().__init__()
        self.W1 = CategorySpecificLinear(num_embodiments, action_dim, width)
        self.W2 = CategorySpecificLinear(num_embodiments, 2 * width, width)
        self.W3 = CategorySpecificLinear(num_embodiments, width, width)

    def forward(self, actions: Tensor, t: Tensor, ids: Tensor) -> Tensor:
        B, Hc, _ = actions.shape
        a = self.W1(actions, ids)
        tau = sinusoidal(t[:, None].expand(B, Hc), a.shape[-1]).to(a.dtype)
        return self.W3(F.silu(self.W2(torch.cat([a, tau], dim=-1), ids)), ids)


# ----------------------------------------------------------------------------- the head
class GrootActionHead(nn.Module):
    def __init__(self, cfg: GrootConfig):
        super().__init__()
        self.cfg = cfg
        Di = cfg.input_embedding_dim
        self.model = AlternateVLDiT(cfg)
        self.state_encoder = CategorySpecificMLP(cfg.max_num_embodiments, cfg.max_state_dim, cfg.hidden_size, Di)
        self.action_encoder = MultiEmbodimentActionEncoder(cfg.max_action_dim, Di, cfg.max_num_embodiments)
        self.action_decoder = CategorySpecificMLP(cfg.max_num_embodiments, cfg.hidden_size, cfg.hidden_size,
                                                  cfg.max_action_dim)
        self.vlln = nn.LayerNorm(cfg.backbone_embedding_dim) if cfg.use_vlln else nn.Identity()
        if cfg.add_pos_embed:
            self.position_embedding = nn.Embedding(cfg.max_seq_len, Di)
        self.flow = FlowState()  # the step being computed, for the cache wrappers around the DiT FFNs

    @classmethod
    def from_config(cls, name_or_config: str | GrootConfig, seed: int = 0) -> GrootActionHead:
        """A randomly initialised head (deterministic in `seed`, Isaac-GR00T's init scales), in eval mode."""
        cfg = groot_config(name_or_config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            head = cls(cfg)
            for m in head.modules():
                if isinstance(m, CategorySpecificLinear):
                    nn.init.normal_(m.W, std=0.02)
            if cfg.add_pos_embed:
                nn.init.normal_(head.position_embedding.weight, std=0.02)
        return head.to(torch.bfloat16 if cfg.dtype == "bfloat16" else torch.float32).eval()

    def bucket(self, step: int) -> int:
        """Step s of N → its time bucket, int(s / N · buckets), as Isaac-GR00T discretises t = 0, 1/N, …"""
        return int(step / float(self.cfg.num_inference_timesteps) * self.cfg.num_timestep_buckets)

    @torch.no_grad()
    def get_action(self, backbone_features: Tensor, image_mask: Tensor, attention_mask: Tensor, state: Tensor,
                   embodiment_id: Tensor, noise: Tensor, hoist: bool = True, step_hook=None, start_step: int = 0,
                   start_action: Tensor | None = None) -> Tensor:
        """backbone_features [B, S, Dv] (before vlln), image_mask / attention_mask [B, S] bool, state [B, 1, Ds],
        embodiment_id [B], noise [B, Hc, A] → actions [B, Hc, A] after `num_inference_timesteps` Euler steps.
        `hoist` False recomputes the cross-attention keys and values at every step (the unhoisted reference).
        `step_hook(step, x_t, predict) → velocity` may skip `predict()` (the baselines' way in, as `Pi05.denoise`'s);
        `start_action` with `start_step` resumes from x at that step (NIRVANA)."""
        cfg = self.cfg
        vl = self.vlln(backbone_features)
        state_features = self.state_encoder(state, embodiment_id)  # [B, 1, Di]
        context = self.model.context(vl, image_mask, attention_mask) if hoist else None
        actions, B, Hc = noise if start_action is None else start_action, noise.shape[0], noise.shape[1]
        dt = 1.0 / cfg.num_inference_timesteps
        self.flow.num_steps = cfg.num_inference_timesteps
        for s in range(start_step if start_action is not None else 0, cfg.num_inference_timesteps):
            self.flow.step = s

            def predict(s=s, x_t=actions):
                t = torch.full((B,), self.bucket(s), dtype=torch.long)
                tokens = self.action_encoder(x_t, t, embodiment_id)
                if cfg.add_pos_embed:
                    tokens = tokens + self.position_embedding(torch.arange(Hc)).unsqueeze(0)
                x = torch.cat([state_features, tokens], dim=1)
                out = self.model(x, t, context if hoist else self.model.context(vl, image_mask, attention_mask))
                return self.action_decoder(out, embodiment_id)[:, -Hc:]

            velocity = predict() if step_hook is None else step_hook(s, actions, predict)
            actions = actions + dt * velocity
        self.flow.step = -1
        return actions

    def flow_loss(self, backbone_features: Tensor, image_mask: Tensor, attention_mask: Tensor, state: Tensor,
                  embodiment_id: Tensor, actions: Tensor, action_mask: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """Isaac-GR00T's training loss: x_t = (1 − t)·noise + t·actions, the head's velocity against actions − noise,
        squared error over the embodiment's action dims (`action_mask` [B, Hc, A]) → scalar. t [B] in [0, 1)."""
        cfg = self.cfg
        vl = self.vlln(backbone_features)
        state_features = self.state_encoder(state, embodiment_id)
        Hc = actions.shape[1]
        x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * actions
        buckets = (t * cfg.num_timestep_buckets).long()
        tokens = self.action_encoder(x_t, buckets, embodiment_id)
        if cfg.add_pos_embed:
            tokens = tokens + self.position_embedding(torch.arange(Hc)).unsqueeze(0)
        out = self.model(torch.cat([state_features, tokens], dim=1), buckets,
                         self.model.context(vl, image_mask, attention_mask))
        pred = self.action_decoder(out, embodiment_id)[:, -Hc:]
        err = (pred - (actions - noise)) ** 2 * action_mask
        return err.sum() / action_mask.sum().clamp(min=1)


# ----------------------------------------------------------------------------- the model
class GrootN16(nn.Module):
    """Backbone and action head: token ids with image placeholders, the images, the state, the embodiment → actions."""

    def __init__(self, cfg: GrootConfig, image_token_index: int, action_head: GrootActionHead | None = None):
        super().__init__()
        self.cfg = cfg
        self.backbone = EagleBackbone(cfg, image_token_index)
        self.action_head = GrootActionHead(cfg) if action_head is None else action_head

    @classmethod
    def from_config(cls, name_or_config: str | GrootConfig, seed: int = 0, image_token_index: int | None = None) -> GrootN16:
        """A randomly initialised model (deterministic in `seed`); the image placeholder defaults to the last id."""
        cfg = groot_config(name_or_config)
        head = GrootActionHead.from_config(cfg, seed)  # built once, not a default one then replaced
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = cls(cfg, cfg.vocab_size - 1 if image_token_index is None else image_token_index, head)
            for m in model.backbone.modules():
                if isinstance(m, (nn.Linear, nn.Embedding)):
                    nn.init.normal_(m.weight, std=0.02)
        return model.to(torch.bfloat16 if cfg.dtype == "bfloat16" else torch.float32).eval()

    def to_precision(self, dtype: str) -> GrootN16:
        """Run in `dtype` from now on, in place (every weight cast, as Isaac-GR00T runs bf16)."""
        self.cfg = self.cfg.replace(dtype=dtype)
        self.backbone.cfg = self.action_head.cfg = self.cfg
        self.backbone.language_model.cfg = self.action_head.model.cfg = self.cfg
        return self.to(self.dtype)

    @property
    def dtype(self) -> torch.dtype:
        return torch.bfloat16 if self.cfg.dtype == "bfloat16" else torch.float32

    @torch.no_grad()
    def get_action(self, input_ids: Tensor, attention_mask: Tensor, images: Tensor, state: Tensor,
                   embodiment_id: Tensor, noise: Tensor) -> Tensor:
        """[B, N] ids and bool mask, images [n, 3, H, W], state [B, 1, Ds], embodiment [B], noise [B, Hc, A] → actions."""
        features, image_mask = self.backbone(input_ids, attention_mask, images)
        return self.action_head.get_action(features, image_mask, attention_mask, state, embodiment_id, noise)
