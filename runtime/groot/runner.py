"""GR00T N1.6's runner: the front is Eagle's vision tower and connector; the image tokens it writes over the prompt's
placeholders are the retrieval key and the pack's compact input. The Context Cache runs in the Qwen3 prefill, the
Action Cache in the DiT's four flow steps (runtime/groot/caches.py); the embodiment is the checkpoint's one."""

from __future__ import annotations

import time

import numpy as np
import torch

from runtime import pack_schema as col
from runtime.arrays import to_numpy
from runtime.errors import ObservationError
from runtime.observation import Observation
from runtime.pack import Pack
from runtime.ratios import Ratios
from runtime.runner import Capture, FidelityCall, Front, Runner, RunStats, tensor_bytes


class GrootRunner(Runner):
    def __init__(self, bundle):
        from runtime.groot.caches import CachedGroot

        super().__init__(bundle, CachedGroot(bundle.model))
        self.pre, self.tag = bundle.tokenizer, bundle.meta["embodiment"]

    def front(self, obs: Observation) -> Front:
        from runtime.groot.caches import GrootCall

        x = self.pre([obs.images[c] for c in self.bundle.spec.cameras], obs.prompt, obs.state, self.tag)
        dt = self.model.dtype
        t = time.perf_counter()
        with torch.inference_mode():
            embeds, image_mask = self.model.backbone.embed(x.input_ids, x.images.to(dt))
        call = GrootCall(x.input_ids, embeds, image_mask, x.attention_mask, x.state.to(dt), x.embodiment_id)
        return Front(call, to_numpy(call.image_rows().float().flatten()), 1e3 * (time.perf_counter() - t))

    def noise(self, gen: torch.Generator) -> torch.Tensor:
        cfg = self.model.cfg
        return torch.randn(1, cfg.action_horizon, cfg.max_action_dim, generator=gen)

    def run(self, front: Front, entry, ratios: Ratios | None, noise: torch.Tensor, use_context: bool = True,
            use_action: bool = True, skip_steps: int = 0) -> tuple[torch.Tensor, RunStats]:
        self.check_skip_steps(skip_steps)
        if ratios is None:
            entry = None
        rho_p, rho_n = (ratios.rho_p, ratios.rho_n) if ratios is not None else (1.0, 1.0)
        actions, st = self.cached.run(front.inputs, noise.to(self.model.dtype), entry, rho_p, rho_n, use_context,
                                      use_action)
        return actions, RunStats(st.rows_recomputed, st.visual_rows, [min(d.values(), default=0) for d in st.neurons_used],
                                 st.prefill_ms, st.denoise_ms, 0.0)

    def finish(self, actions: torch.Tensor, obs: Observation) -> np.ndarray:
        """Model rows → the robot's [1, horizon, action_dim]: the checkpoint's processor unnormalises each action
        group (relative groups made absolute from the call's own state)."""
        proc = self.pre.processor
        return proc.actions(self.tag, to_numpy(actions[0].float()), proc.split_state(self.tag, obs.state))[None]

    def held_bytes(self, entry) -> int:
        return entry.nbytes() + tensor_bytes(t for w in entry._gathered.values() for t in w[:3])

    # -- validate and profile -----------------------------------------------------------------------
    def fidelity_call(self, pack: Pack, i: int, ref, ratios: Ratios) -> FidelityCall:
        """Entry i from its compact inputs: the dense call from its reference noise (image rows of every Qwen3 FFN
        and the DiT's contributions recorded), the dense call from other noise, and the cached call from `ref`;
        model-space chunks."""
        from runtime.groot.caches import call_from_compact, dense_capture

        cur = pack.compact_inputs(i)
        dt = self.model.dtype
        noise = cur.noise[None].to(dt)
        other = torch.randn(noise.shape, generator=torch.Generator().manual_seed(i + 1)).to(dt)
        with torch.inference_mode():
            call = call_from_compact(self.model, cur)
            cap = dense_capture(self.cached, call, noise)
            resampled, _, _ = self._dense(call, other)
            approx, _ = self.cached.run(call, noise, ref, ratios.rho_p, ratios.rho_n)
        return FidelityCall(cap.actions, resampled, approx, cap.x, cap.y, list(ref.context.x_ref),
                            list(ref.context.y_ref), cap.contributions, ref.masks)

    def consistency(self, pack: Pack, entries, min_overlap: float) -> tuple[dict, list[str], str]:
        """GR00T entries against this checkpoint: the state rows re-made from the stored states by its processor,
        and its embodiment. The image rows cannot be re-made without the frames; the fingerprint vouches for the
        weights that made them → (figures, failures, what agreed)."""
        state, emb = self.input_match(pack)
        cons, failed = {"state_match": state, "embodiment_match": emb}, []
        if state < 1.0:
            failed.append(f"the state rows of {100 * (1 - state):.0f} % of the entries differ from what this "
                          "checkpoint's processor makes of their state; rebuild the pack with this checkpoint directory")
        if emb < 1.0:
            failed.append(f"{100 * (1 - emb):.0f} % of the entries were built for another embodiment than this "
                          f"checkpoint's {self.tag!r}; rebuild the pack with it")
        return cons, failed, "state rows, embodiment"

    def input_match(self, pack: Pack, entries=None) -> tuple[float, float]:
        idx = np.arange(pack.num_entries) if entries is None else np.asarray(list(entries), dtype=np.int64)
        state, rows, emb = (pack.array(c)[idx] for c in (col.STATE, col.PROPRIO, col.EMBODIMENT))
        proc = self.pre.processor
        made = np.stack([proc.state(self.tag, proc.split_state(self.tag, s)) for s in state]) if len(idx) else rows
        return (float(np.mean(np.all(np.isclose(made, rows, atol=1e-6), axis=1))) if len(idx) else 1.0,
                float(np.mean(emb == int(self.bundle.meta["embodiment_id"]))) if len(idx) else 1.0)

    def spot_check(self, pack: Pack, entries) -> list[str]:
        if not len(entries):
            return []
        state, emb = self.input_match(pack, entries)
        return ([f"{100 * (1 - state):.0f} % of the checked entries hold another state row than their state gives"]
                if state < 1 else []) + ([f"{100 * (1 - emb):.0f} % of the checked entries are of another embodiment "
                                          f"than this checkpoint's {self.tag!r}"] if emb < 1 else [])

    def capture(self, obs: Observation, noise: torch.Tensor) -> Capture:
        """The dense call with its Qwen3 FFNs' image rows and the DiT's contributions recorded."""
        from runtime.groot.caches import dense_capture

        front = self.front(obs)
        cap = dense_capture(self.cached, front.inputs, noise.to(self.model.dtype))
        return Capture(front.key, cap.x, cap.y, cap.contributions)

    # -- packs (builders/build_pack.py) ------------------------------------------------------------
    def pack_entry(self, obs: Observation, seed: int, ratios: Ratios, groups) -> dict[str, np.ndarray]:
        """One call's own pack columns: the image rows (its retrieval key and compact input), the prompt's token ids,
        the normalised state row and the embodiment; a replay from the entry's seeded noise rebuilds the rest."""
        from runtime.groot.family import TEXT_ROWS

        call = self.front(obs).inputs
        rows = call.image_rows()
        ids = to_numpy(call.input_ids[0])
        width = rows.shape[0] + TEXT_ROWS
        if ids.shape[0] > width:
            raise ObservationError(f"the prompt takes {ids.shape[0] - rows.shape[0]} text tokens, a GR00T pack entry "
                                   f"holds {TEXT_ROWS}; shorten the instruction")
        tokens, mask = np.zeros(width, np.int32), np.zeros(width, bool)
        tokens[:ids.shape[0]], mask[:ids.shape[0]] = ids, True
        return {col.FEATURES: to_numpy(rows.float(), np.float16), col.TOKENS: tokens, col.TOKEN_MASK: mask,
                col.PROPRIO: to_numpy(call.state[0, 0].float()), col.EMBODIMENT: np.int32(int(call.embodiment_id[0]))}

    def pack_attrs(self, arrays: dict, groups, ratios: Ratios) -> dict:
        cfg = self.model.cfg
        sizes = {"cameras": len(self.bundle.spec.cameras), "image_rows": int(arrays[col.FEATURES].shape[1]),
                 "backbone_dim": cfg.backbone_embedding_dim, "prompt_len": int(arrays[col.TOKENS].shape[1]),
                 "max_state_dim": cfg.max_state_dim, "llm_layers": cfg.llm_layers, "blocks": cfg.num_layers,
                 "groups": len(groups)}
        return {"embodiment": self.tag, "sizes": sizes}

    def calibrate(self, ratios: Ratios, pack: Pack):
        from runtime.groot.caches import calibrate_groot

        P = int(pack.attrs["sizes"]["image_rows"])
        text = int(pack.group[col.TOKEN_MASK][0].sum()) - P if pack.num_entries else 1
        return calibrate_groot(self.model, ratios, P, max(1, text))

    # -- the baselines (profiling/baselines.py) ---------------------------------------------------
    nirvana_prefix = 1  # the paper profiles NIRVANA's reused prefix to one step for GR00T (§6.1)

    def _dense(self, call, noise: torch.Tensor, step_hook=None, state: torch.Tensor | None = None, skip: int = 0):
        with torch.inference_mode():
            t1 = time.perf_counter()
            features = self.model.backbone.language_model(call.embeds, call.attention_mask)
            t2 = time.perf_counter()
            actions = self.model.action_head.get_action(features, call.image_mask, call.attention_mask, call.state,
                                                        call.embodiment_id, noise.to(self.model.dtype),
                                                        step_hook=step_hook, start_step=skip, start_action=state)
        return actions, 1e3 * (t2 - t1), 1e3 * (time.perf_counter() - t2)

    def dense(self, front: Front, noise: torch.Tensor, step_hook=None) -> tuple[torch.Tensor, float, float]:
        """The plain call past the front, `step_hook` handed to the sampler (DP-Cache) → (actions, prefill ms,
        denoise ms)."""
        return self._dense(front.inputs, noise, step_hook)

    def entry_from_call(self, front: Front, noise: torch.Tensor, rho_n: float):
        from runtime.groot.caches import reconstruct_groot_entry

        with torch.inference_mode():
            return reconstruct_groot_entry(self.cached, front.inputs, noise.to(self.model.dtype), rho_n)

    def flow_state(self, pack: Pack, i: int, noise: torch.Tensor, skip: int) -> torch.Tensor:
        """x before step `skip` of entry i's own flow from this call's noise (NIRVANA's offline cache)."""
        from runtime.groot.caches import call_from_compact

        xs = []

        def keep(step, x_t, predict):
            xs.append(x_t)
            return predict()

        with torch.inference_mode():
            self._dense(call_from_compact(self.model, pack.compact_inputs(i)), noise, step_hook=keep)
        return xs[skip]

    def resume(self, front: Front, state: torch.Tensor | None, noise: torch.Tensor, skip: int
               ) -> tuple[torch.Tensor, float, float]:
        """The call from `state` at step `skip` (None: dense from the noise) → (actions, prefill ms, denoise ms)."""
        return self._dense(front.inputs, noise, state=None if state is None else state.clone(), skip=skip)
