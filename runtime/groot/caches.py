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


# ----------------------------------------------------------------------------- a call, a pack entry, both caches
@dataclass
class GrootCompact:
    """What a pack stores per reference call: enough to replay it densely."""

    image_rows: Tensor  # [P, D] the image tokens after the connector (16-bit in packs): the retrieval key
    input_ids: Tensor  # [N] int64, image placeholders included
    state: Tensor  # [max_state_dim] the normalised state row
    embodiment: int
    noise: Tensor  # [Hc, A] the reference's x0

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.image_rows, self.input_ids, self.state, self.noise)) + 8


@dataclass
class GrootCall:
    """One call's inputs past the vision tower (batch 1): the language model's input and the head's."""

    input_ids: Tensor  # [1, N] int64
    embeds: Tensor  # [1, N, D] token embeddings with the image tokens written over their placeholders
    image_mask: Tensor  # [1, N] bool
    attention_mask: Tensor  # [1, N] bool
    state: Tensor  # [1, 1, max_state_dim]
    embodiment_id: Tensor  # [1] int64

    def image_rows(self) -> Tensor:  # [P, D]
        return self.embeds[0, self.image_mask[0]]


def reference_noise(cfg, seed: int) -> Tensor:
    """A pack entry's x0 [Hc, A], drawn again from its seed (float32)."""
    return torch.randn(1, cfg.action_horizon, cfg.max_action_dim, generator=torch.Generator().manual_seed(int(seed)))[0]


def call_from_compact(model, compact: GrootCompact) -> GrootCall:
    """Compact inputs → the call, in the model's dtype (the token embeddings looked up again)."""
    backbone, dt = model.backbone, model.dtype
    ids = compact.input_ids[None]
    embeds = backbone.language_model.embed_tokens(ids)
    image_mask = ids == backbone.image_token_index
    if int(image_mask.sum()) != compact.image_rows.shape[0]:
        raise CacheEntryError(f"a stored call holds {int(image_mask.sum())} image placeholders and "
                              f"{compact.image_rows.shape[0]} image rows; rebuild the pack")
    embeds = embeds.masked_scatter(image_mask[..., None], compact.image_rows.to(dt))
    return GrootCall(ids, embeds, image_mask, torch.ones_like(ids, dtype=torch.bool), compact.state[None, None].to(dt),
                     torch.tensor([compact.embodiment]))


def compact_from_call(call: GrootCall, noise: Tensor) -> GrootCompact:
    return GrootCompact(call.image_rows().clone(), call.input_ids[0].clone(), call.state[0, 0].clone(), int(call.embodiment_id[0]),
                        noise[0].clone())


@dataclass
class GrootReference:
    """A reconstructed entry: the Context Cache's image rows per Qwen3 layer and the Action Cache's masks."""

    context: GrootContextEntry
    action: GrootEntry

    @property
    def masks(self) -> list[list[Tensor]]:
        return self.action.masks

    @property
    def _gathered(self) -> dict:
        return self.action._gathered

    def nbytes(self) -> int:
        return self.context.nbytes() + sum(m.numel() * m.element_size() for ms in self.action.masks for m in ms)


@dataclass
class GrootCallStats:
    rows_recomputed: list[int]  # per Qwen3 layer
    visual_rows: int
    neurons_used: list[dict]  # per DiT block: step → neurons evaluated
    prefill_ms: float
    denoise_ms: float


class CachedGroot:
    """Both caches over one GrootN16: the Context Cache in the Qwen3 prefill, the Action Cache in the DiT."""

    def __init__(self, model, num_groups: int = 2):
        self.model = model
        self.backbone = CachedGrootBackbone(model.backbone)
        self.head = CachedGrootHead(model.action_head, num_groups)

    def prepare(self, entry: GrootReference, rho_n: float) -> float:
        """Gather the entry's masked DiT weights (idempotent) → ms spent."""
        import time

        t = time.perf_counter()
        self.head.prepare(entry.action, rho_n)
        return 1e3 * (time.perf_counter() - t)

    @torch.no_grad()
    def run(self, call: GrootCall, noise: Tensor, entry: GrootReference | None, rho_p: float, rho_n: float,
            use_context: bool = True, use_action: bool = True) -> tuple[Tensor, GrootCallStats]:
        """One call with the caches (dense where `entry` is None or a cache is off) → (actions, stats)."""
        import time

        t0 = time.perf_counter()
        features, rows = self.backbone.language(call.embeds, call.attention_mask, call.image_mask,
                                                entry.context if entry is not None and use_context else None, rho_p)
        t1 = time.perf_counter()
        actions, used = self.head.get_action(features, call.image_mask, call.attention_mask, call.state,
                                             call.embodiment_id, noise, entry=entry.action if entry is not None and
                                             use_action else None, rho_n=rho_n)
        t2 = time.perf_counter()
        return actions, GrootCallStats(rows, int(call.image_mask.sum()), used, 1e3 * (t1 - t0), 1e3 * (t2 - t1))


