"""Both caches inside X-VLA's denoising loop (paper §6.1: its visual features are concatenated
with the denoising actions, so visual-token and neuron sparsity apply together per step).

In every block's FFN at every flow step s, the sequence splits into
[action rows C | context rows V = Tv + Ta | soft-prompt rows Ls]:

* context rows (Context Cache): rank by input drift against the reference's same block and
  step, `RMS(x − x̄_s) / max(RMS(x), 1e-6)`; recompute the top ⌈ρp·V⌉, reuse ȳ_s for the rest;
* action rows (Action Cache): dense at each group's anchor step, else
  `ŷ = y_anchor + (h[:, M] − h_anchor[:, M]) @ W_fc2[:, M]ᵀ` with h evaluated only on the
  reference's group-shared neurons M (fc1 rows and bias gathered once per entry);
* soft-prompt rows: always recomputed (a handful of rows).

Attention, norms and projections stay dense. At ρp = ρn = 1 a call is the dense call.
A pack stores compact inputs (Florence-2's context, proprio, domain, the reference's noise);
`reconstruct_xvla_entry` replays the reference densely to rebuild x̄, ȳ and the masks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.caches import PassThrough, build_masks, contributions, drift, select_rows
from runtime.errors import CacheEntryError
from runtime.flow import FlowState
from runtime.ratios import Ratios, groups_for, top_count
from runtime.xvla.model import XFFN, XVLA, Context, base_xffn, capture_xffn
from runtime.xvla.config import XVLAConfig


@dataclass
class XVLACompact:
    """What a pack stores per reference call: enough to replay it densely."""

    vlm_features: Tensor  # [Tv, Dp] Florence-2 encoder output (16-bit in packs)
    aux_visual_inputs: Tensor  # [Ta, Dp]
    proprio: Tensor  # [dim_proprio]
    domain_id: int
    noise: Tensor  # [C, A] the reference's x1

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.vlm_features, self.aux_visual_inputs, self.proprio,
                                                          self.noise)) + 8

    def half(self) -> XVLACompact:
        """16-bit copy of the large tensors, as a pack stores them."""
        return XVLACompact(self.vlm_features.half(), self.aux_visual_inputs.half(), self.proprio.float(),
                           self.domain_id, self.noise.float())


@dataclass
class XVLAEntry:
    """A reconstructed entry: per block and step the context rows' FFN inputs x̄ and outputs ȳ,
    per block and group the ranked neuron masks of the action rows."""

    config_fingerprint: str
    x_ref: Tensor  # [depth, T, V, D]
    y_ref: Tensor  # [depth, T, V, D]
    masks: list[list[Tensor]]  # [block][group] int64 [K], most important first
    mask_ratio: float
    _gathered: dict = field(default_factory=dict, repr=False)  # (block, group, K) → weights

    def nbytes(self) -> int:
        return (self.x_ref.numel() * self.x_ref.element_size() * 2
                + sum(m.numel() * m.element_size() for ms in self.masks for m in ms))

    def check(self, cfg: XVLAConfig, num_context: int, steps: int) -> None:
        if self.config_fingerprint != cfg.fingerprint():
            raise CacheEntryError(f"reference entry was built for X-VLA config {self.config_fingerprint}, this model is "
                                  f"{cfg.name} ({cfg.fingerprint()}); rebuild the entry or pack for it")
        want = (cfg.depth, steps, num_context, cfg.hidden_size)
        if tuple(self.x_ref.shape) != want or tuple(self.y_ref.shape) != want:
            raise CacheEntryError(f"reference entry rows {tuple(self.x_ref.shape)}, this call needs {want} "
                                  "(blocks, steps, context rows, width): the views, prompt length or steps differ")


def reference_noise(cfg: XVLAConfig, seed: int) -> Tensor:
    """A pack entry's x1 [C, A], drawn again from its seed (float32; cast to the model's dtype on use)."""
    from runtime.xvla.model import build_action_space

    dim = build_action_space(cfg).dim_action
    return torch.randn(cfg.chunk_size, dim, generator=torch.Generator().manual_seed(int(seed)))




def compact_from_call(ctx: Context, proprio: Tensor, domain_id: Tensor, noise: Tensor) -> XVLACompact:
    """Batch-1 call inputs → compact inputs."""
    return XVLACompact(ctx.vlm_features[0].clone(), ctx.aux_visual_inputs[0].clone(), proprio[0].clone(),
                       int(domain_id[0]), noise[0].clone())


def compact_call(model: XVLA, compact: XVLACompact) -> tuple[Context, Tensor, Tensor, Tensor]:
    """Compact inputs → (context, proprio, domain_id, noise) with batch 1, in the model's dtype."""
    dt = model.dtype
    ctx = Context(compact.vlm_features[None].to(dt), compact.aux_visual_inputs[None].to(dt))
    return ctx, compact.proprio[None].to(dt), torch.tensor([compact.domain_id]), compact.noise[None].to(dt)


