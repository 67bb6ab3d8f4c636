"""GR00T N1.6's two caches (paper §4.1).

The Context Cache on the backbone's Qwen3 FFNs: per layer, the image rows ranked by input drift
`RMS(x − x̄) / max(RMS(x), 1e-6)` against the reference call's post-norm FFN inputs x̄; the top ⌈ρp·P⌉ image rows
and every text row go through the FFN in one GEMM, the other image rows reuse the reference's outputs ȳ. Attention
stays dense. At ρp = 1 a prefill is the dense prefill.

The Action Cache on the DiT FFNs: every row of the head's sequence ([state | action
tokens]) changes with the flow step, so every row runs on the reference's group-shared neuron masks between the
anchors: dense at each group's anchor step, else `ŷ = y_anchor + (h[:, M] − h_anchor[:, M]) @ W_out[:, M]ᵀ` with h
evaluated only on the mask's neurons M (its W_in rows, bias and W_out columns gathered once per entry). With 4 steps
and 2 groups the anchors are steps 0 and 2. At ρn = 1 a call is the dense call.

The reference entry is a dense replay of the reference call: its neurons' contributions at every step and block.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.caches import PassThrough, build_masks, contributions, drift, select_rows
from runtime.errors import CacheEntryError
from runtime.flow import FlowState
from runtime.groot.model import EagleBackbone, FeedForward, GrootActionHead, Qwen3MLP
from runtime.ratios import groups_for, top_count


# ----------------------------------------------------------------------------- Context Cache
@dataclass
class GrootContextEntry:
    """Per Qwen3 layer, the reference call's image rows: post-norm FFN inputs x̄ [P, D] and outputs ȳ [P, D]."""

    config_fingerprint: str
    x_ref: list[Tensor]
    y_ref: list[Tensor]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (*self.x_ref, *self.y_ref))


class GrootContextFFN(nn.Module):
    """A Qwen3 FFN that recomputes the drifted image rows and every text row; the rest reuse ȳ."""

    def __init__(self, inner: Qwen3MLP):
        super().__init__()
        self.inner = inner
        self.state: tuple[Tensor, Tensor, Tensor, Tensor, int] | None = None  # (image rows, text rows, x̄, ȳ, k)
        self.recorder = None  # (x, y) of a dense call, for the reference entry
        self.rows_recomputed = 0

    def forward(self, x: Tensor) -> Tensor:  # x [1, N, D]
        if self.state is None:
            y = self.inner(x)
            if self.recorder is not None:
                self.recorder(x, y)
            return y
        img, txt, x_ref, y_ref, k = self.state
        xs = x[0]
        xv = xs.index_select(0, img)  # [P, D]
        sel = select_rows(drift(xv, x_ref), k)  # [k]
        y_rows = self.inner(torch.cat([xv.index_select(0, sel), xs.index_select(0, txt)]))  # [k + L, D]
        yv = y_ref.to(x.dtype).index_copy(0, sel, y_rows[:k])
        out = torch.empty_like(xs).index_copy_(0, img, yv).index_copy_(0, txt, y_rows[k:])
        self.rows_recomputed = k + txt.numel()
        return out[None]


def install_context_caches(backbone: EagleBackbone) -> list[GrootContextFFN]:
    """Wrap every Qwen3 FFN (idempotent); wrappers pass through until a call sets their state."""
    for layer in backbone.language_model.layers:
        if not isinstance(layer.mlp, GrootContextFFN):
            layer.mlp = GrootContextFFN(layer.mlp)
    return [layer.mlp for layer in backbone.language_model.layers]


