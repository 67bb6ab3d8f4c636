"""Native π0.5 in plain torch, read top to bottom.

SigLIP tower → projector → Gemma VLM prefix (bidirectional over images + prompt) → KV cache;
then the Gemma action expert (adaRMS, shared attention over prefix + suffix) runs the
flow-matching Euler sampler, reusing the prefix KV for every step.

Tensor letters: B batch, P visual rows, L text rows, S prefix length, C action chunk,
A max action dim, D width, Hq/Hkv heads, Dh head dim, F FFN hidden, T flow steps.

Every FFN is its own module (`GemmaFFN`, `SiglipMLP`) so the caches can wrap it. To capture
what an FFN sees, use `capture_ffn(model, "vlm")` (or `"expert"`): it records, per call of
each FFN, the post-norm input `x`, the post-GeGLU activation `h` and the output `y`.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass
from typing import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.flow import FlowState
from runtime.rope import rope, rope_tables
from runtime.pi05.config import GemmaConfig, Pi05Config, VisionConfig, resolve

# LeRobot/openpi's additive mask value (finite, so fully masked pad rows never turn NaN).
MASK_VALUE = -2.3819763e38


# ----------------------------------------------------------------------------- SigLIP
class SiglipMLP(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.width, cfg.mlp_dim)
        self.fc2 = nn.Linear(cfg.mlp_dim, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipLayer(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.num_heads = cfg.num_heads
        self.norm1 = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.q_proj = nn.Linear(cfg.width, cfg.width)
        self.k_proj = nn.Linear(cfg.width, cfg.width)
        self.v_proj = nn.Linear(cfg.width, cfg.width)
        self.out_proj = nn.Linear(cfg.width, cfg.width)
        self.norm2 = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.mlp = SiglipMLP(cfg)

    def forward(self, x: Tensor) -> Tensor:
        B, N, D = x.shape
        h = self.norm1(x)
        q, k, v = (p(h).view(B, N, self.num_heads, -1).transpose(1, 2) for p in (self.q_proj, self.k_proj, self.v_proj))
        a = F.scaled_dot_product_attention(q, k, v)  # [B, H, N, Dh]
        x = x + self.out_proj(a.transpose(1, 2).reshape(B, N, D))
        return x + self.mlp(self.norm2(x))


class SiglipTower(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.patch_embed = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos_embed = nn.Parameter(torch.zeros(cfg.tokens_per_image, cfg.width))
        self.layers = nn.ModuleList(SiglipLayer(cfg) for _ in range(cfg.depth))
        self.post_norm = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)

    def forward(self, images: Tensor, feature_layer: int | None = None) -> tuple[Tensor, Tensor | None]:
        """images [B, 3, H, W] in [-1, 1] → (tokens [B, N, D], features after `feature_layer` or None)."""
        x = self.embed(images)  # [B, N, D]
        feature = None
        for i, layer in enumerate(self.layers, start=1):
            x = layer(x)
            if i == feature_layer:
                feature = x
        return self.post_norm(x), feature

    def embed(self, images: Tensor) -> Tensor:
        """Patch + position embeddings (fp32 weights in a bf16 model, as LeRobot keeps them) → [B, N, D] in the layers' dtype."""
        x = self.patch_embed(images.to(self.patch_embed.weight.dtype)).flatten(2).transpose(1, 2) + self.pos_embed
        return x.to(self.post_norm.weight.dtype)

    def features(self, images: Tensor, feature_layer: int) -> Tensor:
        """Only as far as the retrieval layer: [B, 3, H, W] → [B, N, D] (what retrieval compares)."""
        x = self.embed(images)
        for layer in self.layers[:feature_layer]:
            x = layer(x)
        return x

    def resume(self, feature: Tensor, feature_layer: int) -> Tensor:
        """Continue from the output of layer `feature_layer` ([B, N, D]) to the final tokens."""
        x = feature.to(self.post_norm.weight.dtype)  # the layers' dtype
        for layer in self.layers[feature_layer:]:
            x = layer(x)
        return self.post_norm(x)


