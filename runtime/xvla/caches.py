"""Both caches inside X-VLA's denoising loop (paper §6.1: its visual features are concatenated
with the denoising actions, so visual-token and neuron sparsity apply together per step).

The sequence splits into [action rows C | ranked rows R: context rows V = Tv + Ta, then soft prompts Ls]:

* ranked rows (Context Cache, token sparsity): once per call, rank the rows entering block 0 after
  the action rows by drift against the reference's, `RMS(x − x̄) / max(RMS(x), 1e-6)`, and keep the
  top ⌈ρp·R⌉. Only kept rows run through the loop (norms, Q/K/V and output projections, FFN); the
  others exist only as keys and values, block 0's from this call (they do not depend on the
  step), later blocks' the reference's at the same block and step. The soft prompts enter block 0
  as the domain's learned rows, the reference's own (drift 0), so they are the first rows skipped;
  like a skipped context row, they change in later blocks only through what they attend to;
* action rows (Action Cache): dense at each group's anchor step, else
  `ŷ = y_anchor + (h[:, M] − h_anchor[:, M]) @ W_fc2[:, M]ᵀ` with h evaluated only on the
  reference's group-shared neurons M (fc1 rows and bias gathered once per entry).

* steps (with `skip_steps`, rMuscle and step skipping combined): the reference's dense replay records how much
  its prediction moved at each step; the `skip_steps` steps where it moved least (never step 0 nor a group's
  anchor) reuse the call's previous prediction instead of running the transformer, as DP-Cache's skipped steps do.

At ρp = ρn = 1 (and no skipped step) a call is the dense call. A pack stores compact inputs (Florence-2's context,
proprio, domain, the reference's noise); `reconstruct_xvla_entry` replays the reference densely to
rebuild x̄, the keys and values and the masks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.caches import PassThrough, build_masks, contributions, drift, select_rows
from runtime.errors import CacheEntryError
from runtime.flow import FlowState, KeepSteps, ReuseSteps
from runtime.ratios import Ratios, groups_for, top_count
from runtime.xvla.model import XFFN, XVLA, Context, StepInvariant, base_xffn, capture_xffn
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
    """A reconstructed entry: the ranked rows entering block 0 (x̄, what drift ranks: context rows, then soft
    prompts), per later block and step their keys and values (what skipped rows lend the kept ones), per block
    and group the ranked neuron masks of the action rows."""

    config_fingerprint: str
    rows_ref: Tensor  # [R, D] ranked rows entering block 0, position embedded (the same at every step)
    k_ref: Tensor  # [depth − 1, T, H, R, Dh] blocks 1.. keys of the ranked rows, every step
    v_ref: Tensor  # [depth − 1, T, H, R, Dh]
    masks: list[list[Tensor]]  # [block][group] int64 [K], most important first
    mask_ratio: float
    step_change: Tensor | None = None  # [T] the reference's prediction's relative change at each step (inf at 0)
    _gathered: dict = field(default_factory=dict, repr=False)  # (block, group, K) → weights

    def nbytes(self) -> int:
        return (sum(t.numel() * t.element_size() for t in (self.rows_ref, self.k_ref, self.v_ref))
                + sum(m.numel() * m.element_size() for ms in self.masks for m in ms)
                + (0 if self.step_change is None else self.step_change.numel() * self.step_change.element_size()))

    def check(self, cfg: XVLAConfig, num_ranked: int, steps: int) -> None:
        if self.config_fingerprint != cfg.fingerprint():
            raise CacheEntryError(f"reference entry was built for X-VLA config {self.config_fingerprint}, this model is "
                                  f"{cfg.name} ({cfg.fingerprint()}); rebuild the entry or pack for it")
        H = cfg.num_heads
        want = (cfg.depth - 1, steps, H, num_ranked, cfg.hidden_size // H)
        if (tuple(self.rows_ref.shape) != (num_ranked, cfg.hidden_size) or tuple(self.k_ref.shape) != want
                or tuple(self.v_ref.shape) != want):
            raise CacheEntryError(f"reference entry keys {tuple(self.k_ref.shape)}, this call needs {want} "
                                  "(later blocks, steps, heads, context rows, head width): the views, prompt length "
                                  "or steps differ")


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


@dataclass
class DenseCapture:
    """A dense replay of one call: what an entry keeps of it, and what validate and profile compare."""

    prediction: Tensor  # [1, C, A]
    rows: Tensor  # [R, D] ranked rows entering block 0 (context rows, then soft prompts)
    k: Tensor  # [depth − 1, T, H, R, Dh] blocks 1.. keys of the ranked rows, per step
    v: Tensor  # [depth − 1, T, H, R, Dh]
    contributions: Tensor  # [T, depth, F] action rows' per-neuron contributions
    step_change: Tensor  # [T] relative change of the prediction from the previous step (inf at step 0)


def kv_rows(k: Tensor, v: Tensor) -> Tensor:
    """Keys and values [depth − 1, T, H, R, Dh] → per (block ≥ 1, step) cell, block-major, each ranked row's
    keys and values [cells, R, 2D]: what the Context Cache reuses of a skipped row."""
    k, v = (t.flatten(0, 1).transpose(1, 2).flatten(2) for t in (k, v))  # [cells, R, D]
    return torch.cat([k, v], dim=-1)


@torch.no_grad()
def dense_capture(model: XVLA, compact: XVLACompact, steps: int | None = None) -> DenseCapture:
    """Replay a call densely from its own x1, every block's attention and FFN recorded at every step."""
    cfg = model.cfg
    ctx, proprio, domain_id, x1 = compact_call(model, compact)
    C = x1.shape[1]
    R = ctx.vlm_features.shape[1] + ctx.aux_visual_inputs.shape[1] + cfg.len_soft_prompts
    blocks = model.transformer.blocks
    kv: list[tuple[int, int, Tensor, Tensor]] = []
    for i, b in enumerate(blocks[1:], start=1):
        b.attn.recorder = lambda _m, k, v, i=i: kv.append((i, model.flow.step, k[0, :, C:C + R], v[0, :, C:C + R]))
    keep = KeepSteps()
    try:
        with _dense(model), capture_xffn(model) as records:
            pred = model.denoise(ctx, proprio, domain_id, x1, steps, step_hook=keep)
    finally:
        for b in blocks:
            b.attn.recorder = None
    T, H = model.flow.num_steps, cfg.num_heads
    k = torch.empty(cfg.depth - 1, T, H, R, cfg.hidden_size // H, dtype=model.dtype)
    v = torch.empty_like(k)
    for i, s, ki, vi in kv:
        k[i - 1, s], v[i - 1, s] = ki, vi
    c = torch.zeros(T, cfg.depth, cfg.mlp_dim)
    w2 = [base_xffn(b.mlp).fc2.weight.float() for b in blocks]
    for r in records:
        c[r.step, r.block] = contributions(r.h[:, :C].float(), w2[r.block]).sum(0)
    rows = model.transformer.step_invariant(model.transformer.project_context(ctx, domain_id), domain_id, C).rest[0]
    return DenseCapture(pred, rows.clone(), k, v, c, step_changes(keep.predictions))


def step_changes(preds: list[Tensor]) -> Tensor:
    """Per-step predictions → [T] each one's relative L2 change from the one before (inf at step 0)."""
    change = [float("inf")] + [((p.float() - q.float()).norm() / p.float().norm().clamp_min(1e-12)).item()
                               for q, p in zip(preds, preds[1:])]
    return torch.tensor(change, dtype=torch.float32)


def skipped_steps(step_change: Tensor, n: int, anchors: set[int]) -> frozenset[int]:
    """The `n` steps whose reference prediction moved least, never step 0 nor an anchor (ties: the earlier step)."""
    free = [s for s in range(1, step_change.numel()) if s not in anchors]
    if n < 0:
        raise CacheEntryError(f"skip_steps {n}: give 0 or more steps")
    if n > len(free):
        raise CacheEntryError(f"skip_steps {n}: only {len(free)} of {step_change.numel()} steps can be skipped "
                              "(step 0 and each step group's anchor always run)")
    return frozenset(sorted(free, key=lambda s: (float(step_change[s]), s))[:n])


def reconstruct_xvla_entry(model: XVLA, compact: XVLACompact, rho_n: float = 0.5, num_groups: int = 2,
                           steps: int | None = None) -> XVLAEntry:
    """Replay the reference densely, keeping its block-0 ranked rows, later blocks' keys and values, masks."""
    cap = dense_capture(model, compact, steps)
    masks = build_masks(cap.contributions, rho_n, groups_for(cap.contributions.shape[0], num_groups))
    return XVLAEntry(model.cfg.fingerprint(), cap.rows, cap.k, cap.v, masks, rho_n, cap.step_change)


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
    action: dict[int, tuple[int, GatheredFFN]]  # step → (group, weights)
    anchors: set[int]


class XVLACacheFFN(nn.Module):
    """A block FFN whose first `num_actions` rows run on the reference's neuron masks between anchor steps."""

    def __init__(self, inner: XFFN, flow: FlowState, num_actions: int):
        super().__init__()
        self.inner = inner
        self.flow = flow
        self.num_actions = num_actions
        self.state: _CallState | None = None
        self._anchor: dict[int, Tensor] = {}  # group → y_anchor − h_anchor[:, M] W_Mᵀ  [C, D]
        self.neurons_used: dict[int, int] = {}  # step → neurons evaluated for the action rows

    def forward(self, x: Tensor) -> Tensor:  # x [1, N, D]: action rows first
        st, s = self.state, self.flow.step
        if st is None:
            return self.inner(x)
        C = self.num_actions
        action = st.action.get(s)
        if action is None or s in st.anchors:
            h = self.inner.activation(x)
            out = self.inner.fc2(h)
            if action is not None:  # an anchor: keep y_a − h_a,M W_Mᵀ for the group's other steps
                group, w = action
                self._anchor[group] = out[0, :C] - F.linear(h[0, :C].index_select(-1, w.idx), w.w2)
            self.neurons_used[s] = self.inner.fc1.out_features
            return out
        group, w = action
        out = torch.empty_like(x)
        out[0, C:] = self.inner(x[0, C:])
        h_m = F.gelu(F.linear(x[0, :C], w.w1, w.b1), approximate="tanh")  # [C, K]
        out[0, :C] = self._anchor[group] + F.linear(h_m, w.w2)
        self.neurons_used[s] = h_m.shape[-1]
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
class TokenPlan:
    """One call's token sparsity: which rows of the step-invariant `rest` run through the loop, and the
    reference's keys and values standing in for the skipped rows at blocks 1.."""

    keep: Tensor  # [k] positions in rest of the kept rows, ascending
    rows: Tensor  # [1, k, D] the kept rows of rest
    q: Tensor  # [1, H, k, Dh] block 0's queries of them (step-invariant, as its keys and values)
    k_skip: Tensor | None  # [depth − 1, T, H, R − k, Dh], None when every row is kept
    v_skip: Tensor | None

    @classmethod
    def choose(cls, inv: StepInvariant, entry: XVLAEntry, k: int) -> TokenPlan:
        R = inv.rest.shape[1]
        keep = select_rows(drift(inv.rest[0], entry.rows_ref), k)
        rows, q = inv.rest.index_select(1, keep), inv.heads[0].index_select(2, keep)
        if k == R:
            return cls(keep, rows, q, None, None)
        skipped = torch.ones(R, dtype=torch.bool)
        skipped[keep] = False
        skip = skipped.nonzero().squeeze(1)
        return cls(keep, rows, q, entry.k_ref.index_select(3, skip), entry.v_ref.index_select(3, skip))


def sparse_step(model: XVLA, plan: TokenPlan, inv: StepInvariant, x_t: Tensor, proprio: Tensor, t: Tensor,
                domain_id: Tensor) -> Tensor:
    """One flow step over [action rows | kept rows of rest] (batch 1) → predicted clean actions [1, C, A].
    Block 0 attends to all of this call's rows (their keys and values are step-invariant); blocks 1.. to the
    kept rows and the reference's keys and values of the skipped ones."""
    tr, s, C = model.transformer, model.flow.step, inv.num_actions
    x = torch.cat([tr.action_rows(x_t, proprio, t, domain_id), plan.rows], dim=1)
    _, k, v = inv.heads.unbind(0)  # [1, H, R, Dh]
    qa, ka, va = tr.action_heads(x, C).unbind(0)  # [1, H, C, Dh]
    x = tr.blocks[0](x, heads=(torch.cat([qa, plan.q], dim=2), torch.cat([ka, k], dim=2), torch.cat([va, v], dim=2)))
    for b, block in enumerate(tr.blocks[1:]):
        x = block(x, extra_kv=None if plan.k_skip is None else (plan.k_skip[b, s][None], plan.v_skip[b, s][None]))
    return tr.decode(x[:, :C], domain_id)


@dataclass
class XVLACallStats:
    rows_recomputed: list[dict[int, int]]  # per block: step → ranked rows run through the block (skipped steps absent)
    context_rows: int  # R: the rows the Context Cache ranks (context rows and soft prompts)
    neurons_used: list[dict[int, int]]  # per block: step → neurons evaluated for the action rows
    denoise_ms: float
    gather_ms: float
    steps_skipped: list[int] = field(default_factory=list)  # steps that reused the previous prediction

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
                steps: int | None = None, skip_steps: int = 0) -> tuple[Tensor, XVLACallStats]:
        """One call's denoising loop (batch 1) → (prediction before post-processing [1, C, A], stats). With an
        entry, `skip_steps` steps reuse the previous prediction: those where the reference's moved least."""
        cfg = self.model.cfg
        if noise.shape[0] != 1:
            raise CacheEntryError(f"cached calls take batch 1 (one robot, one reference), got batch {noise.shape[0]}")
        T = max(1, int(steps or cfg.num_steps))
        R = ctx.vlm_features.shape[1] + ctx.aux_visual_inputs.shape[1] + cfg.len_soft_prompts
        gather_ms, k, step, skip = 0.0, R, None, frozenset()
        if entry is not None:
            if ratios is None:
                raise CacheEntryError("a cached call needs ratios with its reference entry")
            entry.check(cfg, R, T)
            if use_action and ratios.rho_n > entry.mask_ratio + 1e-9:
                raise CacheEntryError(f"rho_n {ratios.rho_n} exceeds the {entry.mask_ratio} its masks were built with; "
                                      "rebuild the entry at a higher rho_n or choose a faster preset")
            groups = groups_for(T, self.num_groups)
            anchors = {st[0] for st in groups}
            if use_action:
                gather_ms = self.prepare(entry, ratios.rho_n)
                kn = top_count(ratios.rho_n, cfg.mlp_dim)
                for bi, w in enumerate(self.wrappers):
                    w.state = _CallState({s: (g, entry._gathered[(bi, g, kn)]) for g, st in enumerate(groups) for s in st},
                                         anchors)
            if use_context:
                k, plans = top_count(ratios.rho_p, R), []

                def sparse(inv, x_t, proprio, t, domain_id):
                    if not plans:  # the call's selection, once: the rows entering block 0 do not change with the step
                        plans.append(TokenPlan.choose(inv, entry, k))
                    return sparse_step(self.model, plans[0], inv, x_t, proprio, t, domain_id)
                step = sparse
            if skip_steps:
                if entry.step_change is None:
                    raise CacheEntryError("this entry holds no per-step reference predictions; rebuild it to skip steps")
                skip = skipped_steps(entry.step_change, skip_steps, anchors)
        t0 = time.perf_counter()
        try:
            out = self.model.denoise(ctx, proprio, domain_id, noise, T, step_hook=ReuseSteps(skip) if skip else None,
                                     transformer_step=step)
        finally:
            neurons = [dict(w.neurons_used) if w.state is not None else {s: cfg.mlp_dim for s in range(T)}
                       for w in self.wrappers]
            for w in self.wrappers:
                w.state = None
                w._anchor.clear()
                w.neurons_used.clear()
        rows = [{s: k for s in range(T) if s not in skip} for _ in self.wrappers]
        neurons = [{s: n for s, n in d.items() if s not in skip} for d in neurons]
        return out, XVLACallStats(rows, R, neurons, 1e3 * (time.perf_counter() - t0), gather_ms, sorted(skip))


