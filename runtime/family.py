"""What the two model families do differently at a policy call, behind one interface.

`runner_for(bundle)` gives a bundle's runner. The dense policy, the deploy engine and the pack
builder call it and never branch on the family themselves.

* π0.5 (`Pi05Runner`): the front is SigLIP up to the retrieval layer; its features are the retrieval
  key and stand in for the images in the prefill. The Context Cache runs in the VLM prefill, the
  Action Cache in the expert's denoise.
* X-VLA (`XVLARunner`): the front is Florence-2; its context (encoder rows, then the other views'
  image rows) is the retrieval key and the pack's compact input. Both caches run inside the
  denoising loop (runtime/xvla_caches.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from runtime.arrays import to_numpy
from runtime.observation import Observation, STATE_KEY
from runtime.pack import MIN_MASK_OVERLAP, PI05, XVLA, Pack
from runtime.ratios import Ratios


@dataclass
class Front:
    """One call's inputs after the part every path runs (SigLIP to the retrieval layer, or Florence-2)."""

    inputs: Any  # the family's model inputs (batch 1)
    key: np.ndarray  # float32 [F]: the retrieval query, laid out as the pack's `entries/features` row
    front_ms: float


@dataclass
class RunStats:
    rows_recomputed: list[int]  # per VLM layer (π0.5) or block (X-VLA): rows recomputed (most over steps)
    visual_rows: int  # visual/context rows the Context Cache chooses among
    neurons_used: list[int]  # per expert layer or block: fewest neurons evaluated at a step
    prefill_ms: float
    denoise_ms: float
    gather_ms: float


def _tensor_bytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


class _Runner:
    """What both families' runners share: the bundle, its model, the cache driver over it."""

    family: str

    def __init__(self, bundle, cached):
        self.bundle, self.model, self.cached = bundle, bundle.model, cached

    def prepare(self, entry, rho_n: float) -> float:
        """Gather an entry's masked weights (idempotent, in a gap) → ms spent."""
        return self.cached.prepare(entry, rho_n)

    def finish(self, actions: torch.Tensor, obs: Observation) -> np.ndarray:
        """Model-space chunk → the robot's targets for the call `obs` (its dims, unnormalised, relative joints
        made absolute with the call's own state)."""
        from runtime.policy import finish_actions

        return finish_actions(self.bundle, actions, [obs.state])


class Pi05Runner(_Runner):
    family = PI05

    def __init__(self, bundle):
        from runtime.caches import CachedPi05

        super().__init__(bundle, CachedPi05(bundle.model))

    def front(self, obs: Observation) -> Front:
        from runtime.policy import prepare_inputs
        from runtime.retrieval import query_features

        cfg = self.model.cfg
        inputs = prepare_inputs(self.bundle, [obs])
        t = time.perf_counter()
        with torch.inference_mode():
            feats = [self.model.vision.features(img, cfg.feature_layer) for img in inputs.images]
        return Front((inputs, feats), query_features(feats), 1e3 * (time.perf_counter() - t))

    def noise(self, gen: torch.Generator) -> torch.Tensor:
        cfg = self.model.cfg
        return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=gen)

    def run(self, front: Front, entry, ratios: Ratios | None, noise: torch.Tensor, use_context: bool = True,
            use_action: bool = True) -> tuple[torch.Tensor, RunStats]:
        inputs, feats = front.inputs
        actions, st = self.cached.run(inputs.as_args(), entry, ratios, noise, use_context, use_action, features=feats)
        return actions, RunStats(st.rows_recomputed, st.visual_rows, [min(d.values(), default=0) for d in st.neurons_used],
                                 st.prefill_ms, st.denoise_ms, st.gather_ms)

    def read(self, pack: Pack, i: int):
        """Entry i's stored inputs (raises on a damaged chunk or value)."""
        return pack.compact_inputs(i), pack.masks(i)

    def rebuild(self, stored, rho_n: float, i: int):
        from runtime.caches import reconstruct_entry

        compact, masks = stored
        return reconstruct_entry(self.model, compact, masks, rho_n, entry_id=i)

    def held_bytes(self, entry) -> int:
        """An entry's bytes in memory, gathered weights included."""
        return entry.nbytes() + _tensor_bytes(t for w in entry._gathered.values() for t in (w.gate, w.up, w.down))

    def calibrate(self, ratios: Ratios, pack: Pack):
        from runtime.caches import calibrate

        return calibrate(self.model, ratios)

    def mask_overlaps(self, pack: Pack, entries) -> list[float]:
        """Per entry, the mean top-k overlap of the masks this model builds from the entry's stored inputs and noise
        seed with its stored masks (1.0: the same). Each costs one dense prefill and denoise."""
        from runtime.caches import build_masks, compact_args, expert_contributions

        rho_n, groups, k = pack.ratios[1], pack.attrs["groups"], int(pack.attrs["sizes"]["mask_k"])
        seeds = pack.array("entries/noise_seed")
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
        from runtime.caches import build_masks, compact_from_features, expert_contributions, reconstruct_entry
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
        from runtime.caches import compact_args

        model, xs = self.model, []

        def keep(step, x_t, velocity):
            xs.append(x_t)
            return velocity()

        args, feats = compact_args(pack.compact_inputs(i))
        with torch.inference_mode():
            model.denoise(model.prefill(*args, features=feats), noise, step_hook=keep)
        return xs[skip]

    def resume(self, front: Front, state: torch.Tensor | None, noise: torch.Tensor, skip: int
               ) -> tuple[torch.Tensor, float, float]:
        """The call from `state` at step `skip` (None: dense from the noise) → (actions, prefill ms, denoise ms)."""
        inputs, feats = front.inputs
        with torch.inference_mode():
            t1 = time.perf_counter()
            prefix = self.model.prefill(None, inputs.img_masks, inputs.tokens, inputs.masks, features=feats)
            t2 = time.perf_counter()
            actions = (self.model.denoise(prefix, state.clone(), start_step=skip) if state is not None
                       else self.model.denoise(prefix, noise))
        return actions, 1e3 * (t2 - t1), 1e3 * (time.perf_counter() - t2)


