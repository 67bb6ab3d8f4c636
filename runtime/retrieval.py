"""Reference retrieval (paper §4.2, §5): visual cosine on flattened intermediate ViT features,
top-T candidates, reranked by RMS joint-angle distance over the last L steps.

Joint distance: RMS over aligned history steps and each arm's joints (grippers excluded), the
larger over the active arms. Which columns are which arm's joints and grippers is an `ArmLayout`,
set when a pack is built (`build-pack --arms`) and stored in it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from runtime.arrays import to_numpy
from runtime.errors import BadInputError


@dataclass(frozen=True)
class ArmLayout:
    """Per arm, its joint and gripper state columns; `active`: the arms a task moves (a single-arm
    task on a two-arm robot compares only the working arm, as the paper does)."""

    arms: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]  # per arm: (joint columns, gripper columns)
    active: tuple[int, ...] | None = None  # None: every arm

    @classmethod
    def parse(cls, spec: str, state_dim: int) -> ArmLayout:
        """`"6+1,6+1"`: arms in column order, each `joints[+grippers]` (ALOHA: 2 × (6 joints + gripper))."""
        arms, col = [], 0
        for part in spec.replace(" ", "").split(","):
            m = re.fullmatch(r"(\d+)(?:\+(\d+))?", part)
            if not m or int(m.group(1)) < 1:
                raise BadInputError(f"--arms {spec!r}: each arm is JOINTS[+GRIPPERS], e.g. 6+1,6+1 (ALOHA) or 7+1 (Franka)")
            j, g = int(m.group(1)), int(m.group(2) or 0)
            arms.append((tuple(range(col, col + j)), tuple(range(col + j, col + j + g))))
            col += j + g
        if col != state_dim:
            raise BadInputError(f"--arms {spec!r} covers {col} state columns, the state has {state_dim}")
        return cls(tuple(arms))

    @classmethod
    def default_for(cls, state_dim: int) -> ArmLayout:
        """14 → ALOHA 2 × (6 + 1), 8 → Franka 7 + 1, 6 → SO-100/101 5 + 1, else one arm of all columns."""
        return cls.parse({14: "6+1,6+1", 8: "7+1", 6: "5+1"}.get(state_dim, str(state_dim)), state_dim)

    @property
    def spec(self) -> str:
        return ",".join(f"{len(j)}+{len(g)}" if g else f"{len(j)}" for j, g in self.arms)

    @property
    def grippers(self) -> list[int]:
        return [c for _, g in self.arms for c in g]

    def with_active(self, states: np.ndarray, idle_share: float = 0.05) -> ArmLayout:
        """Mark as idle the arms whose joints move less than `idle_share` of the busiest arm's
        range over `states` [N, D]."""
        states = np.asarray(states, dtype=np.float32)
        spans = [float(np.ptp(states[:, list(j)], axis=0).max()) if len(states) else 0.0 for j, _ in self.arms]
        top = max(spans, default=0.0)
        active = tuple(a for a, s in enumerate(spans) if top == 0.0 or s >= idle_share * top)
        return ArmLayout(self.arms, active)

    def to_dict(self) -> dict:
        return {"spec": self.spec, "arms": [{"joints": list(j), "grippers": list(g)} for j, g in self.arms],
                "active": list(self.active) if self.active is not None else None}

    @classmethod
    def from_dict(cls, d: dict) -> ArmLayout:
        arms = tuple((tuple(int(c) for c in a["joints"]), tuple(int(c) for c in a["grippers"])) for a in d["arms"])
        return cls(arms, tuple(int(a) for a in d["active"]) if d.get("active") is not None else None)


def unit_rows(x: np.ndarray, block: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """[N, ...] → (unit rows [N, F] float32, their norms [N]), a block of rows at a time so no full-size
    temporary is made. A row holding NaN or inf has a non-finite norm; for float16 rows (the pack's
    features) the converse holds too, since their squares cannot overflow a float32 sum."""
    import torch  # its cast and norm use every core (faster than numpy here: BENCHMARKS.md, pack)

    x = torch.from_numpy(np.ascontiguousarray(x).reshape(len(x), -1))
    out = torch.empty(x.shape, dtype=torch.float32)
    norms = torch.empty(len(x), dtype=torch.float32)
    for s in range(0, len(x), block):
        b = out[s:s + block]
        b.copy_(x[s:s + block])
        norms[s:s + block] = torch.linalg.vector_norm(b, dim=1)
        b.div_(norms[s:s + block, None].clamp_min(1e-12))
    return to_numpy(out), to_numpy(norms)


def query_features(feats) -> np.ndarray:
    """Per-camera retrieval features of one call (each [1, N, D], any precision) → the query row [P·D] in float32."""
    import torch

    return to_numpy(torch.cat([f.flatten(1) for f in feats], dim=1)[0])


def normalise_rows(x: np.ndarray) -> np.ndarray:
    """[N, F] → unit rows (float32), for cosine by dot product."""
    return unit_rows(x)[0]


def cosine_topk(query: np.ndarray, keys_unit: np.ndarray, k: int, allowed: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """query [F] vs unit keys [N, F] → (indices, cosines) of the k best, best first; with
    `allowed`, only those rows are read (the deploy window's ~20, not the whole pack).

    Row by row, on purpose: numpy's matrix-vector product wakes OpenBLAS's thread pool, whose
    threads then spin beside torch's through the call's prefill (a `bench` prefill measured 63 ms
    slower after a 40-key product; the same rows as dot products cost it 11 ms)."""
    q = np.asarray(query, dtype=np.float32).ravel()
    q = q / max(float(np.linalg.norm(q)), 1e-12)
    cos = np.full(len(keys_unit), -np.inf, dtype=np.float32)  # [N]
    for i in np.flatnonzero(allowed) if allowed is not None else range(len(keys_unit)):
        cos[i] = keys_unit[i] @ q
    k = min(k, int(np.isfinite(cos).sum()))
    if k <= 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
    idx = np.argpartition(-cos, k - 1)[:k]
    idx = idx[np.argsort(-cos[idx], kind="stable")]
    return idx, cos[idx]


PAPER_FALLBACK_COSINE = 0.8


def best_other_episode_cosine(keys_unit: np.ndarray, episode: np.ndarray, queries: np.ndarray,
                              allowed: np.ndarray | None = None) -> np.ndarray:
    """For each query entry, its best cosine against the entries of *other* episodes (those in
    `allowed`, if given): what a new episode of the same scenes would score. → [Q]; -inf where
    no other episode has an allowed entry."""
    cos = keys_unit[queries] @ keys_unit.T  # [Q, N]
    cos[episode[queries][:, None] == episode[None, :]] = -np.inf
    if allowed is not None:
        cos[:, ~allowed] = -np.inf
    return cos.max(axis=1)


def calibrate_fallback_cosine(features: np.ndarray, episode: np.ndarray, initial: np.ndarray, quantile: float = 0.05,
                              ceiling: float = PAPER_FALLBACK_COSINE, max_queries: int = 256) -> dict:
    """The cosine below which a scene counts as unlike every reference, calibrated on the pack itself.

    The paper's 0.8 is a property of π0.5's SigLIP features; another model's features spread
    differently (a small trained ViT separates object positions sharply, so two episodes of the same
    task can score 0.6). What a new episode of the same scenes scores is what each recorded entry
    scores against the *other* episodes: a first call against their first calls (deploy's first
    retrieval), a later call against all their entries. The threshold is a low quantile of both,
    capped at 0.8, so in-distribution scenes use the pack and outliers still run dense.
    features [N, ...], episode [N], initial [N] bool → {"fallback_cosine", "quantile", medians, "queries"}.
    """
    keys = normalise_rows(features)
    episode, initial = np.asarray(episode), np.asarray(initial, bool)
    out = {"fallback_cosine": ceiling, "quantile": quantile, "first_call_median": None, "later_call_median": None,
           "queries": 0}
    if len(np.unique(episode)) < 2:
        return out
    queries = np.linspace(0, len(keys) - 1, min(max_queries, len(keys))).round().astype(int)
    queries = np.union1d(queries, np.flatnonzero(initial))
    later = best_other_episode_cosine(keys, episode, queries)
    first = best_other_episode_cosine(keys, episode, np.flatnonzero(initial), allowed=initial)
    first = first[np.isfinite(first)]
    pool = [np.quantile(later, quantile)] + ([np.quantile(first, quantile)] if len(first) else [])
    out.update(fallback_cosine=float(min(ceiling, *pool)), later_call_median=float(np.median(later)),
               first_call_median=float(np.median(first)) if len(first) else None, queries=int(len(queries)))
    return out


def joint_distance(query: np.ndarray, candidates: np.ndarray, layout: ArmLayout | None = None) -> np.ndarray:
    """query [L, D], candidates [T, L, D] → [T] RMS joint distance (max over the active arms)."""
    q = np.asarray(query, dtype=np.float32)
    c = np.asarray(candidates, dtype=np.float32)
    layout = layout or ArmLayout.default_for(q.shape[-1])
    arms = layout.active if layout.active is not None else range(len(layout.arms))
    per_arm = []
    for a in arms:
        cols = list(layout.arms[a][0])
        diff = c[:, :, cols] - q[None, :, cols]
        per_arm.append(np.sqrt(np.mean(diff**2, axis=(1, 2))))
    return np.max(np.stack(per_arm), axis=0)


@dataclass
class Match:
    index: int  # entry index in the pack
    cosine: float
    joint_distance: float
    candidates: np.ndarray  # the top-T entries considered


def retrieve(query_feature: np.ndarray, query_history: np.ndarray, keys_unit: np.ndarray, histories: np.ndarray,
             top_t: int = 4, allowed: np.ndarray | None = None, layout: ArmLayout | None = None) -> Match | None:
    """Top-T by cosine, then the smallest joint distance among them; None when nothing is allowed."""
    idx, cos = cosine_topk(query_feature, keys_unit, top_t, allowed)
    return rerank(idx, cos, query_history, histories, layout)


def rerank(idx: np.ndarray, cos: np.ndarray, query_history: np.ndarray, histories: np.ndarray,
           layout: ArmLayout | None = None) -> Match | None:
    """Among candidates (indices and cosines, best first) the one with the smallest joint distance."""
    if len(idx) == 0:
        return None
    dist = joint_distance(query_history, histories[idx], layout)
    best = int(np.argmin(dist))
    return Match(int(idx[best]), float(cos[best]), float(dist[best]), idx)
