"""The dual-phase cache (paper §4.1): Context Cache for the VLM prefill, Action Cache for the
flow-matching denoise, both as wrappers around the model's own FFN modules.

* Context Cache: per VLM layer, rank visual rows by input drift
  `RMS(x − x̄) / max(RMS(x), 1e-6)`, recompute the top ⌈ρp·P⌉ rows (and every text/state row)
  through the FFN, and reuse the reference outputs ȳ for the rest. Attention stays dense.
* Action Cache: dense anchors at the first step of each group ({0–4}, {5–9} for 10 steps);
  at the other steps `ŷ = y_anchor + (h[:, M] − h_anchor[:, M]) @ W_down[:, M]ᵀ`, with h
  computed only for the reference's group-shared neurons M.
* Mask construction (offline, used by build-pack): contribution
  `c = (Σ_r |h|) · ‖W_down[:, n]‖₂`; per layer top ⌈ρn·F⌉ per step, union within the group,
  rank the union by summed contribution, keep the top ⌈ρn·F⌉.

Nothing in `model.py` knows caches exist: `install_caches` swaps FFN modules, the wrappers
hold the original as `.inner` and pass through to it when no call state is set.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from runtime.pi05.config import Pi05Config, live_vlm_layers
from runtime.caches import Calibration, PassThrough, PhaseCheck, contributions, drift, median_ms, select_rows
from runtime.ratios import Ratios, groups_for, top_count
from runtime.errors import CacheEntryError
from runtime.flow import FlowState
from runtime.pi05.model import GemmaFFN, Pi05, capture_ffn


# ----------------------------------------------------------------------------- entries




@dataclass
class CompactInputs:
    """What a pack stores per policy call: enough to rebuild the full entry by a dense prefill."""

    features: Tensor  # [Ncam, N, Dv] SigLIP output of layer cfg.feature_layer (16-bit in packs)
    img_masks: Tensor  # [Ncam] bool
    tokens: Tensor  # [L] int64 (prompt incl. discretised state)
    token_mask: Tensor  # [L] bool


@dataclass
class ReferenceEntry:
    """A full cache entry: per VLM layer the reference's post-norm FFN inputs x̄ and outputs ȳ
    for the visual rows, and per expert layer and group the neuron mask (ranked, most important
    first, so one entry serves every ρn up to the one it was built with)."""

    config_fingerprint: str
    x_ref: list[Tensor]  # per VLM layer [P, D]
    y_ref: list[Tensor]  # per VLM layer [P, D]
    masks: list[list[Tensor]] | None = None  # [expert layer][group] int64 [K], ranked
    mask_ratio: float | None = None  # ρn the masks were built with
    entry_id: int = -1
    _gathered: dict = field(default_factory=dict, repr=False)  # (layer, group, K) → weights

    def nbytes(self) -> int:
        n = sum(t.numel() * t.element_size() for t in (*self.x_ref, *self.y_ref))
        if self.masks:
            n += sum(m.numel() * m.element_size() for ms in self.masks for m in ms)
        return n

    def check(self, cfg: Pi05Config) -> None:
        if self.config_fingerprint != cfg.fingerprint():
            raise CacheEntryError(f"reference entry was built for model config {self.config_fingerprint}, "
                                  f"this model is {cfg.name} ({cfg.fingerprint()}); rebuild the entry or pack for it")
        P, D = cfg.num_visual_tokens, cfg.vlm.width
        n = live_vlm_layers(cfg)
        if len(self.x_ref) != n or len(self.y_ref) != n:
            raise CacheEntryError(f"reference entry has {len(self.x_ref)} VLM FFN layers, the model {n}")
        for i, (x, y) in enumerate(zip(self.x_ref, self.y_ref)):
            if tuple(x.shape) != (P, D) or tuple(y.shape) != (P, D):
                raise CacheEntryError(f"reference entry layer {i}: x̄/ȳ shapes {tuple(x.shape)}/{tuple(y.shape)}, "
                                      f"expected ({P}, {D})")
        if self.masks is not None:
            if len(self.masks) != cfg.expert.depth:
                raise CacheEntryError(f"reference masks cover {len(self.masks)} expert layers, the model {cfg.expert.depth}")
            for i, ms in enumerate(self.masks):
                for m in ms:
                    if m.ndim != 1 or (m.numel() and (int(m.min()) < 0 or int(m.max()) >= cfg.expert.mlp_dim)):
                        raise CacheEntryError(f"reference mask of expert layer {i} has indices outside 0..{cfg.expert.mlp_dim - 1}")


def compact_from_features(feature: Tensor, img_masks: list[Tensor], tokens: Tensor, masks: Tensor,
                          num_cameras: int) -> CompactInputs:
    """Batch-1 prefill outputs (feature [1, P, Dv]) → compact inputs."""
    return CompactInputs(feature[0].reshape(num_cameras, -1, feature.shape[-1]).clone(),
                         torch.stack([m[0] for m in img_masks]), tokens[0].clone(), masks[0].clone())


def compact_args(compact: CompactInputs) -> tuple[tuple, list[Tensor]]:
    """Compact inputs → `Pi05.prefill`'s (images, img_masks, tokens, masks) with batch 1, and the
    per-camera features [1, N, Dv] the tower resumes from: `model.prefill(*args, features=features)`."""
    args = (None, [m.view(1) for m in compact.img_masks], compact.tokens[None], compact.token_mask[None])
    return args, [f[None] for f in compact.features]


@torch.no_grad()
def reconstruct_entry(model: Pi05, compact: CompactInputs, masks: list[list[Tensor]] | None = None,
                      mask_ratio: float | None = None, entry_id: int = -1) -> ReferenceEntry:
    """Dense prefill on an entry's compact inputs, capturing the visual rows' FFN inputs/outputs."""
    cfg = model.cfg
    P = cfg.num_visual_tokens
    args, feats = compact_args(compact)
    with _dense(model), capture_ffn(model, "vlm") as records:
        model.prefill(*args, features=feats)
    x_ref = [r.x[0, :P].clone() for r in records]
    y_ref = [r.y[0, :P].clone() for r in records]
    return ReferenceEntry(cfg.fingerprint(), x_ref, y_ref, masks, mask_ratio, entry_id)


# ----------------------------------------------------------------------------- Context Cache


class ContextCacheFFN(nn.Module):
    """VLM FFN that recomputes only drifted visual rows; text/state rows always recomputed."""

    def __init__(self, inner: GemmaFFN, num_visual: int):
        super().__init__()
        self.inner = inner
        self.num_visual = num_visual
        self.state: tuple[Tensor, Tensor, int] | None = None  # (x̄ [P, D], ȳ [P, D], k)
        self.rows_recomputed: int = 0

    def forward(self, x: Tensor) -> Tensor:  # x [B, S, D]
        if self.state is None:
            return self.inner(x)
        x_ref, y_ref, k = self.state
        P = self.num_visual
        xv, xt = x[0, :P], x[0, P:]  # [P, D], [L, D]
        idx = select_rows(drift(xv, x_ref), k)  # [k]
        rows = torch.cat([xv.index_select(0, idx), xt])  # one GEMM for selected visual + text rows
        y_rows = self.inner(rows)  # [k + L, D]
        out = torch.empty_like(x)  # [1, S, D]
        out[0, :P] = y_ref
        out[0, :P].index_copy_(0, idx, y_rows[:k])
        out[0, P:] = y_rows[k:]
        self.rows_recomputed = k + xt.shape[0]
        return out


# ----------------------------------------------------------------------------- Action Cache
@dataclass
class GatheredWeights:
    """W_gate/W_up rows and W_down columns of one mask, contiguous (gathered once per group)."""

    gate: Tensor  # [K, D]
    up: Tensor  # [K, D]
    down: Tensor  # [D, K]
    idx: Tensor  # [K] ascending

    def weights(self) -> tuple[Tensor, ...]:
        return self.gate, self.up, self.down

    @classmethod
    def gather(cls, ffn: GemmaFFN, idx: Tensor) -> GatheredWeights:
        return cls(ffn.gate_proj.weight.index_select(0, idx), ffn.up_proj.weight.index_select(0, idx),
                   ffn.down_proj.weight.index_select(1, idx).contiguous(), idx)


class ActionCacheFFN(nn.Module):
    """Expert FFN: dense at each group's anchor step, masked updates at the others."""

    def __init__(self, inner: GemmaFFN, flow: FlowState):
        super().__init__()
        self.inner = inner
        self.flow = flow
        self.state: dict[int, tuple[int, GatheredWeights]] | None = None  # step → (group, weights)
        self.anchors: set[int] = set()
        self._anchor: dict[int, tuple[Tensor, Tensor]] = {}  # group → (base [B,C,D], h_anchor[:, M])
        self.neurons_used: dict[int, int] = {}

    def forward(self, x: Tensor) -> Tensor:  # x [B, C, D]
        if self.state is None or self.flow.step not in self.state:
            return self.inner(x)
        group, w = self.state[self.flow.step]
        if self.flow.step in self.anchors:
            h = self.inner.activation(x)  # [B, C, F]
            y = self.inner.down_proj(h)
            if self.inner.recorder is not None:
                self.inner.recorder(self.inner, x, h, y)
            h_m = h.index_select(-1, w.idx)  # [B, C, K]
            # ŷ = y_a + (h_M − h_a,M) W_Mᵀ = (y_a − h_a,M W_Mᵀ) + h_M W_Mᵀ: keep the constant part.
            self._anchor[group] = (y - F.linear(h_m, w.down), h_m)
            self.neurons_used[self.flow.step] = h.shape[-1]
            return y
        base, _ = self._anchor[group]
        h_m = F.gelu(F.linear(x, w.gate), approximate="tanh") * F.linear(x, w.up)  # [B, C, K]
        self.neurons_used[self.flow.step] = h_m.shape[-1]
        return base + F.linear(h_m, w.down)  # [B, C, D]