class CachedGrootBackbone:
    """The backbone with the Context Cache: `forward` with a reference entry recomputes ⌈ρp·P⌉ image rows per layer."""

    def __init__(self, backbone: EagleBackbone):
        self.backbone = backbone
        self.wrappers = install_context_caches(backbone)

    @torch.no_grad()
    def reference(self, input_ids: Tensor, attention_mask: Tensor, images: Tensor) -> GrootContextEntry:
        """A dense prefill of the reference call (batch 1) → its image rows' FFN inputs and outputs per layer."""
        img = (input_ids[0] == self.backbone.image_token_index).nonzero().squeeze(1)
        xs, ys = [], []
        for w in self.wrappers:
            w.recorder = lambda x, y: (xs.append(x[0, img].clone()), ys.append(y[0, img].clone()))
        try:
            with PassThrough(self.wrappers):
                self.backbone(input_ids, attention_mask, images)
        finally:
            for w in self.wrappers:
                w.recorder = None
        return GrootContextEntry(self.backbone.cfg.fingerprint(), xs, ys)

    @torch.no_grad()
    def __call__(self, input_ids: Tensor, attention_mask: Tensor, images: Tensor,
                 entry: GrootContextEntry | None = None, rho_p: float = 0.4) -> tuple[Tensor, Tensor, list[int]]:
        """The backbone's (features, image_mask) and, per layer, the FFN rows computed."""
        embeds, image_mask = self.backbone.embed(input_ids, images)
        features, rows = self.language(embeds, attention_mask, image_mask, entry, rho_p)
        return features, image_mask, rows

    @torch.no_grad()
    def language(self, embeds: Tensor, attention_mask: Tensor, image_mask: Tensor,
                 entry: GrootContextEntry | None = None, rho_p: float = 0.4) -> tuple[Tensor, list[int]]:
        """The language model's prefill over `embeds` [1, N, D] (EagleBackbone.embed's) with the Context Cache."""
        if entry is None:
            return self.backbone.language_model(embeds, attention_mask), [int(embeds.shape[1])] * len(self.wrappers)
        cfg = self.backbone.cfg
        if entry.config_fingerprint != cfg.fingerprint():
            raise CacheEntryError(f"context entry was built for GR00T config {entry.config_fingerprint}, this backbone "
                                  f"is {cfg.name} ({cfg.fingerprint()}); rebuild it for this model")
        if embeds.shape[0] != 1:
            raise CacheEntryError(f"the Context Cache serves one call at a time, not a batch of {embeds.shape[0]}")
        img, txt = image_mask[0].nonzero().squeeze(1), (~image_mask[0]).nonzero().squeeze(1)
        P = img.numel()
        if any(x.shape[0] != P for x in entry.x_ref) or len(entry.x_ref) != len(self.wrappers):
            raise CacheEntryError(f"context entry holds {entry.x_ref[0].shape[0]} image rows over {len(entry.x_ref)} "
                                  f"layers; this call has {P} over {len(self.wrappers)}")
        k = top_count(rho_p, P)
        for w, x_ref, y_ref in zip(self.wrappers, entry.x_ref, entry.y_ref):
            w.state = (img, txt, x_ref, y_ref, k)
        try:
            features = self.backbone.language_model(embeds, attention_mask)
            rows = [w.rows_recomputed for w in self.wrappers]
        finally:
            for w in self.wrappers:
                w.state = None
        return features, rows


# ----------------------------------------------------------------------------- Action Cache


@dataclass
class GrootEntry:
    config_fingerprint: str
    masks: list[list[Tensor]]  # [block][group] int64 [K], most important first
    mask_ratio: float
    _gathered: dict = field(default_factory=dict, repr=False)  # (block, group, K) → (W_in rows, bias, W_out cols, idx)


class GrootCacheFFN(nn.Module):
    def __init__(self, inner: FeedForward, flow: FlowState):
        super().__init__()
        self.inner, self.flow = inner, flow
        self.state: dict[int, tuple[int, tuple[Tensor, ...]]] | None = None  # step → (group, (W_in, b, W_out, idx))
        self.anchors: set[int] = set()
        self._anchor: dict[int, Tensor] = {}  # group → y_anchor − h_anchor[:, M] W_Mᵀ
        self.neurons_used: dict[int, int] = {}
        self.recorder = None  # (step, h) of each dense call, for the reference's contributions

    def forward(self, x: Tensor) -> Tensor:  # x [B, N, D]
        s = self.flow.step
        if self.state is None or s not in self.state:
            h = self.inner.activation(x)
            if self.recorder is not None:
                self.recorder(s, h)
            return self.inner.net[2](h)
        group, (w1, b1, w2, idx) = self.state[s]
        if s in self.anchors:
            h = self.inner.activation(x)
            y = self.inner.net[2](h)
            self._anchor[group] = y - F.linear(h.index_select(-1, idx), w2)
            self.neurons_used[s] = h.shape[-1]
            return y
        h_m = F.gelu(F.linear(x, w1, b1), approximate="tanh")  # [B, N, K]
        self.neurons_used[s] = h_m.shape[-1]
        return self._anchor[group] + F.linear(h_m, w2)