@torch.no_grad()
def dense_capture(model: XVLA, compact: XVLACompact, steps: int | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Replay a call densely from its own x1 → (prediction [1, C, A], context rows' FFN inputs x and
    outputs y [depth, T, V, D], action rows' contributions [T, depth, F])."""
    cfg = model.cfg
    ctx, proprio, domain_id, x1 = compact_call(model, compact)
    C, V = x1.shape[1], ctx.vlm_features.shape[1] + ctx.aux_visual_inputs.shape[1]
    with _dense(model), capture_xffn(model) as records:
        pred = model.denoise(ctx, proprio, domain_id, x1, steps)
    T = model.flow.num_steps
    x = torch.empty(cfg.depth, T, V, cfg.hidden_size, dtype=model.dtype)
    y = torch.empty_like(x)
    c = torch.zeros(T, cfg.depth, cfg.mlp_dim)
    w2 = [base_xffn(b.mlp).fc2.weight.float() for b in model.transformer.blocks]
    for r in records:
        x[r.block, r.step] = r.x[0, C:C + V]
        y[r.block, r.step] = r.y[0, C:C + V]
        c[r.step, r.block] = contributions(r.h[:, :C].float(), w2[r.block]).sum(0)
    return pred, x, y, c


def reconstruct_xvla_entry(model: XVLA, compact: XVLACompact, rho_n: float = 0.5, num_groups: int = 2,
                           steps: int | None = None) -> XVLAEntry:
    """Replay the reference densely, capturing every block FFN at every step."""
    _, x_ref, y_ref, c = dense_capture(model, compact, steps)
    masks = build_masks(c, rho_n, groups_for(x_ref.shape[1], num_groups))
    return XVLAEntry(model.cfg.fingerprint(), x_ref, y_ref, masks, rho_n)


@dataclass
class GatheredFFN:
    """fc1 rows (and bias) and fc2 columns of one mask, contiguous."""

    w1: Tensor  # [K, D]
    b1: Tensor  # [K]
    w2: Tensor  # [D, K]
    idx: Tensor  # [K] ascending

    def weights(self) -> tuple[Tensor, ...]:
        return self.w1, self.b1, self.w2

    @classmethod
    def gather(cls, ffn: XFFN, idx: Tensor) -> GatheredFFN:
        return cls(ffn.fc1.weight.index_select(0, idx), ffn.fc1.bias.index_select(0, idx),
                   ffn.fc2.weight.index_select(1, idx).contiguous(), idx)


@dataclass
class _CallState:
    x_ref: Tensor | None  # [T, V, D] for this block, or None (context rows dense)
    y_ref: Tensor | None
    k: int  # context rows recomputed per step
    action: dict[int, tuple[int, GatheredFFN]] | None  # step → (group, weights), or None (action rows dense)
    anchors: set[int]


class XVLACacheFFN(nn.Module):
    """A block FFN that recomputes only drifted context rows and runs masked action rows."""

    def __init__(self, inner: XFFN, flow: FlowState, num_actions: int):
        super().__init__()
        self.inner = inner
        self.flow = flow
        self.num_actions = num_actions
        self.state: _CallState | None = None
        self._anchor: dict[int, Tensor] = {}  # group → y_anchor − h_anchor[:, M] W_Mᵀ  [C, D]
        self.rows_recomputed: dict[int, int] = {}  # step → context rows recomputed
        self.neurons_used: dict[int, int] = {}  # step → neurons evaluated for the action rows

    def forward(self, x: Tensor) -> Tensor:  # x [1, N, D]
        st, s = self.state, self.flow.step
        if st is None:
            return self.inner(x)
        C = self.num_actions
        V = st.x_ref.shape[1] if st.x_ref is not None else 0
        xa, xv, xs = x[0, :C], x[0, C:C + V], x[0, C + V:]  # [C, D], [V, D], [Ls, D]
        idx = select_rows(drift(xv, st.x_ref[s]), st.k) if V else None
        action = st.action.get(s) if st.action is not None else None
        masked = action is not None and s not in st.anchors
        rows = [xv.index_select(0, idx) if V else xv, xs] + ([] if masked else [xa])
        h = self.inner.activation(torch.cat(rows))  # one GEMM pair for every densely computed row
        y = self.inner.fc2(h)
        k, Ls = (st.k if V else 0), xs.shape[0]
        out = torch.empty_like(x)
        if V:
            out[0, C:C + V] = st.y_ref[s]
            out[0, C:C + V].index_copy_(0, idx, y[:k])
        out[0, C + V:] = y[k:k + Ls]
        if masked:
            group, w = action
            h_m = F.gelu(F.linear(xa, w.w1, w.b1), approximate="tanh")  # [C, K]
            out[0, :C] = self._anchor[group] + F.linear(h_m, w.w2)
            self.neurons_used[s] = h_m.shape[-1]
        else:
            ya = y[k + Ls:]
            out[0, :C] = ya
            if action is not None:  # an anchor: keep y_a − h_a,M W_Mᵀ for the group's other steps
                group, w = action
                self._anchor[group] = ya - F.linear(h[k + Ls:].index_select(-1, w.idx), w.w2)
            self.neurons_used[s] = self.inner.fc1.out_features
        self.rows_recomputed[s] = k
        return out


def install_xvla_caches(model: XVLA) -> list[XVLACacheFFN]:
    """Wrap every block FFN (idempotent); wrappers pass through until a call sets their state."""
    for b in model.transformer.blocks:
        if not isinstance(b.mlp, XVLACacheFFN):
            b.mlp = XVLACacheFFN(b.mlp, model.flow, model.cfg.chunk_size)
    return [b.mlp for b in model.transformer.blocks]


def _dense(model: XVLA) -> PassThrough:
    """Every cache wrapper of `model` passes through (to reconstruct entries)."""
    return PassThrough([b.mlp for b in model.transformer.blocks if isinstance(b.mlp, XVLACacheFFN)])


@dataclass
class XVLACallStats:
    rows_recomputed: list[dict[int, int]]  # per block: step → context rows recomputed
    context_rows: int  # V
    neurons_used: list[dict[int, int]]  # per block: step → neurons evaluated for the action rows
    denoise_ms: float
    gather_ms: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class CachedXVLA:
    """Runs X-VLA denoising loops with a reference entry and ratios; dense without one."""

    def __init__(self, model: XVLA, num_groups: int = 2):
        self.model = model
        self.num_groups = num_groups
        self.wrappers = install_xvla_caches(model)

    def prepare(self, entry: XVLAEntry, rho_n: float) -> float:
        """Gather the masked weights for `entry` (idempotent, off the critical path); ms spent."""
        t = time.perf_counter()
        k = top_count(rho_n, self.model.cfg.mlp_dim)
        for bi, w in enumerate(self.wrappers):
            for g, ranked in enumerate(entry.masks[bi]):
                if (bi, g, k) not in entry._gathered:
                    entry._gathered[(bi, g, k)] = GatheredFFN.gather(w.inner, ranked[:k].sort().values)
        return 1e3 * (time.perf_counter() - t)

    @torch.no_grad()
    def denoise(self, ctx: Context, proprio: Tensor, domain_id: Tensor, noise: Tensor, entry: XVLAEntry | None,
                ratios: Ratios | None, use_context: bool = True, use_action: bool = True,
                steps: int | None = None) -> tuple[Tensor, XVLACallStats]:
        """One call's denoising loop (batch 1) → (prediction before post-processing [1, C, A], stats)."""
        cfg = self.model.cfg
        if noise.shape[0] != 1:
            raise CacheEntryError(f"cached calls take batch 1 (one robot, one reference), got batch {noise.shape[0]}")
        T = max(1, int(steps or cfg.num_steps))
        V = ctx.vlm_features.shape[1] + ctx.aux_visual_inputs.shape[1]
        gather_ms = 0.0
        if entry is not None:
            if ratios is None:
                raise CacheEntryError("a cached call needs ratios with its reference entry")
            entry.check(cfg, V, T)
            if use_action and ratios.rho_n > entry.mask_ratio + 1e-9:
                raise CacheEntryError(f"rho_n {ratios.rho_n} exceeds the {entry.mask_ratio} its masks were built with; "
                                      "rebuild the entry at a higher rho_n or choose a faster preset")
            if use_action:
                gather_ms = self.prepare(entry, ratios.rho_n)
            groups = groups_for(T, self.num_groups)
            kn = top_count(ratios.rho_n, cfg.mlp_dim)
            k = top_count(ratios.rho_p, V)
            for bi, w in enumerate(self.wrappers):
                action = ({s: (g, entry._gathered[(bi, g, kn)]) for g, st in enumerate(groups) for s in st}
                          if use_action else None)
                w.state = _CallState(entry.x_ref[bi] if use_context else None, entry.y_ref[bi] if use_context else None,
                                     k, action, {st[0] for st in groups})
        t0 = time.perf_counter()
        try:
            out = self.model.denoise(ctx, proprio, domain_id, noise, T)
        finally:
            rows = [dict(w.rows_recomputed) if w.state is not None and w.state.x_ref is not None else {s: V for s in range(T)}
                    for w in self.wrappers]
            neurons = [dict(w.neurons_used) if w.state is not None else {s: cfg.mlp_dim for s in range(T)}
                       for w in self.wrappers]
            for w in self.wrappers:
                w.state = None
                w._anchor.clear()
                w.rows_recomputed.clear()
                w.neurons_used.clear()
        return out, XVLACallStats(rows, V, neurons, 1e3 * (time.perf_counter() - t0), gather_ms)


@torch.no_grad()
def calibrate_xvla(model: XVLA, ratios: Ratios, context_rows: int, timer=None, seed: int = 0):
    """X-VLA's `runtime.caches.calibrate`: one block FFN over a step group (its anchor, then the masked
    steps) at the served sequence [C action | V context | Ls prompts], each cache alone through the
    wrapper against the dense FFN, on synthetic rows of the model's dtype."""
    from runtime.caches import Calibration, PhaseCheck, median_ms

    timer = timer or median_ms
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    inner = base_xffn(model.transformer.blocks[0].mlp)
    dt = inner.fc1.weight.dtype
    C, V, T = cfg.chunk_size, context_rows, cfg.num_steps
    rand = lambda *shape: torch.randn(*shape, generator=g).to(dt)  # noqa: E731
    x = rand(1, C + V + cfg.len_soft_prompts, cfg.hidden_size)
    flow = FlowState(num_steps=T)
    group = groups_for(T)[0]
    k = top_count(ratios.rho_n, cfg.mlp_dim)
    w = GatheredFFN.gather(inner, torch.randperm(cfg.mlp_dim, generator=g)[:k].sort().values)

    def steps(ffn, state):
        def run():
            out = []
            for s in group:
                flow.step = s
                ffn.state = state
                out.append(ffn(x))
            ffn._anchor.clear()
            return out
        return run

    def dense():
        return [inner(x) for _ in group]

    wrapper = XVLACacheFFN(inner, flow, C)
    ref = rand(T, V, cfg.hidden_size)
    context = _CallState(ref, ref, top_count(ratios.rho_p, V), None, {group[0]})
    action = _CallState(None, None, 0, {s: (0, w) for s in group}, {group[0]})
    return Calibration(ratios, PhaseCheck(timer(steps(wrapper, context)), timer(dense)),
                       PhaseCheck(timer(steps(wrapper, action)), timer(dense)))