# ----------------------------------------------------------------------------- install
def install_caches(model: Pi05) -> dict[str, list[nn.Module]]:
    """Wrap every VLM FFN in a ContextCacheFFN and every expert FFN in an ActionCacheFFN.

    Idempotent; returns the modules that now sit in the model. Wrappers pass through until a
    call sets their state, so the model stays dense outside `CachedPi05.run`.
    """
    P = model.cfg.num_visual_tokens
    for layer in model.vlm_layers:
        if not isinstance(layer.ffn, ContextCacheFFN):
            layer.ffn = ContextCacheFFN(layer.ffn, P)
    for layer in model.expert_layers:
        if not isinstance(layer.ffn, ActionCacheFFN):
            layer.ffn = ActionCacheFFN(layer.ffn, model.flow)
    return {"vlm": [l.ffn for l in model.vlm_layers], "expert": [l.ffn for l in model.expert_layers]}


def remove_caches(model: Pi05) -> dict[str, list[nn.Module]]:
    """Undo `install_caches`; returns the wrappers that were removed."""
    removed = {"vlm": [], "expert": []}
    for tower, layers in (("vlm", model.vlm_layers), ("expert", model.expert_layers)):
        for layer in layers:
            if isinstance(layer.ffn, (ContextCacheFFN, ActionCacheFFN)):
                removed[tower].append(layer.ffn)
                layer.ffn = layer.ffn.inner
    return removed


