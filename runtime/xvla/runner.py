"""X-VLA's runner: the front is Florence-2; its context (encoder rows, then the other views' image rows) is the
retrieval key and the pack's compact input. Both caches run inside the denoising loop (runtime/xvla/caches.py)."""

from __future__ import annotations

import time

import numpy as np
import torch

from runtime import pack_schema as col
from runtime.arrays import to_numpy
from runtime.observation import STATE_KEY, Observation
from runtime.pack import Pack
from runtime.ratios import Ratios
from runtime.runner import Capture, FidelityCall, Front, Runner, RunStats
from runtime.xvla.preprocess import xvla_inputs


class XVLARunner(Runner):
    def __init__(self, bundle):
        from runtime.xvla.caches import CachedXVLA

        super().__init__(bundle, CachedXVLA(bundle.model))

    def front(self, obs: Observation) -> Front:
        inputs = xvla_inputs(self.bundle, [obs])
        t = time.perf_counter()
        with torch.inference_mode():
            ctx = self.model.encode(inputs.input_ids, inputs.image_input, inputs.image_mask)
        key = to_numpy(torch.cat([ctx.vlm_features[0], ctx.aux_visual_inputs[0]]).flatten())
        return Front((inputs, ctx), key, 1e3 * (time.perf_counter() - t))

    def noise(self, gen: torch.Generator) -> torch.Tensor:
        return self.model.draw_noise(1, gen)

    def run(self, front: Front, entry, ratios: Ratios | None, noise: torch.Tensor, use_context: bool = True,
            use_action: bool = True, skip_steps: int = 0) -> tuple[torch.Tensor, RunStats]:
        inputs, ctx = front.inputs
        with torch.inference_mode():
            pred, st = self.cached.denoise(ctx, inputs.proprio.to(self.model.dtype), inputs.domain_id,
                                           noise.to(self.model.dtype), entry, ratios, use_context, use_action,
                                           skip_steps=skip_steps)
            actions = self.model.action_space.postprocess(pred)
        return actions, RunStats([max(d.values(), default=0) for d in st.rows_recomputed], st.context_rows,
                                 [min(d.values(), default=0) for d in st.neurons_used], 0.0, st.denoise_ms, st.gather_ms,
                                 st.steps_skipped)

    def fidelity_call(self, pack: Pack, i: int, ref, ratios: Ratios) -> FidelityCall:
        """Entry i from its compact inputs: the dense loop from its reference noise (every block recorded at every
        step), the dense loop from other noise, and the cached loop from `ref`; chunks post-processed. The Context
        Cache's cells are (block ≥ 1, step): the rows it ranks (those entering block 0) and the keys and values a
        skipped row lends from the reference there."""
        from runtime.xvla.caches import compact_call, dense_capture, kv_rows

        model = self.model
        cur = pack.compact_inputs(i)
        other = torch.randn(cur.noise.shape, generator=torch.Generator().manual_seed(i + 1))
        with torch.inference_mode():
            cap = dense_capture(model, cur)
            ctx, proprio, domain, noise = compact_call(model, cur)
            resampled = model.denoise(ctx, proprio, domain, other[None].to(noise.dtype))
            approx, _ = self.cached.denoise(ctx, proprio, domain, noise, ref, ratios)
        post = model.action_space.postprocess
        y, y_ref = kv_rows(cap.k, cap.v), kv_rows(ref.k_ref, ref.v_ref)
        return FidelityCall(post(cap.prediction), post(resampled), post(approx), [cap.rows] * len(y), list(y),
                            [ref.rows_ref] * len(y), list(y_ref), cap.contributions, ref.masks)

    def consistency(self, pack: Pack, entries, min_overlap: float) -> tuple[dict, list[str], str]:
        """X-VLA entries against this checkpoint: proprio re-made from the stored states (its normaliser) and the
        domain id its pre-processor adds. The stored context cannot be re-made without the frames; the fingerprint
        vouches for the weights that made it → (figures, failures, what agreed)."""
        proprio, domain = self.input_match(pack)
        cons, failed = {"proprio_match": proprio, "domain_match": domain}, []
        if proprio < 1.0:
            failed.append(f"the proprio of {100 * (1 - proprio):.0f} % of the entries differs from what this model's "
                          "normaliser makes of their state; rebuild the pack with this checkpoint directory")
        if domain < 1.0:
            failed.append(f"{100 * (1 - domain):.0f} % of the entries were built for another domain id than this "
                          f"checkpoint's {self.bundle.meta.get('domain_id', 0)}; rebuild the pack with it")
        return cons, failed, "proprio, domain"

    def capture(self, obs: Observation, noise: torch.Tensor) -> Capture:
        """The dense loop with every block recorded at every step: the "layers" are (block ≥ 1, step) pairs,
        block-major; x the rows entering block 0 that the Context Cache ranks (context rows, soft prompts), y their keys
        and values."""
        from runtime.xvla.caches import compact_from_call, dense_capture, kv_rows

        front = self.front(obs)
        inputs, ctx = front.inputs
        cap = dense_capture(self.model, compact_from_call(ctx, inputs.proprio, inputs.domain_id, noise))
        y = kv_rows(cap.k, cap.v)
        return Capture(front.key, [cap.rows] * len(y), list(y), cap.contributions)

    # -- packs (builders/build_pack.py) ------------------------------------------------------------
    def pack_entry(self, obs: Observation, seed: int, ratios: Ratios, groups) -> dict[str, np.ndarray]:
        """One call's own pack columns: Florence-2's context (its retrieval key and compact input), proprio and
        domain; a replay of the loop from the entry's seeded noise rebuilds x̄, the keys and values and the masks at
        deploy."""
        front = self.front(obs)
        inputs, _ = front.inputs
        return {col.FEATURES: front.key.reshape(-1, self.model.cfg.projection_dim).astype(np.float16),
                col.PROPRIO: to_numpy(inputs.proprio[0]), col.DOMAIN: np.int32(int(inputs.domain_id[0]))}

    def pack_attrs(self, arrays: dict, groups, ratios: Ratios) -> dict:
        """The pack's X-VLA attributes and sizes (the common sizes are the builder's)."""
        cfg, views, rows = self.model.cfg, len(self.bundle.spec.cameras), int(arrays[col.FEATURES].shape[1])
        # the encoder's rows (main view's image tokens + the prompt) come first; each other view adds its image tokens
        vlm_rows = (rows + (views - 1) * cfg.tokenizer_max_length) // views
        sizes = {"cameras": views, "context_rows": rows, "vlm_rows": vlm_rows, "projection_dim": cfg.projection_dim, "proprio_dim": cfg.dim_proprio,
                 "depth": cfg.depth, "groups": len(groups)}
        return {"domain_id": int(self.bundle.meta.get("domain_id", 0)), "sizes": sizes}

    def input_match(self, pack: Pack, entries=None) -> tuple[float, float]:
        """The share of `entries` (default all) whose stored proprio is what this model's normaliser makes of their
        stored state, and whose domain id is this checkpoint's → (proprio share, domain share)."""
        from runtime.xvla.preprocess import proprio_input

        idx = np.arange(pack.num_entries) if entries is None else np.asarray(list(entries), dtype=np.int64)
        state, proprio, domain = (pack.array(f"entries/{a}")[idx] for a in ("state", "proprio", "domain"))
        norm = np.stack([self.bundle.normalizer.normalize(STATE_KEY.replace("/", "."), s) for s in state]).astype(np.float32)
        made = to_numpy(proprio_input(self.model.cfg, torch.from_numpy(norm)))
        return (float(np.mean(np.all(np.isclose(made, proprio, atol=1e-6), axis=1))),
                float(np.mean(domain == int(self.bundle.meta.get("domain_id", 0)))))

    def spot_check(self, pack: Pack, entries) -> list[str]:
        """The entries' proprio and domain against what this checkpoint makes (X-VLA packs store no masks; their
        context cannot be re-made without the frames) → problems."""
        if not len(entries):
            return []
        proprio, domain = self.input_match(pack, entries)
        return ([f"{100 * (1 - proprio):.0f} % of the checked entries hold another proprio than their state gives"]
                if proprio < 1 else []) + ([f"{100 * (1 - domain):.0f} % of the checked entries are of another domain "
                                            f"than this checkpoint's {self.bundle.meta.get('domain_id', 0)}"]
                                           if domain < 1 else [])

    def calibrate(self, ratios: Ratios, pack: Pack):
        from runtime.xvla.caches import calibrate_xvla

        return calibrate_xvla(self.model, ratios, int(pack.attrs["sizes"]["context_rows"]))

    # -- the baselines (profiling/baselines.py) ---------------------------------------------------
    nirvana_prefix = 4  # NIRVANA's reused denoise steps for X-VLA (paper §6.1)

    def _call(self, front: Front, noise: torch.Tensor, **denoise) -> tuple[torch.Tensor, float]:
        inputs, ctx = front.inputs
        t = time.perf_counter()
        with torch.inference_mode():
            pred = self.model.denoise(ctx, inputs.proprio.to(self.model.dtype), inputs.domain_id,
                                      noise.to(self.model.dtype), **denoise)
            actions = self.model.action_space.postprocess(pred)
        return actions, 1e3 * (time.perf_counter() - t)

    def dense(self, front: Front, noise: torch.Tensor, step_hook=None) -> tuple[torch.Tensor, float, float]:
        """The plain loop, `step_hook` handed to the sampler (DP-Cache) → (actions, prefill ms: none, denoise ms)."""
        actions, ms = self._call(front, noise, step_hook=step_hook)
        return actions, 0.0, ms

    def entry_from_call(self, front: Front, noise: torch.Tensor, rho_n: float):
        from runtime.xvla.caches import compact_from_call, reconstruct_xvla_entry

        inputs, ctx = front.inputs
        with torch.inference_mode():
            return reconstruct_xvla_entry(self.model, compact_from_call(ctx, inputs.proprio, inputs.domain_id, noise),
                                          rho_n)

    def flow_state(self, pack: Pack, i: int, noise: torch.Tensor, skip: int) -> torch.Tensor:
        """The prediction of step `skip − 1` of entry i's own loop from this call's noise: where X-VLA's
        sampler resumes from (x_t mixes it with the noise)."""
        from runtime.flow import KeepSteps
        from runtime.xvla.caches import compact_call

        keep = KeepSteps()
        ctx, proprio, domain, _ = compact_call(self.model, pack.compact_inputs(i))
        with torch.inference_mode():
            self.model.denoise(ctx, proprio, domain, noise.to(self.model.dtype), step_hook=keep)
        return keep.predictions[skip - 1]

    def resume(self, front: Front, state: torch.Tensor | None, noise: torch.Tensor, skip: int
               ) -> tuple[torch.Tensor, float, float]:
        if state is None:
            actions, ms = self._call(front, noise)
        else:
            actions, ms = self._call(front, noise, start_step=skip, start_action=state)
        return actions, 0.0, ms