# ----------------------------------------------------------------------------- Gemma
class RMSNorm(nn.Module):
    """Gemma RMSNorm: x·rsqrt(mean(x²)+eps)·(1 + w), computed in fp32 whatever the weight dtype."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor) -> Tensor:
        xf = x.float()
        normed = xf * torch.rsqrt(xf.square().mean(-1, keepdim=True) + self.eps)
        return (normed * (1.0 + self.weight.float())).to(x.dtype)


class AdaRMSNorm(nn.Module):
    """adaRMS: Dense(cond) → (scale, shift, gate); returns rms(x)·(1+scale)+shift and the gate.

    `modulation(cond)` is split out so the sampler computes it once per step for all rows.
    """

    def __init__(self, dim: int, cond_dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim)

    def modulation(self, cond: Tensor) -> Tensor:
        return self.dense(cond.to(self.dense.weight.dtype))  # [..., 3D]

    def forward(self, x: Tensor, modulation: Tensor) -> tuple[Tensor, Tensor]:
        scale, shift, gate = modulation.unsqueeze(-2).chunk(3, dim=-1)  # each [B, 1, D]
        xf = x.float()  # fp32 normalisation, as the reference does
        normed = xf * torch.rsqrt(xf.square().mean(-1, keepdim=True) + self.eps)
        return (normed * (1 + scale.float()) + shift.float()).to(x.dtype), gate.to(x.dtype)


class GemmaFFN(nn.Module):
    """GeGLU FFN: down(gelu_tanh(gate(x)) · up(x)). `recorder`, when set, sees (self, x, h, y)."""

    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)
        self.recorder: Callable[[GemmaFFN, Tensor, Tensor, Tensor], None] | None = None

    def activation(self, x: Tensor) -> Tensor:
        return F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x)  # [B, R, F]

    def forward(self, x: Tensor) -> Tensor:
        h = self.activation(x)
        y = self.down_proj(h)  # [B, R, D]
        if self.recorder is not None:
            self.recorder(self, x, h, y)
        return y


class GemmaAttention(nn.Module):
    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.width, cfg.num_heads * cfg.head_dim, bias=False)
        self.k_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.v_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.o_proj = nn.Linear(cfg.num_heads * cfg.head_dim, cfg.width, bias=False)

    def qkv(self, x: Tensor, cos: Tensor, sin: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        B, R, _ = x.shape
        q = self.q_proj(x).view(B, R, self.num_heads, self.head_dim).transpose(1, 2)  # [B, Hq, R, Dh]
        k = self.k_proj(x).view(B, R, self.num_kv_heads, self.head_dim).transpose(1, 2)  # [B, Hkv, R, Dh]
        v = self.v_proj(x).view(B, R, self.num_kv_heads, self.head_dim).transpose(1, 2)  # [B, Hkv, R, Dh]
        return rope(q, cos, sin), rope(k, cos, sin), v

    def kv(self, x: Tensor, cos: Tensor, sin: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values only ([B, Hkv, R, Dh]): all the last VLM layer must produce."""
        B, R, _ = x.shape
        k = self.k_proj(x).view(B, R, self.num_kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(B, R, self.num_kv_heads, self.head_dim).transpose(1, 2)
        return rope(k, cos, sin), v

    def attend(self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
        """q [B, Hq, R, Dh], k/v [B, Hkv, K, Dh], additive mask [B, 1, R, K] → [B, R, Hq·Dh]."""
        B, Hq, R, Dh = q.shape
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=Hq != self.num_kv_heads)  # [B, Hq, R, Dh]
        return self.o_proj(a.transpose(1, 2).reshape(B, R, Hq * Dh))


class GemmaLayer(nn.Module):
    """One decoder layer; the VLM uses RMSNorm, the expert adaRMS (`cond_dim` given)."""

    def __init__(self, cfg: GemmaConfig, eps: float, cond_dim: int | None = None):
        super().__init__()
        norm = (lambda: AdaRMSNorm(cfg.width, cond_dim, eps)) if cond_dim else (lambda: RMSNorm(cfg.width, eps))
        self.attn_norm = norm()
        self.attn = GemmaAttention(cfg)
        self.ffn_norm = norm()
        self.ffn = GemmaFFN(cfg.width, cfg.mlp_dim)


# ----------------------------------------------------------------------------- time
def sinusoidal_time(t: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """t [N] → [N, dim]; computed in float64 like the reference, then cast to fp32."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    arg = (2 * math.pi / period)[None, :] * t[:, None].to(torch.float64)
    return torch.cat([torch.sin(arg), torch.cos(arg)], dim=1).to(torch.float32)


# ----------------------------------------------------------------------------- model
@dataclass
class Prefix:
    """What the expert needs from the prefill: per-layer K/V and the prefix padding."""

    keys: list[Tensor]  # per layer [B, Hkv, S, Dh]
    values: list[Tensor]  # per layer [B, Hkv, S, Dh]
    pad_mask: Tensor  # [B, S] bool
    # per layer input + final normed output [B, S, D], if asked (then every layer runs in full)
    hidden: list[Tensor] | None = None
    vit_feature: Tensor | None = None  # [B, P, Dv] at cfg.feature_layer, if asked


class Pi05(nn.Module):
    def __init__(self, cfg: Pi05Config):
        super().__init__()
        self.cfg = cfg
        self.vision = SiglipTower(cfg.vision)
        self.projector = nn.Linear(cfg.vision.width, cfg.vlm.width)
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.vlm.width)
        self.vlm_layers = nn.ModuleList(GemmaLayer(cfg.vlm, cfg.rms_norm_eps) for _ in range(cfg.vlm.depth))
        self.vlm_norm = RMSNorm(cfg.vlm.width, cfg.rms_norm_eps)
        we = cfg.expert.width
        self.expert_layers = nn.ModuleList(GemmaLayer(cfg.expert, cfg.rms_norm_eps, cond_dim=we) for _ in range(cfg.expert.depth))
        self.expert_norm = AdaRMSNorm(we, we, cfg.rms_norm_eps)
        self.action_in_proj = nn.Linear(cfg.max_action_dim, we)
        self.action_out_proj = nn.Linear(we, cfg.max_action_dim)
        self.time_mlp_in = nn.Linear(we, we)
        self.time_mlp_out = nn.Linear(we, we)
        self.flow = FlowState()

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_config(cls, name_or_config: str | Pi05Config, seed: int = 0) -> Pi05:
        """A randomly initialised model (deterministic in `seed`), in eval mode."""
        cfg = resolve(name_or_config)
        gen = torch.Generator().manual_seed(seed)
        model = cls(cfg)
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, RMSNorm):
                    m.weight.zero_()  # Gemma's (1 + w): zero is the identity scale
                elif isinstance(m, nn.LayerNorm):
                    m.weight.fill_(1.0)
                    m.bias.zero_()
                elif isinstance(m, (nn.Linear, nn.Conv2d)):
                    fan_in = m.weight[0].numel()
                    m.weight.copy_(torch.randn(m.weight.shape, generator=gen) / math.sqrt(fan_in))
                    if m.bias is not None:
                        m.bias.zero_()
                elif isinstance(m, nn.Embedding):  # scaled by sqrt(D) at use, so rows come out unit-RMS
                    m.weight.copy_(torch.randn(m.weight.shape, generator=gen) / math.sqrt(m.weight.shape[1]))
            model.vision.pos_embed.copy_(0.02 * torch.randn(model.vision.pos_embed.shape, generator=gen))
            # adaRMS starts as identity modulation with an open gate (bias of the gate third = 1);
            # a zero gate, as LeRobot initialises it, would make an untrained expert ignore the prefix.
            for norm in model.ada_norms():
                norm.dense.weight.mul_(0.1)
                norm.dense.bias.zero_()
                norm.dense.bias[2 * cfg.expert.width:] = 1.0
        return model.to_precision(cfg.dtype).eval()

    def to_precision(self, dtype: str) -> Pi05:
        """Run in `dtype` ("float32" | "bfloat16") from now on, in place: every weight cast to it
        except those `param_dtype` keeps in fp32."""
        self.cfg = self.cfg.replace(dtype=dtype)
        with torch.no_grad():
            for name, p in self.named_parameters():
                p.data = p.data.to(param_dtype(name, self.cfg))
        return self

    @classmethod
    def from_checkpoint(cls, path, config: str | Pi05Config | None = None) -> Pi05:
        from runtime.pi05.checkpoint import load_checkpoint

        return load_checkpoint(path, config=config)

    def ada_norms(self) -> Iterator[AdaRMSNorm]:
        for layer in self.expert_layers:
            yield layer.attn_norm
            yield layer.ffn_norm
        yield self.expert_norm

    # -- prefix ----------------------------------------------------------------------------
    def embed_prefix(self, images: list[Tensor] | None, img_masks: list[Tensor], tokens: Tensor, masks: Tensor,
                     want_feature: bool = False, features: list[Tensor] | None = None,
                     ) -> tuple[Tensor, Tensor, Tensor | None]:
        """→ embeddings [B, S, D], pad mask [B, S], ViT feature [B, P, Dv] (if asked).

        `features` (per camera [B, N, Dv], the output of SigLIP layer `cfg.feature_layer`) replace
        `images`: the tower resumes from there. This is how a compact cache entry is expanded.
        """
        embs, pads, feats = [], [], []
        for cam, img_mask in enumerate(img_masks):
            if features is not None:
                feat = features[cam]
                tok = self.vision.resume(feat, self.cfg.feature_layer)
            else:
                tok, feat = self.vision(images[cam], self.cfg.feature_layer if want_feature else None)
            emb = self.projector(tok).to(self.embed_tokens.weight.dtype)  # [B, N, D], fp32 vision → the VLM's dtype
            embs.append(emb)
            pads.append(img_mask[:, None].expand(emb.shape[0], emb.shape[1]))
            feats.append(feat)
        tokens, masks = trim_padding(tokens, masks)
        lang = self.embed_tokens(tokens)  # [B, L, D]
        embs.append(lang * math.sqrt(lang.shape[-1]))
        pads.append(masks.bool())
        feature = torch.cat(feats, dim=1) if (want_feature or features is not None) else None  # [B, P, Dv]
        return torch.cat(embs, dim=1), torch.cat(pads, dim=1), feature

    def prefill(self, images: list[Tensor] | None, img_masks: list[Tensor], tokens: Tensor, masks: Tensor,
                keep_hidden: bool = False, want_feature: bool = False, features: list[Tensor] | None = None) -> Prefix:
        x, pad, feature = self.embed_prefix(images, img_masks, tokens, masks, want_feature, features)
        x = x.to(_dtype(self.cfg))
        mask = torch.where(pad[:, None, :, None] & pad[:, None, None, :], 0.0, MASK_VALUE).to(x.dtype)  # [B,1,S,S]
        cos, sin = rope_tables(torch.cumsum(pad, dim=1) - 1, self.cfg.vlm.head_dim, self.cfg.rope_theta, x.dtype)
        keys, values, hidden = [], [], [x] if keep_hidden else None
        last = len(self.vlm_layers) - 1
        for i, layer in enumerate(self.vlm_layers):
            h = layer.attn_norm(x)
            if i == last and not keep_hidden:
                # The expert reads only the prefix K/V; the last layer's attention output, FFN and
                # the final norm feed nothing (π0.5 decodes no text), so they are not computed.
                k, v = layer.attn.kv(h, cos, sin)
                keys.append(k)
                values.append(v)
                break
            q, k, v = layer.attn.qkv(h, cos, sin)
            keys.append(k)
            values.append(v)
            x = x + layer.attn.attend(q, k, v, mask)
            x = x + layer.ffn(layer.ffn_norm(x))  # [B, S, D]
            if keep_hidden:
                hidden.append(x)
        if keep_hidden:
            hidden.append(self.vlm_norm(x))
        return Prefix(keys, values, pad, hidden, feature)

    # -- suffix ----------------------------------------------------------------------------
    def time_conditions(self, times: Tensor) -> Tensor:
        """times [N] → adaRMS condition [N, We] (sinusoid → Linear → swish → Linear → swish)."""
        emb = sinusoidal_time(times, self.cfg.expert.width, self.cfg.min_period, self.cfg.max_period)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb.to(self.time_mlp_in.weight.dtype)))))

    def velocity(self, prefix: Prefix, x_t: Tensor, mods: list[Tensor], kv: list[tuple[Tensor, Tensor]],
                 mask: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        """One expert pass. x_t [B, C, A]; mods: modulation [B, 3We] per adaRMS norm, in
        `ada_norms()` order; kv: per layer preallocated [B, Hkv, S+C, Dh] buffers holding the
        prefix K/V; mask [B, 1, C, S+C]. → v_t [B, C, A] in fp32."""
        S = prefix.pad_mask.shape[1]
        x = self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype)).to(_dtype(self.cfg))  # [B, C, We]
        for i, layer in enumerate(self.expert_layers):
            h, gate = layer.attn_norm(x, mods[2 * i])
            q, k, v = layer.attn.qkv(h, cos, sin)
            kbuf, vbuf = kv[i]
            kbuf[:, :, S:] = k
            vbuf[:, :, S:] = v
            x = x + layer.attn.attend(q, kbuf, vbuf, mask) * gate
            h, gate = layer.ffn_norm(x, mods[2 * i + 1])
            x = x + layer.ffn(h) * gate  # [B, C, We]
        x, _ = self.expert_norm(x, mods[-1])
        return self.action_out_proj(x.to(self.action_out_proj.weight.dtype)).float()

    def denoise(self, prefix: Prefix, noise: Tensor, num_steps: int | None = None, start_step: int = 0,
                step_hook: Callable[[int, Tensor, Callable[[], Tensor]], Tensor] | None = None) -> Tensor:
        """Euler integration of the flow from t=1 (noise) to t=0 (actions). noise [B, C, A].

        `start_step` > 0 starts from `noise` taken as x at that step (NIRVANA resumes a reference's
        partial trajectory). `step_hook(step, x_t, velocity)`, when given, returns the velocity each
        step uses; `velocity()` computes it (the step-reuse baselines skip it at some steps)."""
        T = num_steps or self.cfg.num_steps
        B, C, _ = noise.shape
        S = prefix.pad_mask.shape[1]
        dt = -1.0 / T
        dtype = _dtype(self.cfg)
        # Everything that does not depend on x_t is computed once per call, not per step.
        times = torch.tensor([1.0 + s * dt for s in range(T)], dtype=torch.float32, device=noise.device)
        cond = self.time_conditions(times)  # [T, We]
        mods_per_norm = [n.modulation(cond) for n in self.ada_norms()]  # each [T, 3We]
        valid = torch.cat([prefix.pad_mask, prefix.pad_mask.new_ones(B, C)], dim=1)  # [B, S+C]
        mask = torch.where(valid[:, None, None, :], 0.0, MASK_VALUE).to(dtype).expand(B, 1, C, S + C)
        positions = prefix.pad_mask.sum(-1, keepdim=True) + torch.arange(C, device=noise.device)  # [B, C]
        cos, sin = rope_tables(positions, self.cfg.expert.head_dim, self.cfg.rope_theta, dtype)
        kv = []
        for k, v in zip(prefix.keys, prefix.values):
            kbuf = k.new_empty(B, k.shape[1], S + C, k.shape[3])
            vbuf = v.new_empty(B, v.shape[1], S + C, v.shape[3])
            kbuf[:, :, :S] = k
            vbuf[:, :, :S] = v
            kv.append((kbuf, vbuf))
        x_t = noise.float()
        self.flow.num_steps = T
        try:
            for s in range(start_step, T):
                self.flow.step = s
                mods = [m[s].expand(B, -1) for m in mods_per_norm]
                velocity = lambda x=x_t, mods=mods: self.velocity(prefix, x, mods, kv, mask, cos, sin)  # noqa: E731
                v_t = step_hook(s, x_t, velocity) if step_hook is not None else velocity()
                x_t = x_t + dt * v_t  # fp32 flow update
        finally:
            self.flow.step = -1
        return x_t

    def flow_loss(self, images: list[Tensor], img_masks: list[Tensor], tokens: Tensor, masks: Tensor,
                  actions: Tensor, noise: Tensor, time: Tensor) -> Tensor:
        """Flow-matching training loss (as LeRobot's `PI05Pytorch.forward`): with
        x_t = t·noise + (1−t)·actions and u = noise − actions, the MSE of the expert's velocity
        at (x_t, t) against u, per element [B, C, A]. actions/noise [B, C, A], time [B] in (0, 1]."""
        prefix = self.prefill(images, img_masks, tokens, masks)
        B, C, _ = actions.shape
        S = prefix.pad_mask.shape[1]
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        cond = self.time_conditions(time)  # [B, We]
        mods = [n.modulation(cond) for n in self.ada_norms()]  # each [B, 3We]
        valid = torch.cat([prefix.pad_mask, prefix.pad_mask.new_ones(B, C)], dim=1)
        mask = torch.where(valid[:, None, None, :], 0.0, MASK_VALUE).to(x_t.dtype).expand(B, 1, C, S + C)
        positions = prefix.pad_mask.sum(-1, keepdim=True) + torch.arange(C, device=actions.device)
        cos, sin = rope_tables(positions, self.cfg.expert.head_dim, self.cfg.rope_theta, x_t.dtype)
        kv = [(torch.cat([k, k.new_zeros(B, k.shape[1], C, k.shape[3])], 2),
               torch.cat([v, v.new_zeros(B, v.shape[1], C, v.shape[3])], 2)) for k, v in zip(prefix.keys, prefix.values)]
        v_t = self.velocity(prefix, x_t, mods, kv, mask, cos, sin)
        return F.mse_loss(v_t, noise - actions, reduction="none")

    @torch.no_grad()
    def sample_actions(self, images: list[Tensor], img_masks: list[Tensor], tokens: Tensor, masks: Tensor,
                       noise: Tensor | None = None, num_steps: int | None = None) -> Tensor:
        """Same arguments and output as LeRobot 0.4.4 `PI05Pytorch.sample_actions`:
        images: list of [B, 3, H, W] float in [-1, 1]; img_masks: list of bool [B];
        tokens int64 [B, L]; masks bool [B, L]; noise [B, C, A] → actions [B, C, A] (all A columns)."""
        B = tokens.shape[0]
        if noise is None:
            noise = torch.randn(B, self.cfg.chunk_size, self.cfg.max_action_dim, device=tokens.device)
        return self.denoise(self.prefill(images, img_masks, tokens, masks), noise, num_steps)


def trim_padding(tokens: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    """Drop trailing prompt columns that are padding in every sample.

    Exact: padded rows are masked out as keys for every valid row and for the suffix, so no
    valid output depends on them; computing them is pure waste (LeRobot computes them).
    """
    valid = masks.bool().any(dim=0)  # [L]
    keep = int(valid.nonzero().max()) + 1 if bool(valid.any()) else 1
    return tokens[:, :keep], masks[:, :keep]


def _dtype(cfg: Pi05Config) -> torch.dtype:
    return torch.bfloat16 if cfg.dtype == "bfloat16" else torch.float32


# Weights kept fp32 in a bf16 model, as in LeRobot's bf16 π0.5: `to_bfloat16_for_selected_params`
# keeps the Gemma norms (adaRMS included) and SigLIP's patch/position embeddings, and the
# action/time projections lie outside what it casts.
_FP32_IN_BF16 = re.compile(r"(^|\.)(attn_norm|ffn_norm|vlm_norm|expert_norm)\.|^(action_in_proj|action_out_proj|time_mlp_in"
                           r"|time_mlp_out)\.|^vision\.(patch_embed|pos_embed)")


def param_dtype(name: str, cfg: Pi05Config) -> torch.dtype:
    """The dtype of parameter `name` (ours, e.g. "expert_layers.0.ffn_norm.dense.weight") under `cfg.dtype`."""
    if cfg.vision_fp32 and name.startswith(("vision.", "projector.")):
        return torch.float32
    return torch.float32 if _FP32_IN_BF16.search(name) else _dtype(cfg)


# ----------------------------------------------------------------------------- capture
@dataclass
class FFNRecord:
    layer: int
    x: Tensor  # post-norm input [B, R, D]
    h: Tensor  # post-GeGLU activation [B, R, F]
    y: Tensor  # output [B, R, D]
    step: int  # flow step for the expert, -1 for the VLM


def ffn_modules(model: Pi05, tower: str) -> list[nn.Module]:
    layers = {"vlm": model.vlm_layers, "expert": model.expert_layers}[tower]
    return [layer.ffn for layer in layers]


def _base_ffn(m: nn.Module) -> GemmaFFN:
    while not isinstance(m, GemmaFFN):
        m = m.inner  # cache wrappers keep the original module as `.inner`
    return m


@contextlib.contextmanager
def capture_ffn(model: Pi05, tower: str) -> Iterator[list[FFNRecord]]:
    """Record every FFN call of `tower` ("vlm" or "expert") while the block runs.

    Works with cache wrappers installed: it records the inner `GemmaFFN`'s dense calls.
    """
    records: list[FFNRecord] = []
    ffns = [_base_ffn(m) for m in ffn_modules(model, tower)]
    for i, ffn in enumerate(ffns):
        ffn.recorder = lambda _m, x, h, y, i=i: records.append(FFNRecord(i, x.detach(), h.detach(), y.detach(), model.flow.step))
    try:
        yield records
    finally:
        for ffn in ffns:
            ffn.recorder = None