def _dense(model: Pi05) -> PassThrough:
    """Every cache wrapper of `model` passes through (used to reconstruct entries)."""
    return PassThrough([l.ffn for l in (*model.vlm_layers, *model.expert_layers)
                        if isinstance(l.ffn, (ContextCacheFFN, ActionCacheFFN))])


# ----------------------------------------------------------------------------- masks


@torch.no_grad()
def expert_contributions(model: Pi05, prefix, noise: Tensor) -> Tensor:
    """Dense denoise capturing every expert FFN → contributions [T, layers, F] (batch summed)."""
    return dense_denoise_with_contributions(model, prefix, noise)[1]


@torch.no_grad()
def dense_denoise_with_contributions(model: Pi05, prefix, noise: Tensor) -> tuple[Tensor, Tensor]:
    """Dense denoise → (actions [B, C, A], contributions [T, layers, F] batch summed)."""
    with _dense(model), capture_ffn(model, "expert") as records:
        actions = model.denoise(prefix, noise)
    T, nl = model.flow.num_steps, model.cfg.expert.depth
    w_down = [_inner(l.ffn).down_proj.weight for l in model.expert_layers]
    c = torch.zeros(T, nl, model.cfg.expert.mlp_dim)
    for r in records:
        c[r.step, r.layer] = contributions(r.h.float(), w_down[r.layer].float()).sum(0)
    return actions, c


