"""Native X-VLA (the paper's second model family) in plain torch, read top to bottom.

Florence-2 runs once per call: DaViT encodes every camera view; the main view's image tokens
and the prompt go through the BART encoder → `vlm_features` [B, Tv, Dp]; the other views'
image tokens are `aux_visual_inputs` [B, Ta, Dp]. Then the soft-prompted transformer runs at
each of the T flow steps over one sequence

    [ action tokens C | projected VLM tokens Tv | projected aux tokens Ta | soft prompts Ls ]

and decodes the action rows. That transformer is where an X-VLA call spends its time, so it
is ours (below, with the parameter names of LeRobot's `SoftPromptedTransformer`, so a
LeRobot checkpoint loads by name). Two parts are LeRobot 0.4.4's own modules, imported:

* Florence-2 (`lerobot.policies.xvla.modeling_florence2`): run once per call, it is a small
  share of the call; reusing it keeps parity exact by construction and its speed is LeRobot's.
* the action spaces (`action_hub.build_action_space`, `action_mode`): the pre-processing that
  zeroes gripper channels, the post-processing (sigmoid, trimming), and the training loss.

Tensor letters: B batch, V views, C action chunk, A model action dim, Tv/Ta VLM/aux rows,
N = C + Tv + Ta + Ls sequence, D hidden, F FFN hidden (D·mlp_ratio), T flow steps.

Every block's FFN is its own module (`XFFN`) so the caches can wrap it; `capture_xffn` records
what each FFN sees per step (post-norm input x, post-GELU activation h, output y).
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass
from typing import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.errors import ConfigError
from runtime.flow import FlowState

from runtime.xvla.config import XVLAConfig, xvla_config  # noqa: F401  (the family's names)


# ----------------------------------------------------------------------------- LeRobot's parts
def _lerobot_xvla():
    """The parts of LeRobot's X-VLA package we run (they import transformers directly, so its
    availability flag, which misses the `transformers-openpi` fork, does not matter here)."""
    from lerobot.policies.xvla import action_hub, configuration_florence2, modeling_florence2

    return action_hub, configuration_florence2, modeling_florence2


def build_florence(cfg: XVLAConfig) -> nn.Module:
    """LeRobot's Florence-2 without the text decoder and LM head (X-VLA never decodes text)."""
    _, conf, model = _lerobot_xvla()
    vlm = model.Florence2ForConditionalGeneration(conf.Florence2Config(**copy.deepcopy(cfg.florence)))
    del vlm.language_model.model.decoder
    del vlm.language_model.lm_head
    return vlm


def build_action_space(cfg: XVLAConfig):
    hub = _lerobot_xvla()[0]
    if cfg.action_mode.lower() == "auto":
        return hub.build_action_space("auto", real_dim=cfg.action_dim or cfg.max_action_dim, max_dim=cfg.max_action_dim)
    return hub.build_action_space(cfg.action_mode.lower())


# ----------------------------------------------------------------------------- transformer
def timestep_embedding(t: Tensor, dim: int, max_period: float = 100.0) -> Tensor:
    """t [B] → [B, dim] (cos | sin), in t's dtype, as X-VLA's."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=t.dtype, device=t.device) / half)
    args = t[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1) if dim % 2 else emb


class DomainAwareLinear(nn.Module):
    """A linear layer whose weight and bias are looked up per sample by domain id."""

    def __init__(self, d_in: int, d_out: int, num_domains: int):
        super().__init__()
        self.d_in, self.d_out = d_in, d_out
        self.fc = nn.Embedding(num_domains, d_in * d_out)
        self.bias = nn.Embedding(num_domains, d_out)

    def forward(self, x: Tensor, domain_id: Tensor) -> Tensor:  # x [B, R, d_in] → [B, R, d_out]
        B = domain_id.shape[0]
        w = self.fc(domain_id).view(B, self.d_in, self.d_out)
        return torch.matmul(x, w) + self.bias(domain_id).view(B, 1, self.d_out)


class XFFN(nn.Module):
    """The block FFN: fc1 → GELU(tanh) → fc2. `recorder(module, x, h, y)` sees every call."""

    def __init__(self, width: int, mlp_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(width, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, width)
        self.recorder = None

    def activation(self, x: Tensor) -> Tensor:  # [..., D] → [..., F]
        return F.gelu(self.fc1(x), approximate="tanh")

    def forward(self, x: Tensor) -> Tensor:
        h = self.activation(x)
        y = self.fc2(h)
        if self.recorder is not None:
            self.recorder(self, x, h, y)
        return y


class XAttention(nn.Module):
    """Multi-head self-attention; `recorder(module, k, v)` sees every call's keys and values."""

    def __init__(self, width: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.recorder = None

    def heads(self, x: Tensor) -> Tensor:  # [B, N, D] → q, k, v stacked [3, B, H, N, Dh]
        B, N, D = x.shape
        return self.qkv(x).view(B, N, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)

    def attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:  # q [B, H, Nq, Dh], k, v [B, H, Nk, Dh] → [B, Nq, D]
        if self.recorder is not None:
            self.recorder(self, k, v)
        B, H, Nq, Dh = q.shape
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, Nq, H * Dh))

    def forward(self, x: Tensor) -> Tensor:  # [B, N, D]
        return self.attend(*self.heads(x))


