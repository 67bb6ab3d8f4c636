"""Coverage measurements behind the ratio choice (paper §3.2–3.3).

Pure functions on arrays (tested on planted structure) plus `collect`, which runs the model on
recorded policy calls and pairs each with a same-task reference from another episode.

* Visual-token coverage: the share of the total squared FFN-output change between current and
  reference captured by the top-ρp visual rows ranked by input drift, against the optimal
  ranking (by the output change itself) and random selection (expected share ρ-count/P).
* Neuron coverage: the share of the total contribution score captured by the top-ρn neurons,
  per (step, layer).
* Overlap: |A ∩ B| / K of two calls' top-K neuron sets at the same (step, layer).
* Group masks: how much of the current call's top-K set at each step a reference's
  step-specific mask, one mask shared by all steps, or two group-shared masks contain.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from runtime.arrays import to_numpy
from runtime.ratios import groups_for, top_count

FRACTIONS = [round(f, 2) for f in np.arange(0.05, 1.0001, 0.05)]


def token_coverage(drift: np.ndarray, out_change: np.ndarray, fractions=FRACTIONS) -> dict[str, np.ndarray]:
    """drift [P], out_change [P] (squared L2 per row) → coverage curves over `fractions`."""
    P = len(drift)
    total = float(out_change.sum())
    by_input = out_change[np.argsort(-drift, kind="stable")]
    by_output = np.sort(out_change)[::-1]
    ks = [top_count(f, P) for f in fractions]
    if total <= 0:
        ones = np.ones(len(ks))
        return {"input_ranked": ones, "optimal": ones, "random": np.array([k / P for k in ks])}
    # A running float32 sum can end an ulp above the total: a share is at most 1 (profile.json's schema says so).
    cum_in, cum_opt = (np.minimum(np.cumsum(v) / total, 1.0) for v in (by_input, by_output))
    return {"input_ranked": np.array([cum_in[k - 1] for k in ks]), "optimal": np.array([cum_opt[k - 1] for k in ks]),
            "random": np.array([k / P for k in ks])}


def neuron_coverage(c: np.ndarray, fractions=FRACTIONS) -> np.ndarray:
    """c [..., F] contribution scores → coverage of the top fraction, [..., len(fractions)]."""
    F = c.shape[-1]
    s = np.sort(c, axis=-1)[..., ::-1]
    cum = np.minimum(np.cumsum(s, axis=-1) / np.maximum(s.sum(-1, keepdims=True), 1e-30), 1.0)  # as above
    return np.stack([cum[..., top_count(f, F) - 1] for f in fractions], axis=-1)


def top_set(c: np.ndarray, k: int) -> np.ndarray:
    return np.argpartition(-c, k - 1)[:k]


def overlap(c_a: np.ndarray, c_b: np.ndarray, k: int) -> float:
    """Share of a's top-k neurons that are also in b's top-k (one step and layer)."""
    return len(np.intersect1d(top_set(c_a, k), top_set(c_b, k))) / k


def group_mask(c: np.ndarray, k: int) -> np.ndarray:
    """The runtime's mask construction (union of per-step top-k, ranked by summed score) on numpy."""
    import torch

    from runtime.caches import group_mask as build

    return to_numpy(build(torch.from_numpy(np.ascontiguousarray(c)), k))


def group_mask_coverage(c_ref: np.ndarray, c_cur: np.ndarray, k: int, num_groups: int = 2) -> dict[str, np.ndarray]:
    """c_ref, c_cur [T, F] (one layer) → per step, the share of the current top-k each mask holds."""
    T = c_ref.shape[0]
    one = group_mask(c_ref, k)
    groups = groups_for(T, num_groups)
    per_group = {s: group_mask(c_ref[steps], k) for steps in groups for s in steps}
    out = {"step_specific": [], "one_shared": [], "two_groups": []}
    for t in range(T):
        cur = top_set(c_cur[t], k)
        for name, mask in (("step_specific", top_set(c_ref[t], k)), ("one_shared", one), ("two_groups", per_group[t])):
            out[name].append(len(np.intersect1d(mask, cur)) / k)
    return {k_: np.array(v) for k_, v in out.items()}


def mask_coverage(c: np.ndarray, masks, groups: list[list[int]], k: int) -> float:
    """The share of a call's contribution that a reference's group masks hold, where they are used.

    c [T, layers, F] the current call's contributions; masks[layer][group] ranked indices, of which
    the first k serve; only each group's non-anchor steps count (the anchor runs dense)."""
    held = total = 0.0
    for layer, per_group in enumerate(masks):
        for steps, ranked in zip(groups, per_group):
            idx = np.asarray(ranked[:k], dtype=np.int64)
            for t in steps[1:]:
                held += float(c[t, layer, idx].sum())
                total += float(c[t, layer].sum())
    return min(held / total, 1.0) if total > 0 else 1.0


def smallest_meeting(fractions, curve, target: float) -> float:
    for f, v in zip(fractions, curve):
        if v >= target - 1e-12:
            return float(f)
    return 1.0


def value_at(fractions, curve, f: float) -> float:
    return float(np.interp(f, fractions, curve))