def _inner(m: nn.Module) -> GemmaFFN:
    return m.inner if isinstance(m, (ContextCacheFFN, ActionCacheFFN)) else m


# ----------------------------------------------------------------------------- the cached model
@dataclass
class CallStats:
    rows_recomputed: list[int]  # per VLM layer: selected visual + all text rows
    visual_rows: int  # P
    neurons_used: list[dict[int, int]]  # per expert layer: step → neurons evaluated
    prefill_ms: float
    denoise_ms: float
    gather_ms: float  # weight gathering done on this call's critical path
    total_ms: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class CachedPi05:
    """Runs policy calls of one `Pi05` with a reference entry and ratios; dense without one. One thread drives it
    (runtime/deploy.py's engine): calls, reconstructions and gathers never interleave."""

    def __init__(self, model: Pi05, num_groups: int = 2):
        self.model = model
        self.num_groups = num_groups
        self.wrappers = install_caches(model)

    def prepare(self, entry: ReferenceEntry, rho_n: float) -> float:
        """Gather the masked expert weights for `entry` (idempotent); returns ms spent.

        Call it off the critical path (e.g. when the entry enters the deploy window)."""
        t = time.perf_counter()
        k = top_count(rho_n, self.model.cfg.expert.mlp_dim)
        for li, ffn in enumerate(self.wrappers["expert"]):
            for g, ranked in enumerate(entry.masks[li] if entry.masks else []):  # this layer's masks, one per group
                key = (li, g, k)
                if key not in entry._gathered:
                    idx = ranked[:k].sort().values
                    entry._gathered[key] = GatheredWeights.gather(ffn.inner, idx)
        return 1e3 * (time.perf_counter() - t)

    @torch.no_grad()
    def run(self, inputs, entry: ReferenceEntry | None, ratios: Ratios | None, noise: Tensor,
            use_context: bool = True, use_action: bool = True, features: list[Tensor] | None = None,
            ) -> tuple[Tensor, CallStats]:
        """One policy call. inputs: (images, img_masks, tokens, masks) with batch 1; `features`
        (per camera [1, N, Dv] SigLIP features at the retrieval layer) may stand in for images."""
        cfg = self.model.cfg
        images, img_masks, tokens, masks = inputs
        if tokens.shape[0] != 1:
            raise CacheEntryError(f"cached calls take batch 1 (one robot, one reference), got batch {tokens.shape[0]}")
        if entry is not None:
            if ratios is None:
                raise CacheEntryError("a cached call needs ratios with its reference entry")
            entry.check(cfg)
            if use_action and entry.masks is not None and ratios.rho_n > (entry.mask_ratio or 0) + 1e-9:
                raise CacheEntryError(f"rho_n {ratios.rho_n} exceeds the {entry.mask_ratio} its masks were built "
                                      "with; rebuild the pack at a higher rho_n or choose a faster preset")
        t0 = time.perf_counter()
        gather_ms = 0.0
        try:
            if entry is not None and use_context:
                k = top_count(ratios.rho_p, cfg.num_visual_tokens)
                for w, x_ref, y_ref in zip(self.wrappers["vlm"], entry.x_ref, entry.y_ref):
                    w.state = (x_ref, y_ref, k)
            if entry is not None and use_action and entry.masks is not None:
                gather_ms = self.prepare(entry, ratios.rho_n)
                self._set_action_state(entry, ratios.rho_n)
            t1 = time.perf_counter()
            prefix = self.model.prefill(images, img_masks, tokens, masks, features=features)
            t2 = time.perf_counter()
            actions = self.model.denoise(prefix, noise)
            t3 = time.perf_counter()
        finally:
            live = self.wrappers["vlm"][: live_vlm_layers(cfg)]
            rows = [w.rows_recomputed if w.state is not None else None for w in live]
            neurons = [dict(w.neurons_used) for w in self.wrappers["expert"]]
            for w in (*self.wrappers["vlm"], *self.wrappers["expert"]):
                w.state = None
            for w in self.wrappers["expert"]:
                w.neurons_used.clear()
                w._anchor.clear()
        S = prefix.pad_mask.shape[1]
        rows = [r if r is not None else S for r in rows]
        if not any(neurons):
            neurons = [{s: cfg.expert.mlp_dim for s in range(cfg.num_steps)} for _ in self.wrappers["expert"]]
        stats = CallStats(rows, cfg.num_visual_tokens, neurons, 1e3 * (t2 - t1), 1e3 * (t3 - t2), gather_ms,
                          1e3 * (t3 - t0))
        return actions, stats

    def _set_action_state(self, entry: ReferenceEntry, rho_n: float) -> None:
        groups = groups_for(self.model.cfg.num_steps, self.num_groups)
        k = top_count(rho_n, self.model.cfg.expert.mlp_dim)
        for li, w in enumerate(self.wrappers["expert"]):
            w.state = {s: (g, entry._gathered[(li, g, k)]) for g, steps in enumerate(groups) for s in steps}
            w.anchors = {steps[0] for steps in groups}