@dataclass
class GrootCapture:
    """A dense call with its FFNs recorded: per Qwen3 layer the image rows' FFN input and output, the DiT FFNs'
    neuron contributions per step and block, and the actions."""

    x: list[Tensor]
    y: list[Tensor]
    contributions: Tensor  # [T, blocks, F]
    actions: Tensor


@torch.no_grad()
def dense_capture(cached: CachedGroot, call: GrootCall, noise: Tensor) -> GrootCapture:
    head, cfg = cached.head.head, cached.model.cfg
    img = call.image_mask[0].nonzero().squeeze(1)
    xs, ys = [], []
    for w in cached.backbone.wrappers:
        w.recorder = lambda x, y: (xs.append(x[0, img].clone()), ys.append(y[0, img].clone()))
    T = cfg.num_inference_timesteps
    c = torch.zeros(T, cfg.num_layers, cfg.mlp_dim)
    w_out = [w.inner.net[2].weight.float() for w in cached.head.wrappers]
    for i, w in enumerate(cached.head.wrappers):
        w.recorder = lambda s, h, i=i: c[s, i].add_(contributions(h.float(), w_out[i]).sum(0))
    try:
        with PassThrough(cached.backbone.wrappers), PassThrough(cached.head.wrappers):
            features = cached.backbone.backbone.language_model(call.embeds, call.attention_mask)
            actions = head.get_action(features, call.image_mask, call.attention_mask, call.state, call.embodiment_id,
                                      noise)
    finally:
        for w in (*cached.backbone.wrappers, *cached.head.wrappers):
            w.recorder = None
    return GrootCapture(xs, ys, c, actions)


def reconstruct_groot_entry(cached: CachedGroot, call: GrootCall, noise: Tensor, rho_n: float,
                            num_groups: int = 2) -> GrootReference:
    """A dense replay of the reference call → its image rows per Qwen3 layer and its masks at ρn."""
    cap = dense_capture(cached, call, noise)
    cfg = cached.model.cfg
    masks = build_masks(cap.contributions, rho_n, groups_for(cfg.num_inference_timesteps, num_groups))
    return GrootReference(GrootContextEntry(cfg.fingerprint(), cap.x, cap.y), GrootEntry(cfg.fingerprint(), masks, rho_n))


def calibrate_groot(model, ratios, image_rows: int, text_rows: int, timer=None, seed: int = 0):
    """One Qwen3 FFN at the prefill's shape (P image + L text rows) and one DiT FFN over a step group (its dense
    anchor, then the masked steps), dense and through the cache wrappers at `ratios`, on synthetic rows of the
    model's dtype: whether each cache pays on this machine."""
    from runtime.caches import Calibration, PhaseCheck, median_ms

    timer = timer or median_ms
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    inner = model.backbone.language_model.layers[0].mlp
    inner = inner.inner if isinstance(inner, GrootContextFFN) else inner
    dt = inner.gate_proj.weight.dtype
    rand = lambda *shape: torch.randn(*shape, generator=g).to(dt)  # noqa: E731
    P, L, D = image_rows, text_rows, cfg.backbone_embedding_dim
    vlm = GrootContextFFN(inner)
    x = rand(1, P + L, D)
    vlm.state = (torch.arange(P), torch.arange(P, P + L), rand(P, D), rand(P, D), top_count(ratios.rho_p, P))
    context = PhaseCheck(timer(lambda: vlm(x)), timer(lambda: inner(x)))
    ff = model.action_head.model.transformer_blocks[0].ff
    ff = ff.inner if isinstance(ff, GrootCacheFFN) else ff
    flow = FlowState(num_steps=cfg.num_inference_timesteps)
    wrapper = GrootCacheFFN(ff, flow)
    k = top_count(ratios.rho_n, cfg.mlp_dim)
    idx = torch.randperm(cfg.mlp_dim, generator=g)[:k].sort().values
    weights = (ff.net[0].proj.weight.index_select(0, idx), ff.net[0].proj.bias.index_select(0, idx),
               ff.net[2].weight.index_select(1, idx).contiguous(), idx)
    group = groups_for(cfg.num_inference_timesteps)[0]
    xa = rand(1, 1 + cfg.action_horizon, cfg.input_embedding_dim)

    def steps(fn):
        def run():
            out = []
            for s in group:
                flow.step = s
                out.append(fn(xa))
            wrapper._anchor.clear()
            return out
        return run

    wrapper.state, wrapper.anchors = {s: (0, weights) for s in group}, {group[0]}
    action = PhaseCheck(timer(steps(wrapper)), timer(steps(ff)))
    return Calibration(ratios, context, action)