# ----------------------------------------------------------------------------- model runs
@dataclass
class CallActivations:
    index: int  # into Calls.calls
    episode: int
    task: str
    feature: np.ndarray  # flattened ViT features at the retrieval layer
    x: list[np.ndarray]  # per live VLM layer [P, D] (fp16)
    y: list[np.ndarray]  # per live VLM layer [P, D] (fp16)
    c: np.ndarray  # contributions [T, expert layers, F]


@dataclass
class Collected:
    calls: list[CallActivations]
    pairs: list[tuple[int, int]] = field(default_factory=list)  # (current, reference) positions in `calls`


def collect(calls, bundle, max_calls: int = 200, seed: int = 0, on_call=None) -> list[CallActivations]:
    """Up to `max_calls` calls spread over the dataset, each run densely with its FFNs captured (the family's
    runner says what a "layer" is: π0.5's live VLM layers; X-VLA's (block, step) pairs, block-major, since its
    context rows pass every block at every step)."""
    import torch

    from runtime.family import runner_for
    from runtime.observation import Observation

    runner = runner_for(bundle)
    picks = np.unique(np.linspace(0, len(calls.calls) - 1, min(max_calls, len(calls.calls))).astype(int))
    out = []
    for j, i in enumerate(picks):
        c = calls.calls[i]
        cap = runner.capture(Observation(c.images, c.state, c.task), runner.noise(torch.Generator().manual_seed(seed + int(i))))
        out.append(CallActivations(int(i), c.episode, c.task, cap.key, [to_numpy(v, np.float16) for v in cap.x],
                                   [to_numpy(v, np.float16) for v in cap.y], to_numpy(cap.contributions)))
        if on_call:
            on_call(j + 1, len(picks))
    return out


def pair_with_references(acts: list[CallActivations], histories: np.ndarray, top_t: int = 4,
                         layout=None) -> list[tuple[int, int]]:
    """Each call with its retrieved same-task reference from another episode (cosine + joint rerank)."""
    from runtime.retrieval import normalise_rows, retrieve

    keys = normalise_rows(np.stack([a.feature for a in acts]))
    episodes = np.array([a.episode for a in acts])
    tasks = np.array([a.task for a in acts])
    pairs = []
    for i, a in enumerate(acts):
        allowed = (episodes != a.episode) & (tasks == a.task)
        m = retrieve(a.feature, histories[i], keys, histories, top_t, allowed, layout)
        if m is not None:
            pairs.append((i, m.index))
    return pairs


def token_curves(acts: list[CallActivations], pairs: list[tuple[int, int]], fractions=FRACTIONS) -> dict:
    from runtime.caches import drift as drift_torch
    import torch

    layers = len(acts[0].x)
    per_layer = {l: {"input_ranked": [], "optimal": [], "random": []} for l in range(layers)}
    for cur, ref in pairs:
        for l in range(layers):
            x, xr = acts[cur].x[l].astype(np.float32), acts[ref].x[l].astype(np.float32)
            y, yr = acts[cur].y[l].astype(np.float32), acts[ref].y[l].astype(np.float32)
            d = to_numpy(drift_torch(torch.from_numpy(x), torch.from_numpy(xr)))
            curves = token_coverage(d, ((y - yr) ** 2).sum(-1), fractions)
            for k, v in curves.items():
                per_layer[l][k].append(v)
    per_layer = {l: {k: np.mean(v, axis=0) for k, v in d.items()} for l, d in per_layer.items()}
    mean = {k: np.mean([per_layer[l][k] for l in per_layer], axis=0) for k in ("input_ranked", "optimal", "random")}
    return {"mean": mean, "per_layer": per_layer}


def neuron_curves(acts: list[CallActivations], fractions=FRACTIONS) -> dict:
    cov = np.stack([neuron_coverage(a.c, fractions) for a in acts])  # [N, T, L, F]
    return {"mean": cov.mean(axis=(0, 1, 2)), "per_layer": {l: cov[:, :, l].mean(axis=(0, 1)) for l in range(cov.shape[2])}}


def overlaps(acts: list[CallActivations], pairs, rho_n: float, others: list[CallActivations] | None = None) -> dict:
    F = acts[0].c.shape[-1]
    k = top_count(rho_n, F)
    T, L = acts[0].c.shape[:2]

    def mean_overlap(a, b):
        return float(np.mean([overlap(a.c[t, l], b.c[t, l], k) for t in range(T) for l in range(L)]))

    same = [mean_overlap(acts[c], acts[r]) for c, r in pairs]
    diff = []
    if others:
        for a in acts:
            b = min(others, key=lambda o: abs(o.index - a.index))  # a call of the other task, similar progress
            diff.append(mean_overlap(a, b))
    return {"k": k, "same_task": float(np.mean(same)) if same else None,
            "same_task_range": [float(np.min(same)), float(np.max(same))] if same else None,
            "different_task": float(np.mean(diff)) if diff else None,
            "different_task_range": [float(np.min(diff)), float(np.max(diff))] if diff else None}


def group_curves(acts: list[CallActivations], pairs, rho_n: float) -> dict:
    F = acts[0].c.shape[-1]
    k = top_count(rho_n, F)
    L = acts[0].c.shape[1]
    rows = {"step_specific": [], "one_shared": [], "two_groups": []}
    for cur, ref in pairs:
        for l in range(L):
            for name, v in group_mask_coverage(acts[ref].c[:, l], acts[cur].c[:, l], k).items():
                rows[name].append(v)
    return {name: np.mean(v, axis=0) for name, v in rows.items()}
