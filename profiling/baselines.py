"""The methods the sweep and the evaluation compare, as policies over one shared model.

* `vanilla` — the dense model.
* `dp_cache` — DP-Cache: only the listed denoise steps are computed ({0,1,2,6,8,9} by default);
  each other step reuses the latest computed velocity.
* `nirvana` — NIRVANA: dense prefill, then resume from the retrieved reference's flow state after
  its first 5 denoise steps (computed offline, with the same noise) and run the last 5.
* `rmuscle_fast|default|slow` — the deploy runtime (`CachedPolicy`) at each preset.
* `rmuscle_no_repo` — rMuscle without the cache repository: the reference of each call is the
  previous call of the same episode (its prefill states and its own masks); the first call is dense.
* `rmuscle_context_only|action_only` (ablations, not in `METHODS`) — Default with only one cache on hits.

All return `{"actions", "policy_timing", ...}` from `infer(obs, episode_start)`. Work a real
deployment would have done offline or between calls (NIRVANA's reference trajectories, no-repo's
masks of the previous call) is kept out of `infer_ms`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from runtime.caches import CachedPi05, build_masks, compact_from_features, expert_contributions, reconstruct_entry
from runtime.deploy import CachedPolicy, DeployConfig, PackIndex
from runtime.policy import Bundle, finish_actions, prepare_inputs
from runtime.ratios import PRESETS, Ratios, groups_for
from runtime.retrieval import retrieve

METHODS = ("vanilla", "dp_cache", "nirvana", "rmuscle_fast", "rmuscle_default", "rmuscle_slow", "rmuscle_no_repo")
# Ablations of Default: the same deploy runtime with one of the two caches switched off on hits.
ABLATIONS = {"rmuscle_context_only": {"use_action": False}, "rmuscle_action_only": {"use_context": False}}
PACK_FREE = ("vanilla", "dp_cache", "rmuscle_no_repo")  # the methods `make_policy` builds without a pack
DP_CACHE_STEPS = frozenset({0, 1, 2, 6, 8, 9})


class _Base:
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


class StepReusePolicy(_Base):
    """DP-Cache (and vanilla, with every step computed)."""

    def __init__(self, bundle: Bundle, compute_steps=None, seed: int = 0, name: str = "dp_cache"):
        self.compute_steps = set(compute_steps) if compute_steps is not None else None
        self.name = name
        super().__init__(bundle, seed)

    def infer(self, obs, episode_start: bool = False) -> dict:
        t0, inputs, noise = self._begin(obs, episode_start)
        with torch.inference_mode():
            t1 = time.perf_counter()
            prefix = self.bundle.model.prefill(*inputs.as_args())
            t2 = time.perf_counter()
            actions = self.bundle.model.denoise(prefix, noise, compute_steps=self.compute_steps)
        return self._reply(actions, t0, prefill_ms=1e3 * (t2 - t1), denoise_ms=1e3 * (time.perf_counter() - t2))


class NirvanaPolicy(_Base):
    name = "nirvana"

    def __init__(self, bundle: Bundle, pack, skip: int = 5, top_t: int = 4, seed: int = 0):
        self.index, self.skip, self.top_t = PackIndex(pack), skip, top_t
        self._ref_states: dict[tuple[int, bytes], torch.Tensor] = {}
        super().__init__(bundle, seed)

    def reset(self) -> None:
        super().reset()
        self._states: list[np.ndarray] = []

    def _reference_state(self, i: int, noise: torch.Tensor) -> torch.Tensor:
        """x after `skip` steps of the reference's own flow with this noise (an offline cache)."""
        key = (i, noise.numpy().tobytes()[:64])
        if key not in self._ref_states:
            compact = self.index.pack.compact_inputs(i)
            model = self.bundle.model
            traj: list[torch.Tensor] = []
            with torch.inference_mode():
                prefix = model.prefill(None, [m.view(1) for m in compact.img_masks], compact.tokens[None],
                                       compact.token_mask[None], features=[f[None] for f in compact.features])
                model.denoise(prefix, noise, trajectory=traj)
            self._ref_states[key] = traj[self.skip]
        return self._ref_states[key]

    def infer(self, obs, episode_start: bool = False) -> dict:
        cfg, model = self.bundle.cfg, self.bundle.model
        t0, inputs, noise = self._begin(obs, episode_start)
        self._states = (self._states + [obs.state])[-4:]
        hist = np.stack([self._states[0]] * (4 - len(self._states)) + self._states)
        tv = time.perf_counter()
        with torch.inference_mode():
            feats = [model.vision.features(img, cfg.feature_layer) for img in inputs.images]
        vit_ms = 1e3 * (time.perf_counter() - tv)
        query = torch.cat([f.flatten(1) for f in feats], 1)[0].numpy()
        match = retrieve(query, hist, self.index.keys, self.index.history, self.top_t, layout=self.index.layout)
        t_off = time.perf_counter()
        x_ref = self._reference_state(match.index, noise)  # offline work in a deployment: not timed
        t0 += time.perf_counter() - t_off
        with torch.inference_mode():
            t1 = time.perf_counter()
            prefix = model.prefill(None, inputs.img_masks, inputs.tokens, inputs.masks, features=feats)
            t2 = time.perf_counter()
            actions = model.denoise(prefix, x_ref.clone(), start_step=self.skip)
        return self._reply(actions, t0, vit_ms=vit_ms, prefill_ms=1e3 * (t2 - t1), denoise_ms=1e3 * (time.perf_counter() - t2))


class NoRepoPolicy(_Base):
    """rMuscle's caches with the previous call of the episode as the reference."""

    name = "rmuscle_no_repo"

    def __init__(self, bundle: Bundle, ratios: Ratios = PRESETS["default"], seed: int = 0,
                 cached: CachedPi05 | None = None):
        self.ratios = ratios
        self.cached = cached or CachedPi05(bundle.model)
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
                deploy_overrides: dict | None = None, cached: CachedPi05 | None = None):
    if method == "vanilla":
        return StepReusePolicy(bundle, None, seed, name="vanilla")
    if method == "dp_cache":
        return StepReusePolicy(bundle, dp_steps, seed)
    if method == "nirvana":
        return NirvanaPolicy(bundle, pack, seed=seed)
    if method == "rmuscle_no_repo":
        return NoRepoPolicy(bundle, seed=seed, cached=cached)
    if method in ABLATIONS:
        return make_policy("rmuscle_default", bundle, pack, seed, dp_steps, {**ABLATIONS[method], **(deploy_overrides or {})},
                           cached)
    if method.startswith("rmuscle_"):
        preset = method.removeprefix("rmuscle_")
        policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS[preset], **(deploy_overrides or {})), seed=seed,
                              cached=cached)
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
