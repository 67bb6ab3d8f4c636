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
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.errors import CheckpointError, ConfigError
from runtime.model import FlowState


from runtime.xvla_config import XVLA_CONFIGS, XVLAConfig, xvla_config  # noqa: F401  (the family's names)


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
    def __init__(self, width: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:  # [B, N, D]
        B, N, D = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)  # [B, H, N, Dh]
        a = F.scaled_dot_product_attention(q, k, v)
        return self.proj(a.transpose(1, 2).reshape(B, N, D))


class XBlock(nn.Module):
    """Pre-LN block: x + attn(LN(x)), then x + mlp(LN(x)); every row attends to every row."""

    def __init__(self, cfg: XVLAConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.hidden_size)
        self.attn = XAttention(cfg.hidden_size, cfg.num_heads)
        self.norm2 = nn.LayerNorm(cfg.hidden_size)
        self.mlp = XFFN(cfg.hidden_size, cfg.mlp_dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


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

    def forward(self, context_rows: Tensor, x_t: Tensor, proprio: Tensor, t: Tensor, domain_id: Tensor) -> Tensor:
        """One flow step. context_rows [B, Tv+Ta, D], x_t [B, C, A], proprio [B, dim_proprio], t [B]
        → predicted clean actions [B, C, A] (before the action space's post-processing)."""
        B, C = x_t.shape[:2]
        time = timestep_embedding(t, self.cfg.dim_time)[:, None].expand(B, C, -1)  # [B, C, dim_time]
        tokens = torch.cat([x_t, proprio[:, None].expand(B, C, proprio.shape[-1]), time], dim=-1)
        x = torch.cat([self.action_encoder(tokens, domain_id), context_rows], dim=1)  # [B, C + Tv + Ta, D]
        if x.shape[1] > self.pos_emb.shape[1]:
            raise ConfigError(f"sequence of {x.shape[1]} rows exceeds max_len_seq={self.pos_emb.shape[1]}")
        x = x + self.pos_emb[:, : x.shape[1]]
        if self.cfg.len_soft_prompts > 0:
            x = torch.cat([x, self.soft_prompt_hub(domain_id).view(B, self.cfg.len_soft_prompts, -1)], dim=1)  # [B, N, D]
        for block in self.blocks:
            x = block(x)
        return self.action_decoder(self.norm(x[:, :C]), domain_id)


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
                step_hook=None, start_step: int = 0, start_action: Tensor | None = None) -> Tensor:
        """The flow sampler from x1 = noise [B, C, A] at t = 1 down to t = 1/T; returns the last
        prediction [B, C, A] before post-processing. `self.flow.step` counts 0..T-1 for wrappers.

        X-VLA predicts the clean action at each step, and x_t mixes the noise with the latest prediction.
        `step_hook(step, x_t, predict) → prediction` may skip `predict()` (the baselines' way in, as
        `Pi05.denoise`'s); `start_step` with `start_action` resumes after that many steps from the
        prediction the last of them made (NIRVANA)."""
        steps = max(1, int(steps or self.cfg.num_steps))
        B = noise.shape[0]
        rows = self.transformer.project_context(ctx, domain_id)  # [B, Tv + Ta, D]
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
                    return self.transformer(rows, x_t_m, proprio_m, t, domain_id)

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


# ----------------------------------------------------------------------------- checkpoints
CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"
# LeRobot's Florence-2 ties the BART encoder's token embedding to `shared`; its loader copies one to the other.
_ENCODER_EMBED = "vlm.language_model.model.encoder.embed_tokens.weight"
_SHARED = "vlm.language_model.model.shared.weight"