@dataclass
class XVLAInputs:
    input_ids: torch.Tensor  # int64 [B, L]
    image_input: torch.Tensor  # [B, V, 3, S, S] ImageNet-normalised
    image_mask: torch.Tensor  # bool [B, V]
    domain_id: torch.Tensor  # int64 [B]
    proprio: torch.Tensor  # [B, dim_proprio]


def xvla_inputs(bundle, observations: list[Observation]) -> XVLAInputs:
    """Observations → X-VLA's inputs, LeRobot's pre-processing: the cameras in the checkpoint's order,
    the prompt tokenized to max length, the state normalised (the checkpoint's statistics) and padded."""
    from runtime.xvla import image_input, proprio_input, tokenize_prompts

    cfg = bundle.cfg
    views = [torch.from_numpy(np.stack([o.images[cam] for o in observations])) for cam in bundle.spec.cameras]
    images, mask = image_input(cfg, views)
    ids = tokenize_prompts(bundle.tokenizer, [o.prompt for o in observations], cfg.tokenizer_max_length)
    state = np.stack([bundle.normalizer.normalize(STATE_KEY.replace("/", "."), o.state) for o in observations])
    proprio = proprio_input(cfg, torch.from_numpy(state.astype(np.float32)))
    domain = torch.full((len(observations),), int(bundle.meta.get("domain_id", 0)), dtype=torch.long)
    return XVLAInputs(ids, images, mask, domain, proprio)


class XVLARunner(_Runner):
    family = XVLA

    def __init__(self, bundle):
        from runtime.xvla_caches import CachedXVLA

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
            use_action: bool = True) -> tuple[torch.Tensor, RunStats]:
        inputs, ctx = front.inputs
        with torch.inference_mode():
            pred, st = self.cached.denoise(ctx, inputs.proprio.to(self.model.dtype), inputs.domain_id,
                                           noise.to(self.model.dtype), entry, ratios, use_context, use_action)
            actions = self.model.action_space.postprocess(pred)
        return actions, RunStats([max(d.values(), default=0) for d in st.rows_recomputed], st.context_rows,
                                 [min(d.values(), default=0) for d in st.neurons_used], 0.0, st.denoise_ms, st.gather_ms)

    def read(self, pack: Pack, i: int):
        return pack.compact_inputs(i)

    def rebuild(self, stored, rho_n: float, i: int):
        from runtime.xvla_caches import reconstruct_xvla_entry

        return reconstruct_xvla_entry(self.model, stored, rho_n)

    def held_bytes(self, entry) -> int:
        return entry.nbytes() + _tensor_bytes(t for w in entry._gathered.values() for t in (w.w1, w.b1, w.w2))

    def input_match(self, pack: Pack, entries=None) -> tuple[float, float]:
        """The share of `entries` (default all) whose stored proprio is what this model's normaliser makes of their
        stored state, and whose domain id is this checkpoint's → (proprio share, domain share)."""
        from runtime.xvla import proprio_input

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
        from runtime.xvla_caches import calibrate_xvla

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

    def dense(self, front: Front, noise: torch.Tensor, step_hook=None) -> tuple[torch.Tensor, float]:
        """The plain loop, `step_hook` handed to the sampler (DP-Cache) → (actions, denoise ms)."""
        return self._call(front, noise, step_hook=step_hook)

    def entry_from_call(self, front: Front, noise: torch.Tensor, rho_n: float):
        from runtime.xvla_caches import compact_from_call, reconstruct_xvla_entry

        inputs, ctx = front.inputs
        with torch.inference_mode():
            return reconstruct_xvla_entry(self.model, compact_from_call(ctx, inputs.proprio, inputs.domain_id, noise),
                                          rho_n)

    def flow_state(self, pack: Pack, i: int, noise: torch.Tensor, skip: int) -> torch.Tensor:
        """The prediction of step `skip − 1` of entry i's own loop from this call's noise: where X-VLA's
        sampler resumes from (x_t mixes it with the noise)."""
        from runtime.xvla_caches import compact_call

        preds = []

        def keep(step, x_t, predict):
            preds.append(predict())
            return preds[-1]

        ctx, proprio, domain, _ = compact_call(self.model, pack.compact_inputs(i))
        with torch.inference_mode():
            self.model.denoise(ctx, proprio, domain, noise.to(self.model.dtype), step_hook=keep)
        return preds[skip - 1]

    def resume(self, front: Front, state: torch.Tensor | None, noise: torch.Tensor, skip: int
               ) -> tuple[torch.Tensor, float, float]:
        if state is None:
            actions, ms = self._call(front, noise)
        else:
            actions, ms = self._call(front, noise, start_step=skip, start_action=state)
        return actions, 0.0, ms


def runner_for(bundle) -> Pi05Runner | XVLARunner:
    return XVLARunner(bundle) if bundle.family == XVLA else Pi05Runner(bundle)
