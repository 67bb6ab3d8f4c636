"""The methods the sweep and the evaluation compare, as policies over one shared model.

* `vanilla` — the dense model.
* `dp_cache` — DP-Cache: only the listed denoise steps are computed ({0,1,2,6,8,9} by default);
  each other step reuses the latest computed velocity.
* `nirvana` — NIRVANA: dense prefill, then resume from the reference's flow state after its first 5
  denoise steps (4 for X-VLA, paper §6.1; computed offline, with the same noise) and run the rest;
  the reference chosen by rMuscle's retrieval (candidate episodes, joint rerank, fallback).
* `rmuscle_fast|default|slow` — the deploy runtime (`CachedPolicy`) at each preset.
* `rmuscle_no_repo` — rMuscle without the cache repository: the reference of each call is the
  previous call of the same episode (its prefill states and its own masks); the first call is dense.
* `rmuscle_context_only|action_only` (ablations, not in `METHODS`) — Default with only one cache on hits;
  `rmuscle_fallback_0.8` — Default at the paper's fallback threshold, 0.8, not the pack's calibrated one;
  `rmuscle_default_skip` — Default combined with step skipping: on hits, the 4 steps (of 10, as many as
  DP-Cache skips) where the reference's prediction moved least reuse the previous prediction (X-VLA).

Every method runs on either model family through its runner (runtime/family.py). All return
`{"actions", "policy_timing", ...}` from `infer(obs, episode_start)`. Work a real
deployment would have done offline or between calls (NIRVANA's reference trajectories, no-repo's
masks of the previous call) is kept out of `infer_ms`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from runtime.arrays import to_numpy
from runtime.deploy import CachedPolicy, DeployConfig, PackIndex, Session, choose_entry
from runtime.family import runner_for
from runtime.flow import ReuseSteps
from runtime.policy import Bundle, DensePolicy, PolicyBase, padded_history
from runtime.ratios import PRESETS, Ratios

METHODS = ("vanilla", "dp_cache", "nirvana", "rmuscle_fast", "rmuscle_default", "rmuscle_slow", "rmuscle_no_repo")
# Ablations of Default: the same deploy runtime with one of the two caches switched off on hits.
# `rmuscle_fallback_0.8`: Default at the paper's fixed fallback threshold instead of each pack's calibrated one.
# `rmuscle_default_skip`: Default with step skipping on hits (DeployConfig.skip_steps).
ABLATIONS = {"rmuscle_context_only": {"use_action": False}, "rmuscle_action_only": {"use_context": False},
             "rmuscle_fallback_0.8": {"fallback_cosine": 0.8}, "rmuscle_default_skip": {"skip_steps": 4}}
PACK_FREE = ("vanilla", "dp_cache", "rmuscle_no_repo")  # the methods `make_policy` builds without a pack
DP_CACHE_STEPS = frozenset({0, 1, 2, 6, 8, 9})


class _Base(PolicyBase):
    def __init__(self, bundle: Bundle, seed: int = 0):
        self.bundle, self.seed = bundle, seed
        self.runner = runner_for(bundle)  # the model family's calls (runtime/family.py)
        self.reset()

    def reset(self) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)

    def _begin(self, obs, episode_start: bool):
        """Per-call prologue: new episode → reseed; → (start time, the call's front, flow noise)."""
        if episode_start:
            self.reset()
        t0 = time.perf_counter()
        return t0, self.runner.front(obs), self.runner.noise(self._gen)

    def _reply(self, obs, actions, t0: float, **extra) -> dict:
        return {"actions": self.runner.finish(actions, obs)[0],
                "policy_timing": {"infer_ms": 1e3 * (time.perf_counter() - t0), **extra}}


class DPCacheSteps(ReuseSteps):
    """DP-Cache as a sampler hook: only `steps` are computed; every other step reuses the latest
    computed velocity (the first step is always computed)."""

    def __init__(self, steps=DP_CACHE_STEPS):
        super().__init__()
        self.steps = frozenset(steps)

    def reuses(self, step: int) -> bool:
        return step not in self.steps


class NirvanaPolicy(_Base):
    """NIRVANA: dense prefill (π0.5; Florence-2 for X-VLA), then resume from the chosen reference's flow
    state after its first `skip` steps (its own flow with this call's noise, an offline cache) and run
    the rest; `skip` defaults to the paper's prefix for the family (5 for π0.5, 4 for X-VLA). The
    reference is chosen as rMuscle chooses it (`choose_entry`: candidate episodes, joint rerank,
    fallback below the pack's threshold); its states need no reconstruction, so every entry is ready."""

    name = "nirvana"

    def __init__(self, bundle: Bundle, pack, skip: int | None = None, top_t: int = 4, seed: int = 0):
        self.index, self.top_t = PackIndex(pack), top_t
        self._ready = set(range(pack.num_entries))
        self._ref_states: dict[tuple[int, bytes], torch.Tensor] = {}
        super().__init__(bundle, seed)
        self.skip = self.runner.nirvana_prefix if skip is None else skip

    def reset(self) -> None:
        super().reset()
        self.session = Session()

    def _reference_state(self, i: int, noise: torch.Tensor) -> torch.Tensor:
        """The reference's flow state after `skip` steps with this noise (an offline cache)."""
        key = (i, to_numpy(noise).tobytes()[:64])
        if key not in self._ref_states:
            self._ref_states[key] = self.runner.flow_state(self.index.pack, i, noise, self.skip)
        return self._ref_states[key]

    def infer(self, obs, episode_start: bool = False) -> dict:
        ix = self.index
        t0, front, noise = self._begin(obs, episode_start)
        s = self.session
        s.states = (s.states + [obs.state])[-ix.history_len:]
        use = None
        if s.fallback is None:
            choice = choose_entry(s, ix, self._ready, front.key, padded_history(s.states, ix.history_len), self.top_t,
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
        actions, prefill_ms, denoise_ms = self.runner.resume(front, x_ref, noise, self.skip)
        reply = self._reply(obs, actions, t0, vit_ms=front.front_ms, prefill_ms=prefill_ms, denoise_ms=denoise_ms)
        reply["rmuscle"] = {"hit": use is not None, "reference": use.index if use is not None else None,
                            "fallback": s.fallback}
        return reply


class NoRepoPolicy(_Base):
    """rMuscle's caches with the previous call of the episode as the reference."""

    name = "rmuscle_no_repo"

    def __init__(self, bundle: Bundle, ratios: Ratios = PRESETS["default"], seed: int = 0):
        self.ratios = ratios
        super().__init__(bundle, seed)

    def reset(self) -> None:
        super().reset()
        self._entry = None

    def infer(self, obs, episode_start: bool = False) -> dict:
        t0, front, noise = self._begin(obs, episode_start)
        actions, stats = self.runner.run(front, self._entry, self.ratios, noise)
        reply = self._reply(obs, actions, t0, vit_ms=front.front_ms, prefill_ms=stats.prefill_ms, denoise_ms=stats.denoise_ms)
        reply["rmuscle"] = {"hit": self._entry is not None, "rows_recomputed": stats.rows_recomputed}
        # Between calls (not timed): this call becomes the next call's reference.
        self._entry = self.runner.entry_from_call(front, noise, self.ratios.rho_n)
        self.runner.prepare(self._entry, self.ratios.rho_n)
        return reply


def default_methods(family) -> tuple[str, ...]:
    """The evaluation's methods unless named: METHODS and every ablation `family` (runtime.family.Family) runs."""
    return METHODS + tuple(m for m, o in ABLATIONS.items() if family.skips_steps or not o.get("skip_steps"))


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