# LeRobot 0.6.1 saves Florence-2 in transformers' native layout; ours (and LeRobot 0.4 to 0.6.0's) is the vendored
# remote-code one. Native → vendored, the inverse of 0.6.1's `_remap_vendored_florence_state_dict`; first match wins.
_BLOCK = r"vlm\.vision_tower\.blocks\.(\d+)\.(\d+)\."
_NATIVE_TO_VENDORED = [(re.compile(p), r) for p, r in (
    (r"vlm\.vision_tower\.convs\.(\d+)\.conv\.", r"vlm.vision_tower.convs.\1.proj."),
    (_BLOCK + r"(spatial_block|channel_block)\.(conv1|conv2)\.", r"vlm.vision_tower.blocks.\1.\2.\3.\4.fn.dw."),
    (_BLOCK + r"spatial_block\.norm1\.", r"vlm.vision_tower.blocks.\1.\2.spatial_block.window_attn.norm."),
    (_BLOCK + r"channel_block\.norm1\.", r"vlm.vision_tower.blocks.\1.\2.channel_block.channel_attn.norm."),
    (_BLOCK + r"(spatial_block|channel_block)\.(window_attn|channel_attn)\.", r"vlm.vision_tower.blocks.\1.\2.\3.\4.fn."),
    (_BLOCK + r"(spatial_block|channel_block)\.norm2\.", r"vlm.vision_tower.blocks.\1.\2.\3.ffn.norm."),
    (_BLOCK + r"(spatial_block|channel_block)\.ffn\.", r"vlm.vision_tower.blocks.\1.\2.\3.ffn.fn.net."),
    (r"vlm\.multi_modal_projector\.image_proj_norm\.", "vlm.image_proj_norm."),
    (r"vlm\.multi_modal_projector\.image_position_embed\.", "vlm.image_pos_embed."),
    (r"vlm\.multi_modal_projector\.visual_temporal_embed\.", "vlm.visual_temporal_embed."),
    (r"vlm\.language_model\.(?!model\.)", "vlm.language_model.model."),
)]
_NATIVE_PROJECTION = "vlm.multi_modal_projector.image_projection.weight"  # nn.Linear: the vendored parameter, transposed
_LOGITS_BIAS = "vlm.language_model.final_logits_bias"  # vendored only; text generation's, never X-VLA's


def is_native_florence(keys) -> bool:
    """LeRobot 0.6.1's key layout (transformers' native Florence-2), from the tensor names alone."""
    return any(k.startswith(("vlm.multi_modal_projector.", "vlm.language_model.encoder.")) for k in keys)


