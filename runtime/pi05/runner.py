"""π0.5's runner: the front is SigLIP up to the retrieval layer; its features are the retrieval key and stand in
for the images in the prefill. The Context Cache runs in the VLM prefill, the Action Cache in the expert's
denoise (runtime/pi05/caches.py)."""

from __future__ import annotations

import time

import numpy as np
import torch

from runtime import pack_schema as col
from runtime.arrays import to_numpy
from runtime.observation import Observation
from runtime.pack import MIN_MASK_OVERLAP, Pack
from runtime.ratios import Ratios
from runtime.runner import Capture, FidelityCall, Front, Runner, RunStats


class Pi05Runner(Runner):
    def __init__(self, bundle):
        from runtime.pi05.caches import CachedPi05

        super().__init__(bundle, CachedPi05(bundle.model))

    def front(self, obs: Observation) -> Front:
        from runtime.pi05.preprocess import prepare_inputs
        from runtime.retrieval import query_features

        cfg = self.model.cfg
        inputs = prepare_inputs(self.bundle, [obs])
        t = time.perf_counter()
        with torch.inference_mode():
            feats = [self.model.vision.features(img, cfg.feature_layer) for img in inputs.images]
        return Front((inputs, feats), query_features(feats), 1e3 * (time.perf_counter() - t))

    def retrieval_keys(self, observations: list[Observation], batch: int = 32) -> np.ndarray:
        """SigLIP's features at the retrieval layer, `batch` calls at a time → float32 [N, cameras·P·D]."""
        from runtime.pi05.preprocess import image_batch

        cfg, out = self.model.cfg, []
        with torch.inference_mode():
            for start in range(0, len(observations), batch):
                chunk = observations[start : start + batch]
                feats = [self.model.vision.features(image_batch([o.images[cam] for o in chunk], cfg.vision.image_size,
                                                                self.bundle.format.pad_value),
                                                    cfg.feature_layer).flatten(1) for cam in self.bundle.spec.cameras]
                out.append(to_numpy(torch.cat(feats, dim=1)))
        return np.concatenate(out)

    def noise(self, gen: torch.Generator) -> torch.Tensor:
        cfg = self.model.cfg
        return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=gen)

    def run(self, front: Front, entry, ratios: Ratios | None, noise: torch.Tensor, use_context: bool = True,
            use_action: bool = True, skip_steps: int = 0) -> tuple[torch.Tensor, RunStats]:
        self.check_skip_steps(skip_steps)
        inputs, feats = front.inputs
        actions, st = self.cached.run(inputs.as_args(), entry, ratios, noise, use_context, use_action, features=feats)
        return actions, RunStats(st.rows_recomputed, st.visual_rows, [min(d.values(), default=0) for d in st.neurons_used],
                                 st.prefill_ms, st.denoise_ms, st.gather_ms)

    def fidelity_call(self, pack: Pack, i: int, ref, ratios: Ratios) -> FidelityCall:
        """Entry i from its compact inputs: the dense call from its recorded noise (VLM FFNs and expert contributions
        recorded), the dense call from the next draw of that generator, and the cached call from `ref`."""
        from runtime.pi05.caches import compact_args, dense_denoise_with_contributions
        from runtime.pi05.model import capture_ffn

        model, P = self.model, self.model.cfg.num_visual_tokens
        args, feats = compact_args(pack.compact_inputs(i))
        gen = torch.Generator().manual_seed(int(pack.group[col.NOISE_SEED][i]))
        noise, other = self.noise(gen), self.noise(gen)
        with torch.inference_mode():
            with capture_ffn(model, "vlm") as recs:
                prefix = model.prefill(*args, features=feats)
            dense, contrib = dense_denoise_with_contributions(model, prefix, noise)
            resampled = model.denoise(prefix, other)
        approx, _ = self.cached.run(args, ref, ratios, noise, features=feats)
        return FidelityCall(dense, resampled, approx, [r.x[0, :P] for r in recs], [r.y[0, :P] for r in recs],
                            list(ref.x_ref), list(ref.y_ref), contrib, ref.masks)

    def consistency(self, pack: Pack, entries, min_overlap: float) -> tuple[dict, list[str], str]:
        """Are these entries what this model builds from their stored inputs? Masks rebuilt from the compact inputs
        and the recorded noise seed (mean top-k overlap with the stored ones), prompt tokens re-made from the stored
        state and the pack's instruction → (figures, failures, what agreed)."""
        from runtime.pi05.preprocess import prompt_tokens

        overlaps = self.mask_overlaps(pack, entries)
        state, tokens, mask = (pack.array(c) for c in (col.STATE, col.TOKENS, col.TOKEN_MASK))
        entries = np.asarray(entries, dtype=np.int64)
        made, made_mask = prompt_tokens(self.bundle, list(state[entries]), [pack.instructions[0]] * len(entries))
        token_ok = [bool(np.array_equal(made_mask[r], mask[j]) and np.array_equal(made[r][mask[j]], tokens[j][mask[j]]))
                    for r, j in enumerate(entries)]
        cons = {"entries": [int(j) for j in entries], "mask_overlap": float(np.mean(overlaps)) if overlaps else 1.0,
                "mask_overlap_per_entry": overlaps, "tokens_match": float(np.mean(token_ok)) if token_ok else 1.0}
        failed = []
        if cons["mask_overlap"] < min_overlap:
            failed.append(f"the stored masks are not what this model builds from the stored inputs (overlap "
                          f"{100 * cons['mask_overlap']:.1f} %, need {100 * min_overlap:.0f} %): the pack was built for "
                          "other weights, or its entries are mixed up; rebuild it with this model")
        if cons["tokens_match"] < 1.0:
            failed.append(f"prompt tokens of {100 * (1 - cons['tokens_match']):.0f} % of the checked entries differ from "
                          "what this model's tokenizer and normaliser make of their state and instruction; rebuild the "
                          "pack with this checkpoint directory")
        return cons, failed, f"masks {100 * cons['mask_overlap']:.0f} %, prompt tokens"

    def capture(self, obs: Observation, noise: torch.Tensor) -> Capture:
        """The dense prefill with its live VLM layers' FFNs recorded (the visual rows) and the expert's
        contributions of a dense denoise from `noise`."""
        from runtime.pi05.caches import expert_contributions
        from runtime.pi05.model import capture_ffn
        from runtime.pi05.preprocess import prepare_inputs

        P = self.model.cfg.num_visual_tokens
        inputs = prepare_inputs(self.bundle, [obs])
        with torch.inference_mode():
            with capture_ffn(self.model, "vlm") as recs:
                prefix = self.model.prefill(*inputs.as_args(), want_feature=True)
            contrib = expert_contributions(self.model, prefix, noise)
        return Capture(to_numpy(prefix.vit_feature[0].flatten()), [r.x[0, :P] for r in recs], [r.y[0, :P] for r in recs],
                       contrib)

    # -- packs (builders/build_pack.py) ------------------------------------------------------------
    def pack_entry(self, obs: Observation, seed: int, ratios: Ratios, groups) -> dict[str, np.ndarray]:
        """One call's own pack columns: SigLIP features at the retrieval layer, the prompt tokens, and the ranked
        masks of a dense denoise from the entry's seeded noise."""
        from runtime.caches import build_masks
        from runtime.pi05.caches import expert_contributions
        from runtime.pi05.preprocess import prepare_inputs

        model, cfg = self.model, self.model.cfg
        cams, tok = len(self.bundle.spec.cameras), cfg.vision.tokens_per_image
        inputs = prepare_inputs(self.bundle, [obs])
        with torch.inference_mode():
            prefix = model.prefill(*inputs.as_args(), want_feature=True)
            masks = build_masks(expert_contributions(model, prefix, self.noise(torch.Generator().manual_seed(seed))),
                                ratios.rho_n, groups)
            return {col.FEATURES: to_numpy(prefix.vit_feature[0].reshape(cams, tok, -1), np.float16),
                    col.IMG_MASKS: np.array([bool(m[0]) for m in inputs.img_masks]),
                    col.TOKENS: to_numpy(inputs.tokens[0]), col.TOKEN_MASK: to_numpy(inputs.masks[0]),
                    col.MASKS: to_numpy(torch.stack([torch.stack(g) for g in masks]), np.int32)}

    def pack_attrs(self, arrays: dict, groups, ratios: Ratios) -> dict:
        """The pack's π0.5 attributes and sizes (the common sizes are the builder's)."""
        cfg = self.model.cfg
        sizes = {"cameras": len(self.bundle.spec.cameras), "tokens_per_image": cfg.vision.tokens_per_image,
                 "vision_width": cfg.vision.width, "prompt_len": cfg.tokenizer_max_length,
                 "expert_layers": cfg.expert.depth, "groups": len(groups), "mask_k": int(arrays[col.MASKS].shape[-1])}
        return {"feature_layer": cfg.feature_layer, "mask_order": "rank", "sizes": sizes}

    def calibrate(self, ratios: Ratios, pack: Pack):
        from runtime.pi05.caches import calibrate

        return calibrate(self.model, ratios)

    def mask_overlaps(self, pack: Pack, entries) -> list[float]:
        """Per entry, the mean top-k overlap of the masks this model builds from the entry's stored inputs and noise
        seed with its stored masks (1.0: the same). Each costs one dense prefill and denoise."""
        from runtime.caches import build_masks
        from runtime.pi05.caches import compact_args, expert_contributions

        rho_n, groups, k = pack.ratios[1], pack.attrs["groups"], int(pack.attrs["sizes"]["mask_k"])
        seeds = pack.array(col.NOISE_SEED)
        out = []
        for j in entries:
            args, feats = compact_args(pack.compact_inputs(int(j)))
            noise = self.noise(torch.Generator().manual_seed(int(seeds[j])))
            with torch.inference_mode():
                prefix = self.model.prefill(*args, features=feats)
                fresh = build_masks(expert_contributions(self.model, prefix, noise), rho_n, groups)
            out.append(float(np.mean([len(np.intersect1d(to_numpy(f[:k]), to_numpy(m[:k]))) / k
                                      for fl, ml in zip(fresh, pack.masks(int(j))) for f, m in zip(fl, ml)])))
        return out

    def spot_check(self, pack: Pack, entries) -> list[str]:
        """What a range cannot catch (masks or features swapped between entries): the entries' masks rebuilt from
        their stored inputs → problems."""
        if not len(entries):
            return []
        return [f"entry {j}'s stored masks are not what its stored inputs give ({100 * o:.0f} % overlap)"
                for j, o in zip(entries, self.mask_overlaps(pack, entries)) if o < MIN_MASK_OVERLAP]

    # -- the baselines (profiling/baselines.py) ---------------------------------------------------
    nirvana_prefix = 5  # NIRVANA's reused denoise steps (paper §6.1)

    def entry_from_call(self, front: Front, noise: torch.Tensor, rho_n: float):
        """This call as a reference entry (its prefill states, its own masks): w/o repository's next reference."""
        from runtime.caches import build_masks
        from runtime.pi05.caches import compact_from_features, expert_contributions, reconstruct_entry
        from runtime.ratios import groups_for

        model, cfg = self.model, self.model.cfg
        inputs, feats = front.inputs
        with torch.inference_mode():
            compact = compact_from_features(torch.cat(list(feats), 1), inputs.img_masks, inputs.tokens, inputs.masks,
                                            cfg.num_cameras)
            prefix = model.prefill(None, inputs.img_masks, inputs.tokens, inputs.masks, features=feats)
            masks = build_masks(expert_contributions(model, prefix, noise), rho_n, groups_for(cfg.num_steps))
            return reconstruct_entry(model, compact, masks, rho_n)

    def flow_state(self, pack: Pack, i: int, noise: torch.Tensor, skip: int) -> torch.Tensor:
        """x before step `skip` of entry i's own flow from this call's noise (NIRVANA's offline cache)."""
        from runtime.pi05.caches import compact_args

        model, xs = self.model, []

        def keep(step, x_t, velocity):
            xs.append(x_t)
            return velocity()

        args, feats = compact_args(pack.compact_inputs(i))
        with torch.inference_mode():
            model.denoise(model.prefill(*args, features=feats), noise, step_hook=keep)
        return xs[skip]

    def dense(self, front: Front, noise: torch.Tensor, step_hook=None, state: torch.Tensor | None = None,
              skip: int = 0) -> tuple[torch.Tensor, float, float]:
        """The plain call past the front, `step_hook` handed to the sampler (DP-Cache), from `state` at step `skip`
        when given (NIRVANA) → (actions, prefill ms, denoise ms)."""
        inputs, feats = front.inputs
        with torch.inference_mode():
            t1 = time.perf_counter()
            prefix = self.model.prefill(None, inputs.img_masks, inputs.tokens, inputs.masks, features=feats)
            t2 = time.perf_counter()
            actions = (self.model.denoise(prefix, state.clone(), start_step=skip) if state is not None
                       else self.model.denoise(prefix, noise, step_hook=step_hook))
        return actions, 1e3 * (t2 - t1), 1e3 * (time.perf_counter() - t2)

    def resume(self, front: Front, state: torch.Tensor | None, noise: torch.Tensor, skip: int
               ) -> tuple[torch.Tensor, float, float]:
        """The call from `state` at step `skip` (None: dense from the noise) → (actions, prefill ms, denoise ms)."""
        return self.dense(front, noise, state=state, skip=skip)