def install_groot_caches(head: GrootActionHead) -> list[GrootCacheFFN]:
    """Wrap every DiT FFN (idempotent); wrappers pass through until a call sets their state."""
    for b in head.model.transformer_blocks:
        if not isinstance(b.ff, GrootCacheFFN):
            b.ff = GrootCacheFFN(b.ff, head.flow)
    return [b.ff for b in head.model.transformer_blocks]


class CachedGrootHead:
    """Runs the action head with a reference entry's masks at ρn; dense without one."""

    def __init__(self, head: GrootActionHead, num_groups: int = 2):
        self.head, self.num_groups = head, num_groups
        self.wrappers = install_groot_caches(head)

    @torch.no_grad()
    def reference(self, *call, rho_n: float = 0.5) -> GrootEntry:
        """A dense replay of the reference call (`get_action`'s inputs) → its entry: masks per block and group."""
        cfg = self.head.cfg
        T = cfg.num_inference_timesteps
        c = torch.zeros(T, cfg.num_layers, cfg.mlp_dim)
        w_out = [w.inner.net[2].weight.float() for w in self.wrappers]
        for i, w in enumerate(self.wrappers):
            w.recorder = lambda s, h, i=i: c[s, i].add_(contributions(h.float(), w_out[i]).sum(0))
        try:
            with PassThrough(self.wrappers):
                self.head.get_action(*call)
        finally:
            for w in self.wrappers:
                w.recorder = None
        return GrootEntry(cfg.fingerprint(), build_masks(c, rho_n, groups_for(T, self.num_groups)), rho_n)

    def prepare(self, entry: GrootEntry, rho_n: float) -> None:
        k = top_count(rho_n, self.head.cfg.mlp_dim)
        for bi, w in enumerate(self.wrappers):
            for g, ranked in enumerate(entry.masks[bi]):
                if (bi, g, k) not in entry._gathered:
                    idx = ranked[:k].sort().values
                    proj, out = w.inner.net[0].proj, w.inner.net[2]
                    entry._gathered[(bi, g, k)] = (proj.weight.index_select(0, idx), proj.bias.index_select(0, idx),
                                                   out.weight.index_select(1, idx).contiguous(), idx)

    @torch.no_grad()
    def get_action(self, *call, entry: GrootEntry | None = None, rho_n: float = 0.5) -> tuple[Tensor, list[dict]]:
        """`GrootActionHead.get_action`'s inputs → (actions, per block: step → neurons evaluated)."""
        cfg = self.head.cfg
        T = cfg.num_inference_timesteps
        if entry is not None:
            if entry.config_fingerprint != cfg.fingerprint():
                raise CacheEntryError(f"reference entry was built for GR00T config {entry.config_fingerprint}, this "
                                      f"head is {cfg.name} ({cfg.fingerprint()}); rebuild it for this model")
            if rho_n > entry.mask_ratio + 1e-9:
                raise CacheEntryError(f"rho_n {rho_n} exceeds the {entry.mask_ratio} its masks were built with")
            self.prepare(entry, rho_n)
            groups, k = groups_for(T, self.num_groups), top_count(rho_n, cfg.mlp_dim)
            for bi, w in enumerate(self.wrappers):
                w.state = {s: (g, entry._gathered[(bi, g, k)]) for g, st in enumerate(groups) for s in st}
                w.anchors = {st[0] for st in groups}
        try:
            out = self.head.get_action(*call)
            used = [dict(w.neurons_used) or {s: cfg.mlp_dim for s in range(T)} for w in self.wrappers]
        finally:
            for w in self.wrappers:
                w.state = None
                w._anchor.clear()
                w.neurons_used.clear()
        return out, used
