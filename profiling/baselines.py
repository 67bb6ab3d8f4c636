"""The methods the sweep and the evaluation compare, as policies over one shared model.

* `vanilla` — the dense model.
* `dp_cache` — DP-Cache: only the listed denoise steps are computed ({0,1,2,6,8,9} by default);
  each other step reuses the latest computed velocity.
* `nirvana` — NIRVANA: dense prefill, then resume from the reference's flow state after its first 5
  denoise steps (computed offline, with the same noise) and run the last 5; the reference chosen by
  rMuscle's retrieval (candidate episodes, joint rerank, fallback).
* `rmuscle_fast|default|slow` — the deploy runtime (`CachedPolicy`) at each preset.
* `rmuscle_no_repo` — rMuscle without the cache repository: the reference of each call is the
  previous call of the same episode (its prefill states and its own masks); the first call is dense.
* `rmuscle_context_only|action_only` (ablations, not in `METHODS`) — Default with only one cache on hits;
  `rmuscle_fallback_0.8` — Default at the paper's fallback threshold, 0.8, not the pack's calibrated one.

All return `{"actions", "policy_timing", ...}` from `infer(obs, episode_start)`. Work a real
deployment would have done offline or between calls (NIRVANA's reference trajectories, no-repo's
masks of the previous call) is kept out of `infer_ms`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from runtime.caches import (CachedPi05, build_masks, compact_args, compact_from_features, expert_contributions,
                            reconstruct_entry)
from runtime.deploy import CachedPolicy, DeployConfig, PackIndex, Session, choose_entry
from runtime.policy import Bundle, DensePolicy, PolicyBase, finish_actions, padded_history, prepare_inputs
from runtime.ratios import PRESETS, Ratios, groups_for
from runtime.retrieval import query_features

METHODS = ("vanilla", "dp_cache", "nirvana", "rmuscle_fast", "rmuscle_default", "rmuscle_slow", "rmuscle_no_repo")
# Ablations of Default: the same deploy runtime with one of the two caches switched off on hits.
# `rmuscle_fallback_0.8`: Default at the paper's fixed fallback threshold instead of each pack's calibrated one.
ABLATIONS = {"rmuscle_context_only": {"use_action": False}, "rmuscle_action_only": {"use_context": False},
             "rmuscle_fallback_0.8": {"fallback_cosine": 0.8}}
PACK_FREE = ("vanilla", "dp_cache", "rmuscle_no_repo")  # the methods `make_policy` builds without a pack
DP_CACHE_STEPS = frozenset({0, 1, 2, 6, 8, 9})


class _Base(PolicyBase):
    def __init__(self, bundle: Bundle, seed: int = 0):
        self.bundle, self.seed = bundle, seed
        self.reset()

    def reset(self) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)

    def _noise(self) -> torch.Tensor:
        cfg = self.bundle.cfg
        return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=self._gen)

    def _begin(self, obs, episode_start: bool):
        """Per-call prologue: new episode → reseed; → (start time, model inputs, flow noise)."""
        if episode_start:
            self.reset()
        t0 = time.perf_counter()
        return t0, prepare_inputs(self.bundle, [obs]), self._noise()

    def _reply(self, actions, t0: float, **extra) -> dict:
        return {"actions": finish_actions(self.bundle, actions)[0],
                "policy_timing": {"infer_ms": 1e3 * (time.perf_counter() - t0), **extra}}


class DPCacheSteps:
    """DP-Cache as a sampler hook: only `steps` are computed; every other step reuses the latest
    computed velocity (the first step is always computed)."""

    def __init__(self, steps=DP_CACHE_STEPS):
        self.steps = frozenset(steps)
        self._last: torch.Tensor | None = None

    def __call__(self, step: int, x_t: torch.Tensor, velocity) -> torch.Tensor:
        if step == 0 or self._last is None or step in self.steps:
            self._last = velocity()
        return self._last


class _Trajectory:
    """A sampler hook that keeps x before each step (NIRVANA's offline reference states)."""

    def __init__(self):
        self.x: list[torch.Tensor] = []

    def __call__(self, step: int, x_t: torch.Tensor, velocity) -> torch.Tensor:
        self.x.append(x_t)
        return velocity()


class NirvanaPolicy(_Base):
    """NIRVANA: dense prefill, then resume from the chosen reference's flow state after its first
    `skip` steps (its own flow with this call's noise, an offline cache) and run the rest. The reference
    is chosen as rMuscle chooses it (`choose_entry`: candidate episodes, joint rerank, fallback below
    the pack's threshold); its states need no reconstruction, so every entry is ready."""

    name = "nirvana"

    def __init__(self, bundle: Bundle, pack, skip: int = 5, top_t: int = 4, seed: int = 0):
        self.index, self.skip, self.top_t = PackIndex(pack), skip, top_t
        self._ready = set(range(pack.num_entries))
        self._ref_states: dict[tuple[int, bytes], torch.Tensor] = {}
        super().__init__(bundle, seed)

    def reset(self) -> None:
        super().reset()
        self.session = Session()

    def _reference_state(self, i: int, noise: torch.Tensor) -> torch.Tensor:
        """x after `skip` steps of the reference's own flow with this noise (an offline cache)."""
        key = (i, noise.numpy().tobytes()[:64])
        if key not in self._ref_states:
            model, traj = self.bundle.model, _Trajectory()
            args, feats = compact_args(self.index.pack.compact_inputs(i))
            with torch.inference_mode():
                model.denoise(model.prefill(*args, features=feats), noise, step_hook=traj)
            self._ref_states[key] = traj.x[self.skip]
        return self._ref_states[key]

    def infer(self, obs, episode_start: bool = False) -> dict:
        cfg, model, s, ix = self.bundle.cfg, self.bundle.model, None, self.index
        t0, inputs, noise = self._begin(obs, episode_start)
        s = self.session
        s.states = (s.states + [obs.state])[-ix.history_len:]
        tv = time.perf_counter()
        with torch.inference_mode():
            feats = [model.vision.features(img, cfg.feature_layer) for img in inputs.images]
        vit_ms = 1e3 * (time.perf_counter() - tv)
        use = None
        if s.fallback is None:
            query = query_features(feats)
            choice = choose_entry(s, ix, self._ready, query, padded_history(s.states, ix.history_len), self.top_t,
                                  ix.fallback_cosine)
            s.candidates = choice.candidates
            s.fallback = choice.reason if choice.dissimilar else None
            use = choice.use
        s.calls += 1
        x_ref = None
        if use is not None:
            t_off = time.perf_counter()
            x_ref = self._reference_state(use.index, noise)  # offline work in a deployment: not timed
            t0 += time.perf_counter() - t_off
        with torch.inference_mode():
            t1 = time.perf_counter()
            prefix = model.prefill(None, inputs.img_masks, inputs.tokens, inputs.masks, features=feats)
            t2 = time.perf_counter()
            actions = (model.denoise(prefix, x_ref.clone(), start_step=self.skip) if x_ref is not None
                       else model.denoise(prefix, noise))
        reply = self._reply(actions, t0, vit_ms=vit_ms, prefill_ms=1e3 * (t2 - t1), denoise_ms=1e3 * (time.perf_counter() - t2))
        reply["rmuscle"] = {"hit": use is not None, "reference": use.index if use is not None else None,
                            "fallback": s.fallback}
        return reply


class NoRepoPolicy(_Base):
    """rMuscle's caches with the previous call of the episode as the reference."""

    name = "rmuscle_no_repo"

    def __init__(self, bundle: Bundle, ratios: Ratios = PRESETS["default"], seed: int = 0):
        self.ratios = ratios
        self.cached = CachedPi05(bundle.model)
        super().__init__(bundle, seed)

    def reset(self) -> None:
        super().reset()
        self._entry = None

    def infer(self, obs, episode_start: bool = False) -> dict:
        cfg, model = self.bundle.cfg, self.bundle.model
        t0, inputs, noise = self._begin(obs, episode_start)
        t1 = time.perf_counter()
        with torch.inference_mode():
            feats = [model.vision.features(img, cfg.feature_layer) for img in inputs.images]
        vit_ms = 1e3 * (time.perf_counter() - t1)
        actions, stats = self.cached.run(inputs.as_args(), self._entry, self.ratios, noise, features=feats)
        reply = self._reply(actions, t0, vit_ms=vit_ms, prefill_ms=stats.prefill_ms, denoise_ms=stats.denoise_ms)
        reply["rmuscle"] = {"hit": self._entry is not None, "rows_recomputed": stats.rows_recomputed}
        # Between calls (not timed): this call becomes the next call's reference.
        with torch.inference_mode():
            compact = compact_from_features(torch.cat([f for f in feats], 1), inputs.img_masks, inputs.tokens,
                                            inputs.masks, cfg.num_cameras)
            prefix = model.prefill(None, inputs.img_masks, inputs.tokens, inputs.masks, features=feats)
            masks = build_masks(expert_contributions(model, prefix, noise), self.ratios.rho_n, groups_for(cfg.num_steps))
            self._entry = reconstruct_entry(model, compact, masks, self.ratios.rho_n)
            self.cached.prepare(self._entry, self.ratios.rho_n)
        return reply


def make_policy(method: str, bundle: Bundle, pack=None, seed: int = 0, dp_steps=DP_CACHE_STEPS,
                deploy_overrides: dict | None = None):
    if method == "vanilla":
        return DensePolicy(bundle, seed)
    if method == "dp_cache":
        return DensePolicy(bundle, seed, step_hook=DPCacheSteps(dp_steps), name="dp_cache")
    if method == "nirvana":
        return NirvanaPolicy(bundle, pack, seed=seed)
    if method == "rmuscle_no_repo":
        return NoRepoPolicy(bundle, seed=seed)
    if method in ABLATIONS:
        return make_policy("rmuscle_default", bundle, pack, seed, dp_steps, {**ABLATIONS[method], **(deploy_overrides or {})})
    if method.startswith("rmuscle_"):
        preset = method.removeprefix("rmuscle_")
        policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS[preset], **(deploy_overrides or {})), seed=seed)
        policy.warm()
        return policy
    raise ValueError(f"unknown method {method!r}; choose from {METHODS + tuple(ABLATIONS)}")


@dataclass(frozen=True)
class PolicyFactory:
    """`make_policy` from paths: `factory(task)` → the method's policy over the checkpoint and that
    task's pack. It pickles, so a worker process can make its own (parallel DAgger collection)."""

    method: str
    checkpoint: str
    packs: tuple[tuple[str, str], ...] = ()  # (task, pack path)
    seed: int = 0

    def __call__(self, task: str):
        from runtime.pack import open_pack
        from runtime.policy import load_bundle

        pack = dict(self.packs).get(task)
        return make_policy(self.method, load_bundle(self.checkpoint), open_pack(pack) if pack else None, seed=self.seed)