# ----------------------------------------------------------------------------- calibration


@torch.no_grad()
def calibrate(model: Pi05, ratios: Ratios, timer=median_ms, seed: int = 0) -> Calibration:
    """Time one VLM FFN (prefill shape: P visual + L text rows) and one expert FFN over a step group
    (its dense anchor, then the masked steps; C action rows), dense and through the cache wrappers at
    `ratios`, on synthetic rows of the model's dtype. The layers of a tower share shapes, so one of each
    decides. `timer(fn) → ms` (tests inject one)."""
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    dt = _inner(model.vlm_layers[0].ffn).gate_proj.weight.dtype
    P, S, C = cfg.num_visual_tokens, cfg.prefix_len, cfg.chunk_size
    rand = lambda *shape: torch.randn(*shape, generator=g).to(dt)  # noqa: E731
    vlm = ContextCacheFFN(_inner(model.vlm_layers[0].ffn), P)
    x = rand(1, S, cfg.vlm.width)
    vlm.state = (rand(P, cfg.vlm.width), rand(P, cfg.vlm.width), top_count(ratios.rho_p, P))
    context = PhaseCheck(timer(lambda: vlm(x)), timer(lambda: vlm.inner(x)))
    inner = _inner(model.expert_layers[0].ffn)
    flow = FlowState(num_steps=cfg.num_steps)
    expert = ActionCacheFFN(inner, flow)
    k = top_count(ratios.rho_n, cfg.expert.mlp_dim)
    w = GatheredWeights.gather(inner, torch.randperm(cfg.expert.mlp_dim, generator=g)[:k].sort().values)
    group = groups_for(cfg.num_steps)[0]  # its dense anchor (which also sets up the masked steps) and the rest
    expert.state, expert.anchors = {s: (0, w) for s in group}, {group[0]}
    xa = rand(1, C, cfg.expert.width)

    def steps(ffn):
        def run():
            out = []
            for s in group:
                flow.step = s
                out.append(ffn(xa))
            return torch.stack(out)
        return run

    action = PhaseCheck(timer(steps(expert)), timer(steps(inner)))
    return Calibration(ratios, context, action)