@torch.no_grad()
def calibrate_xvla(model: XVLA, ratios: Ratios, context_rows: int, timer=None, seed: int = 0):
    """X-VLA's `runtime.caches.calibrate` at the served sequence [C action | V context | Ls prompts] (`context_rows`
    V; the Context Cache ranks the V + Ls), on synthetic
    rows of the model's dtype, each cache alone against dense: the Context Cache as a later block over the kept
    rows with the skipped rows' keys and values, the Action Cache as one block FFN over a step group (its
    anchor, then the masked steps) through the wrapper."""
    from runtime.caches import Calibration, PhaseCheck, median_ms

    timer = timer or median_ms
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    block = model.transformer.blocks[-1]
    inner = base_xffn(block.mlp)
    dt = inner.fc1.weight.dtype
    C, V, T, Ls, H = cfg.chunk_size, context_rows, cfg.num_steps, cfg.len_soft_prompts, cfg.num_heads
    rand = lambda *shape: torch.randn(*shape, generator=g).to(dt)  # noqa: E731
    x = rand(1, C + V + Ls, cfg.hidden_size)
    flow = FlowState(num_steps=T)
    group = groups_for(T)[0]
    kept = top_count(ratios.rho_p, V + Ls)  # of the ranked rows: context rows and soft prompts
    xk = x[:, :C + kept].contiguous()
    skipped = rand(2, 1, H, V + Ls - kept, cfg.hidden_size // H)
    w = GatheredFFN.gather(inner, torch.randperm(cfg.mlp_dim, generator=g)[:top_count(ratios.rho_n, cfg.mlp_dim)].sort().values)
    wrapper = XVLACacheFFN(inner, flow, C)
    action = _CallState({s: (0, w) for s in group}, {group[0]})

    def masked():
        out = []
        for s in group:
            flow.step = s
            wrapper.state = action
            out.append(wrapper(x))
        wrapper._anchor.clear()
        return out

    with _dense(model):
        context = PhaseCheck(timer(lambda: [block(xk, extra_kv=tuple(skipped)) for _ in group]),
                             timer(lambda: [block(x) for _ in group]))
    return Calibration(ratios, context, PhaseCheck(timer(masked), timer(lambda: [inner(x) for _ in group])))