def vendored_keys(theirs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A LeRobot 0.6.1 X-VLA state dict (native Florence-2) under the vendored names our model has."""
    out = {}
    for key, value in theirs.items():
        if key == _NATIVE_PROJECTION:
            out["vlm.image_projection"] = value.t().contiguous()
            continue
        for pattern, repl in _NATIVE_TO_VENDORED:
            key, n = pattern.subn(repl, key, count=1)
            if n:
                break
        out[key] = value
    return out


def load_xvla_checkpoint(path) -> XVLA:
    """LeRobot XVLAPolicy `save_pretrained` directory → our model, every key and shape checked."""
    from runtime.checkpoint import key_problems, read_config, read_safetensors

    path = Path(path)
    conf = read_config(path)
    if conf.get("type") != "xvla":
        raise CheckpointError(f"{path / CONFIG_FILE} describes a {conf.get('type')!r} policy, not 'xvla'; load π0.5 checkpoints "
                              "with Pi05.from_checkpoint (rmuscle picks the family from config.json's type)")
    # Named by what it is, not where it lies: the name is part of the fingerprint packs record.
    cfg = XVLAConfig.from_lerobot(conf, name=str(path)).replace(name="xvla_checkpoint")
    theirs = {k.removeprefix("model."): v for k, v in read_safetensors(path / WEIGHTS_FILE).items()}
    model = XVLA(cfg)
    ours = model.state_dict()
    native = is_native_florence(theirs)
    if native:
        theirs = vendored_keys(theirs)
        theirs.setdefault(_LOGITS_BIAS, torch.zeros_like(ours[_LOGITS_BIAS]))  # its init value: generation only
    if _ENCODER_EMBED in theirs and _SHARED not in theirs:
        theirs[_SHARED] = theirs[_ENCODER_EMBED]
    missing = [k for k in ours if k not in theirs]
    unexpected = sorted(k for k in theirs if k not in ours)
    wrong = [f"{k} (expected {tuple(ours[k].shape)}, got {tuple(theirs[k].shape)})"
             for k in ours if k in theirs and theirs[k].shape != ours[k].shape]
    problems = key_problems(missing, unexpected, wrong)
    if problems:
        raise CheckpointError(f"{path / WEIGHTS_FILE}: {'; '.join(problems)} — it does not match its own config.json; "
                              "re-export it with LeRobot's XVLAPolicy.save_pretrained (`rmuscle new-checkpoint --family xvla` makes a small one)")
    model.load_state_dict({k: theirs[k].to(ours[k].dtype) for k in ours}, strict=True)
    model.checkpoint_path = str(path)
    model.native_florence = native  # the key layout it was saved in (runtime.lerobot_format.xvla_format)
    return model.to_precision(conf.get("dtype", "float32")).eval()


def lerobot_xvla_config(cfg: XVLAConfig, state_dim: int | None = None, cameras: tuple[str, ...] | None = None,
                        normalized: bool = False) -> dict:
    """The `config.json` LeRobot's `PreTrainedConfig.from_pretrained` reads for our X-VLA; `normalized`:
    state and actions in QUANTILES (statistics in the processor files), else IDENTITY, X-VLA's default."""
    cameras = cameras or tuple(f"cam{i}" for i in range(cfg.num_image_views))
    size = [3, cfg.image_size, cfg.image_size]
    features = {f"observation.images.{c}": {"type": "VISUAL", "shape": size} for c in cameras}
    if cfg.use_proprio:
        features["observation.state"] = {"type": "STATE", "shape": [state_dim or cfg.max_state_dim]}
    out = {k: v for k, v in cfg.to_dict().items()
           if k not in ("name", "florence", "action_dim", "num_steps", "image_size")}
    return {"type": "xvla", "n_obs_steps": 1, "input_features": features, "device": "cpu", "use_amp": False,
            "output_features": {"action": {"type": "ACTION", "shape": [cfg.action_dim or cfg.max_action_dim]}},
            "n_action_steps": cfg.chunk_size, "florence_config": copy.deepcopy(cfg.florence),
            "num_denoising_steps": cfg.num_steps, "resize_imgs_with_padding": [cfg.image_size, cfg.image_size],
            "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "QUANTILES" if normalized else "IDENTITY",
                                      "ACTION": "QUANTILES" if normalized else "IDENTITY"}, **out}


def export_xvla_checkpoint(model: XVLA, out, state_dim: int | None = None, cameras: tuple[str, ...] | None = None,
                           normalizer_stats: dict | None = None) -> Path:
    """Write `model` in LeRobot's XVLAPolicy layout; `XVLAPolicy.from_pretrained` loads it strictly.
    `normalizer_stats` ({"observation.state" | "action": {stat: tensor}}) go into LeRobot's normaliser
    processor files, as `runtime.checkpoint.export_checkpoint` writes them."""
    from safetensors.torch import save_file

    from runtime.checkpoint import write_processors

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {"model." + k: v.contiguous() for k, v in model.state_dict().items() if k != _SHARED}
    tensors["model." + _SHARED] = model.state_dict()[_SHARED].clone()  # both names, as LeRobot saves them
    tmp = out / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"format": "pt"})
    tmp.replace(out / WEIGHTS_FILE)
    conf = lerobot_xvla_config(model.cfg, state_dim, cameras, normalized=normalizer_stats is not None)
    (out / CONFIG_FILE).write_text(json.dumps(conf, indent=2))
    if normalizer_stats is not None:
        write_processors(out, normalizer_stats, conf["output_features"]["action"]["shape"][0],
                         conf["input_features"]["observation.state"]["shape"][0])
    return out


# ----------------------------------------------------------------------------- observations
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def resize_with_pad(img: Tensor, size: int) -> Tensor:
    """[B, 3, h, w] → [B, 3, size, size]: bilinear, aspect kept, zero padding on the left and top, as
    LeRobot's XVLAPolicy does it (after the ImageNet normalisation, so padding is the mean colour's 0)."""
    h, w = img.shape[2:]
    if (h, w) == (size, size):
        return img
    ratio = max(w / size, h / size)
    rh, rw = max(1, int(h / ratio)), max(1, int(w / ratio))  # a 1×4096 frame keeps a row, never 0
    out = F.interpolate(img, size=(rh, rw), mode="bilinear", align_corners=False)
    return F.pad(out, (max(0, size - rw), 0, max(0, size - rh), 0), value=0.0)