class XBlock(nn.Module):
    """Pre-LN block: x + attn(LN(x)), then x + mlp(LN(x)); every row attends to every row.

    `heads` (q, k, v) are the rows' own, when computed ahead (block 0's step-invariant rows); `extra_kv` are
    keys and values of rows not in x that x's rows attend to as well (a reference's, for skipped context rows)."""

    def __init__(self, cfg: XVLAConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.hidden_size)
        self.attn = XAttention(cfg.hidden_size, cfg.num_heads)
        self.norm2 = nn.LayerNorm(cfg.hidden_size)
        self.mlp = XFFN(cfg.hidden_size, cfg.mlp_dim)

    def forward(self, x: Tensor, heads: tuple[Tensor, Tensor, Tensor] | None = None,
                extra_kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        q, k, v = self.attn.heads(self.norm1(x)) if heads is None else heads
        if extra_kv is not None:
            k, v = torch.cat([k, extra_kv[0]], dim=2), torch.cat([v, extra_kv[1]], dim=2)
        x = x + self.attn.attend(q, k, v)
        return x + self.mlp(self.norm2(x))


@dataclass
class StepInvariant:
    """What every flow step of a call shares: the rows after the action rows, and block 0's heads of them.
    Only the action rows depend on the step, and they first reach the other rows in block 0's attention."""

    rest: Tensor  # [B, R, D]: context rows (position embedded), then the soft prompts; R = Tv + Ta + Ls
    heads: Tensor  # [3, B, H, R, Dh]: block 0's q, k, v of `rest`
    num_actions: int  # C


class SoftPromptedTransformer(nn.Module):
    def __init__(self, cfg: XVLAConfig, dim_action: int):
        super().__init__()
        D, nd = cfg.hidden_size, cfg.num_domains
        self.cfg = cfg
        self.blocks = nn.ModuleList(XBlock(cfg) for _ in range(cfg.depth))
        if cfg.use_hetero_proj:
            self.vlm_proj = DomainAwareLinear(cfg.projection_dim, D, nd)
            self.aux_visual_proj = DomainAwareLinear(cfg.projection_dim, D, nd)
        else:
            self.vlm_proj = nn.Linear(cfg.projection_dim, D)
            self.aux_visual_proj = nn.Linear(cfg.projection_dim, D)
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.max_len_seq, D))
        self.norm = nn.LayerNorm(D)
        self.action_encoder = DomainAwareLinear(dim_action + cfg.dim_time + cfg.dim_proprio, D, nd)
        self.action_decoder = DomainAwareLinear(D, dim_action, nd)
        if cfg.len_soft_prompts > 0:
            self.soft_prompt_hub = nn.Embedding(nd, cfg.len_soft_prompts * D)

    def project_context(self, ctx: Context, domain_id: Tensor) -> Tensor:
        """VLM + aux rows in the transformer's width: [B, Tv + Ta, D] (the same at every step)."""
        if self.cfg.use_hetero_proj:
            parts = [self.vlm_proj(ctx.vlm_features, domain_id), self.aux_visual_proj(ctx.aux_visual_inputs, domain_id)]
        else:
            parts = [self.vlm_proj(ctx.vlm_features), self.aux_visual_proj(ctx.aux_visual_inputs)]
        return torch.cat(parts, dim=1)

    def step_invariant(self, context_rows: Tensor, domain_id: Tensor, num_actions: int) -> StepInvariant:
        """context_rows [B, Tv + Ta, D] → the rows every step shares, block 0's heads of them computed once."""
        B, V = context_rows.shape[:2]
        C = num_actions
        if C + V > self.pos_emb.shape[1]:
            raise ConfigError(f"sequence of {C + V} rows exceeds max_len_seq={self.pos_emb.shape[1]}")
        rest = context_rows + self.pos_emb[:, C:C + V]
        if self.cfg.len_soft_prompts > 0:
            rest = torch.cat([rest, self.soft_prompt_hub(domain_id).view(B, self.cfg.len_soft_prompts, -1)], dim=1)
        block = self.blocks[0]
        return StepInvariant(rest, block.attn.heads(block.norm1(rest)), C)

    def action_rows(self, x_t: Tensor, proprio: Tensor, t: Tensor, domain_id: Tensor) -> Tensor:
        """x_t [B, C, A], proprio [B, dim_proprio], t [B] → the action rows [B, C, D], position embedded."""
        B, C = x_t.shape[:2]
        time = timestep_embedding(t, self.cfg.dim_time)[:, None].expand(B, C, -1)  # [B, C, dim_time]
        tokens = torch.cat([x_t, proprio[:, None].expand(B, C, proprio.shape[-1]), time], dim=-1)
        return self.action_encoder(tokens, domain_id) + self.pos_emb[:, :C]

    def action_heads(self, x: Tensor, num_actions: int) -> Tensor:
        """Block 0's q, k, v [3, B, H, C, Dh] of the first `num_actions` rows of x [B, N, D]. The GEMM runs over
        at least 16 rows: under 12 rows (not a multiple of 4) MKL's fp32 GEMM takes a kernel that rounds unlike
        the one over the whole sequence, and the action rows must come out as LeRobot's do."""
        block = self.blocks[0]
        return block.attn.heads(block.norm1(x[:, :max(num_actions, 16)]))[:, :, :, :num_actions]

    def decode(self, x: Tensor, domain_id: Tensor) -> Tensor:  # the action rows [B, C, D] → [B, C, A]
        return self.action_decoder(self.norm(x), domain_id)

    def forward(self, context_rows: Tensor, x_t: Tensor, proprio: Tensor, t: Tensor, domain_id: Tensor,
                inv: StepInvariant | None = None) -> Tensor:
        """One flow step. context_rows [B, Tv+Ta, D], x_t [B, C, A], proprio [B, dim_proprio], t [B]
        → predicted clean actions [B, C, A] (before the action space's post-processing). `inv` is this
        call's `step_invariant` (computed here when None): block 0 then computes only the action rows' heads."""
        C = x_t.shape[1]
        inv = self.step_invariant(context_rows, domain_id, C) if inv is None else inv
        x = torch.cat([self.action_rows(x_t, proprio, t, domain_id), inv.rest], dim=1)  # [B, N, D]
        heads = torch.cat([self.action_heads(x, C), inv.heads], dim=3)
        x = self.blocks[0](x, heads=tuple(heads))
        for block in self.blocks[1:]:
            x = block(x)
        return self.decode(x[:, :C], domain_id)


# ----------------------------------------------------------------------------- model
@dataclass
class Context:
    """Florence-2's output for one call: what every flow step attends to."""

    vlm_features: Tensor  # [B, Tv, Dp]: the main view's image tokens, then the prompt's
    aux_visual_inputs: Tensor  # [B, Ta, Dp]: the other views' image tokens


class XVLA(nn.Module):
    native_florence = False  # loaded from LeRobot 0.6.1's native Florence-2 key layout (load_xvla_checkpoint)

    def __init__(self, cfg: XVLAConfig):
        super().__init__()
        self.cfg = cfg
        self.vlm = build_florence(cfg)
        self.action_space = build_action_space(cfg)
        self.transformer = SoftPromptedTransformer(cfg, self.action_space.dim_action)
        self.flow = FlowState()

    @property
    def dim_action(self) -> int:  # A, the model-facing action width
        return self.action_space.dim_action

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_config(cls, name_or_config: str | XVLAConfig, seed: int = 0) -> XVLA:
        """A randomly initialised model (deterministic in `seed`, X-VLA's own init), in eval mode."""
        cfg = xvla_config(name_or_config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = cls(cfg)
            tr = model.transformer
            for m in tr.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_uniform_(m.weight)
                    nn.init.zeros_(m.bias)
                elif isinstance(m, DomainAwareLinear):
                    nn.init.xavier_uniform_(m.fc.weight)
                    nn.init.zeros_(m.bias.weight)
            # LeRobot's Florence-2 allocates `image_projection` with torch.empty and never initialises
            # it (a checkpoint overwrites it): left alone it is whatever memory held, sometimes 1e15.
            proj = model.vlm.image_projection
            nn.init.normal_(proj, std=proj.shape[0] ** -0.5)
            nn.init.normal_(tr.pos_emb, std=0.02)
            if cfg.len_soft_prompts > 0:
                nn.init.normal_(tr.soft_prompt_hub.weight, std=0.02)
        return model.to_precision(cfg.dtype).eval()

    @classmethod
    def from_checkpoint(cls, path) -> XVLA:
        """A LeRobot 0.4.4 XVLAPolicy checkpoint directory (config.json + model.safetensors)."""
        from runtime.xvla.checkpoint import load_xvla_checkpoint

        return load_xvla_checkpoint(path)

    def to_precision(self, dtype: str) -> XVLA:
        """Run in `dtype` from now on, in place. Like LeRobot's XVLA, every weight is cast (its
        `_apply_dtype`); LayerNorm, softmax and the flow update then run in that dtype too."""
        self.cfg = self.cfg.replace(dtype=dtype)
        return self.to(torch.bfloat16 if dtype == "bfloat16" else torch.float32)

    @property
    def dtype(self) -> torch.dtype:
        return torch.bfloat16 if self.cfg.dtype == "bfloat16" else torch.float32

    # -- the call --------------------------------------------------------------------------
    def encode(self, input_ids: Tensor, image_input: Tensor, image_mask: Tensor) -> Context:
        """input_ids [B, L], image_input [B, V, 3, H, W] (ImageNet-normalised), image_mask [B, V]
        → Florence-2's context. Masked-out views contribute zero tokens, as in LeRobot."""
        B, V = image_input.shape[:2]
        valid = image_mask.reshape(-1).bool()
        if not bool(valid.any()):
            raise ValueError("at least one image view must be valid per batch")
        feats = self.vlm._encode_image(image_input.flatten(0, 1)[valid].to(self.dtype))  # [n_valid, Tview, Dp]
        views = feats.new_zeros(B * V, *feats.shape[1:])
        views[valid] = feats
        views = views.view(B, V, *feats.shape[1:])  # [B, V, Tview, Dp]
        embeds, mask = self.vlm._merge_input_ids_with_image_features(views[:, 0], self.vlm.get_input_embeddings()(input_ids))
        enc = self.vlm.language_model.model.encoder(attention_mask=mask, inputs_embeds=embeds)[0]  # [B, Tv, Dp]
        return Context(enc, views[:, 1:].reshape(B, -1, feats.shape[-1]))

    def denoise(self, ctx: Context, proprio: Tensor, domain_id: Tensor, noise: Tensor, steps: int | None = None,
                step_hook=None, start_step: int = 0, start_action: Tensor | None = None, transformer_step=None) -> Tensor:
        """The flow sampler from x1 = noise [B, C, A] at t = 1 down to t = 1/T; returns the last
        prediction [B, C, A] before post-processing. `self.flow.step` counts 0..T-1 for wrappers.

        X-VLA predicts the clean action at each step, and x_t mixes the noise with the latest prediction.
        `step_hook(step, x_t, predict) → prediction` may skip `predict()` (the baselines' way in, as
        `Pi05.denoise`'s); `start_step` with `start_action` resumes after that many steps from the
        prediction the last of them made (NIRVANA). `transformer_step(inv, x_t, proprio, t, domain_id) → prediction`
        replaces the transformer's step (the caches' way in); the call's `StepInvariant` is computed once here."""
        steps = max(1, int(steps or self.cfg.num_steps))
        B = noise.shape[0]
        rows = self.transformer.project_context(ctx, domain_id)  # [B, Tv + Ta, D]
        inv = self.transformer.step_invariant(rows, domain_id, noise.shape[1])
        if transformer_step is None:
            def transformer_step(inv, x_t, proprio, t, domain_id):
                return self.transformer(rows, x_t, proprio, t, domain_id, inv)
        action = torch.zeros_like(noise) if start_action is None else start_action.to(noise.dtype)
        self.flow.num_steps = steps
        try:
            for s, i in enumerate(range(steps, 0, -1)):
                if s < start_step:
                    continue
                self.flow.step = s
                t = torch.full((B,), i / steps, dtype=noise.dtype)
                x_t = noise * t.view(-1, 1, 1) + action * (1 - t).view(-1, 1, 1)
                proprio_m, x_t_m = self.action_space.preprocess(proprio, x_t)

                def predict(x_t_m=x_t_m, proprio_m=proprio_m, t=t):
                    return transformer_step(inv, x_t_m, proprio_m, t, domain_id)

                action = predict() if step_hook is None else step_hook(s, x_t, predict)
        finally:
            self.flow.step = -1
        return action

    def draw_noise(self, batch: int, generator: torch.Generator | None = None) -> Tensor:
        """x1 [B, C, A], drawn as LeRobot's `generate_actions` draws it (torch.randn in the model dtype)."""
        return torch.randn(batch, self.cfg.chunk_size, self.dim_action, dtype=self.dtype, generator=generator)

    @torch.no_grad()
    def generate_actions(self, input_ids: Tensor, image_input: Tensor, image_mask: Tensor, domain_id: Tensor,
                         proprio: Tensor, steps: int | None = None, noise: Tensor | None = None) -> Tensor:
        """LeRobot's `XVLAModel.generate_actions`: the same inputs, the same post-processed
        [B, C, dim_action]. `noise` is the x1 LeRobot draws inside; None draws it the same way."""
        proprio = proprio.to(self.dtype)
        ctx = self.encode(input_ids, image_input, image_mask)
        x1 = self.draw_noise(input_ids.shape[0]) if noise is None else noise.to(self.dtype)
        return self.action_space.postprocess(self.denoise(ctx, proprio, domain_id, x1, steps))

    def loss(self, input_ids: Tensor, image_input: Tensor, image_mask: Tensor, domain_id: Tensor, proprio: Tensor,
             action: Tensor, t: Tensor | None = None, noise: Tensor | None = None) -> dict[str, Tensor]:
        """The flow-matching training loss per term (LeRobot's `XVLAModel.forward`): predict the
        clean `action` [B, C, A] from a noisy one at time t. t and noise default to LeRobot's draws,
        in its order: t = (U + b/B) mod (1 − 1e-5) for sample b, then the Gaussian noise."""
        proprio, action = proprio.to(self.dtype), action.to(self.dtype)
        ctx = self.encode(input_ids, image_input, image_mask)
        B = input_ids.shape[0]
        if t is None:
            t = (torch.rand(1, dtype=self.dtype) + torch.arange(B, dtype=self.dtype) / B) % (1 - 1e-5)
        if noise is None:
            noise = torch.randn_like(action)
        noisy = noise * t.view(-1, 1, 1) + action * (1 - t).view(-1, 1, 1)
        proprio_m, noisy_m = self.action_space.preprocess(proprio, noisy)
        rows = self.transformer.project_context(ctx, domain_id)
        return self.action_space.compute_loss(self.transformer(rows, noisy_m, proprio_m, t, domain_id), action)


# ----------------------------------------------------------------------------- capture
@dataclass
class XFFNRecord:
    block: int
    step: int
    x: Tensor  # post-norm input [B, N, D]
    h: Tensor  # post-GELU activation [B, N, F]
    y: Tensor  # output [B, N, D]


def base_xffn(m: nn.Module) -> XFFN:
    while not isinstance(m, XFFN):
        m = m.inner  # cache wrappers keep the original module as `.inner`
    return m


@contextlib.contextmanager
def capture_xffn(model: XVLA) -> Iterator[list[XFFNRecord]]:
    """Record every block FFN's dense calls (through cache wrappers) while the block runs."""
    records: list[XFFNRecord] = []
    ffns = [base_xffn(b.mlp) for b in model.transformer.blocks]
    for i, ffn in enumerate(ffns):
        ffn.recorder = lambda _m, x, h, y, i=i: records.append(XFFNRecord(i, model.flow.step, x.detach(), h.detach(), y.detach()))
    try:
        yield records
    finally:
        for ffn in ffns:
            ffn.recorder = None