def image_input(cfg: XVLAConfig, views: list[Tensor | None]) -> tuple[Tensor, Tensor]:
    """Per camera uint8 [B, H, W, 3] (None: absent) → (image_input [B, V, 3, S, S], image_mask [B, V]),
    LeRobot's X-VLA pre-processing: ÷255, ImageNet normalisation, resize with padding, absent and
    missing views zero with a False mask, up to `num_image_views`."""
    mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    present = [v for v in views if v is not None]
    if not present:
        raise ValueError("X-VLA needs at least one camera view")
    B, S = present[0].shape[0], cfg.image_size
    imgs, masks = [], []
    for v in views[: cfg.num_image_views]:
        if v is None:
            imgs.append(torch.zeros(B, 3, S, S))
            masks.append(torch.zeros(B, dtype=torch.bool))
            continue
        x = (v.permute(0, 3, 1, 2).float() / 255.0 - mean) / std  # [B, 3, H, W]
        imgs.append(resize_with_pad(x, S))
        masks.append(torch.ones(B, dtype=torch.bool))
    while len(imgs) < cfg.num_image_views:
        imgs.append(torch.zeros(B, 3, S, S))
        masks.append(torch.zeros(B, dtype=torch.bool))
    return torch.stack(imgs, dim=1), torch.stack(masks, dim=1)


def proprio_input(cfg: XVLAConfig, state: Tensor) -> Tensor:
    """Normalised state [B, Ds] → proprio [B, dim_proprio]: zero-padded or cut, as LeRobot's `pad_vector`."""
    out = state.new_zeros(state.shape[0], cfg.dim_proprio)
    n = min(state.shape[-1], cfg.dim_proprio)
    out[:, :n] = state[:, :n]
    return out


# ----------------------------------------------------------------------------- tokenizer
def load_bart_tokenizer(path) -> Any:
    """X-VLA's prompt tokenizer (BART's byte-level BPE): a directory or files holding `vocab.json` +
    `merges.txt`, or a `tokenizer.json`. Nothing is downloaded and nothing stands in for it."""
    from transformers import BartTokenizerFast, PreTrainedTokenizerFast

    p = Path(path)
    d = p if p.is_dir() else p.parent
    named = p.is_dir() or (p.is_file() and p.name in ("tokenizer.json", "vocab.json", "merges.txt"))
    if named and (d / "tokenizer.json").is_file() and (p.is_dir() or p.name == "tokenizer.json"):
        return PreTrainedTokenizerFast(tokenizer_file=str(d / "tokenizer.json"), bos_token="<s>", eos_token="</s>",
                                       pad_token="<pad>", unk_token="<unk>")
    if named and (d / "vocab.json").is_file() and (d / "merges.txt").is_file():
        return BartTokenizerFast(vocab_file=str(d / "vocab.json"), merges_file=str(d / "merges.txt"))
    raise CheckpointError(f"{path}: no BART tokenizer there (vocab.json + merges.txt, or tokenizer.json); X-VLA's "
                          "checkpoints do not include it: pass --tokenizer PATH to facebook/bart-large's files")


def tokenize_prompts(tokenizer, prompts: list[str], max_length: int) -> Tensor:
    """Prompts → input_ids [B, max_length], padded on the right to max_length, as LeRobot's XVLA
    processor does (`pad_language_to="max_length"`, `tokenizer_padding_side="right"`)."""
    enc = tokenizer(prompts, max_length=max_length, padding="max_length", truncation=True, return_tensors="pt")
    return enc["input_ids"].long()


__all__ = ["XVLA", "XVLAConfig", "XVLA_CONFIGS", "Context", "capture_xffn", "export_xvla_checkpoint",
           "load_bart_tokenizer", "load_xvla_checkpoint", "tokenize_prompts", "xvla_config"]
