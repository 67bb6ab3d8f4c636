"""`rmuscle build-pack`: recorded episodes + model + ratios → a task pack.

Per recorded policy call: run the model on the call's inputs, keep the compact inputs (the
SigLIP features at the retrieval layer as fp16, the prompt tokens, state and joint history),
and build the group-shared neuron masks from the expert's contributions on that call (dense
denoise with a per-entry seeded noise, recorded in the pack). Masks are stored in rank order
(most important first) so one pack serves every ρn up to the one it was built with.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from builders import pack_writer
from builders.episodes import load_calls
from runtime import __version__
from runtime.caches import build_masks, expert_contributions
from runtime.ratios import PRESETS, Ratios, groups_for, top_count
from runtime.retrieval import calibrate_fallback_cosine
from runtime.errors import BadInputError

HISTORY_LEN = 4


def ratios_from(profile: Path | None, preset: str | None, fingerprint: str) -> tuple[Ratios, dict | None]:
    if profile is not None:
        try:
            prof = json.loads(Path(profile).read_text())
        except FileNotFoundError:
            raise BadInputError(f"profile file {profile} does not exist; run `rmuscle profile` first") from None
        except json.JSONDecodeError as exc:
            raise BadInputError(f"{profile} is not valid JSON ({exc})") from exc
        if "rho_p" not in prof or "rho_n" not in prof:
            raise BadInputError(f"{profile} has no rho_p/rho_n; it is not a `rmuscle profile` output")
        if prof.get("model_fingerprint") not in (None, fingerprint):
            raise BadInputError(f"{profile} was profiled on model {prof['model_fingerprint']}, not {fingerprint}; "
                                "profile this model or drop --profile")
        return Ratios(float(prof["rho_p"]), float(prof["rho_n"])), prof
    name = preset or "default"
    if name not in PRESETS:
        raise BadInputError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name], None


def entry_noise_seed(episode_seed: int, call: int) -> int:
    return (episode_seed * 1_000 + call) % (2**62)


@dataclass
class BuildSummary:
    pack: str
    task: str
    entries: int
    episodes: int
    rho_p: float
    rho_n: float
    model_fingerprint: str
    bytes: int
    seconds: float

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["s_per_entry"] = self.seconds / max(self.entries, 1)
        return d


def build_pack(dataset: Path, out: str, model="embedded", profile: Path | None = None, preset: str | None = None,
               task: str | None = None, storage_options: dict | None = None, history_len: int = HISTORY_LEN,
               on_entry: Callable[[int, int], None] | None = None, ratios: Ratios | None = None) -> BuildSummary:
    """`ratios` (library callers) stand in for a profile or preset."""
    import torch

    from runtime.observation import Observation
    from runtime.policy import load_bundle, prepare_inputs

    t_start = time.perf_counter()
    calls = load_calls(dataset)
    tasks = sorted({c.task for c in calls.calls})
    if task is None and len(tasks) > 1:
        raise BadInputError(f"{dataset} holds several tasks {tasks}; a pack serves one: pass --task")
    instruction = task or tasks[0]
    selected = [i for i, c in enumerate(calls.calls) if c.task == instruction]
    if not selected:
        raise BadInputError(f"{dataset} has no policy calls for task {instruction!r}; its tasks are {tasks}")
    bundle = load_bundle(model) if isinstance(model, (str, Path)) else model  # a path or a ready Bundle
    cfg = bundle.cfg
    missing = set(bundle.spec.cameras) - set(calls.cameras)
    if missing:
        raise BadInputError(f"the model sees cameras {list(bundle.spec.cameras)}, {dataset} has {list(calls.cameras)}")
    state_dim = len(calls.calls[0].state)
    if state_dim != bundle.spec.state_dim:
        raise BadInputError(f"{dataset} has {state_dim}-D states, the model expects {bundle.spec.state_dim}")
    fingerprint = bundle.fingerprint()
    ratios, prof = (ratios, None) if ratios is not None else ratios_from(profile, preset, fingerprint)
    groups = groups_for(cfg.num_steps)
    n = len(selected)
    k = top_count(ratios.rho_n, cfg.expert.mlp_dim)
    cams, tok = len(bundle.spec.cameras), cfg.vision.tokens_per_image
    arrays = {
        "entries/features": np.zeros((n, cams, tok, cfg.vision.width), np.float16),
        "entries/img_masks": np.ones((n, cams), bool),
        "entries/tokens": np.zeros((n, cfg.tokenizer_max_length), np.int32),
        "entries/token_mask": np.zeros((n, cfg.tokenizer_max_length), bool),
        "entries/state": np.zeros((n, state_dim), np.float32),
        "entries/history": np.zeros((n, history_len, state_dim), np.float32),
        "entries/episode": np.zeros(n, np.int32), "entries/step": np.zeros(n, np.int32),
        "entries/frame": np.zeros(n, np.int32), "entries/region": np.zeros(n, np.int32),
        "entries/cluster": np.full(n, -1, np.int32), "entries/initial": np.zeros(n, bool),
        "entries/noise_seed": np.zeros(n, np.int64),
        "masks/indices": np.zeros((n, cfg.expert.depth, len(groups), k), np.int32),
    }
    model_ = bundle.model
    with torch.inference_mode():
        for j, i in enumerate(selected):
            c = calls.calls[i]
            inputs = prepare_inputs(bundle, [Observation(c.images, c.state, c.task)])
            prefix = model_.prefill(*inputs.as_args(), want_feature=True)
            seed = entry_noise_seed(c.seed, c.call)
            noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))
            masks = build_masks(expert_contributions(model_, prefix, noise), ratios.rho_n, groups)
            arrays["entries/features"][j] = prefix.vit_feature[0].reshape(cams, tok, -1).numpy().astype(np.float16)
            arrays["entries/img_masks"][j] = [bool(m[0]) for m in inputs.img_masks]
            arrays["entries/tokens"][j] = inputs.tokens[0].numpy()
            arrays["entries/token_mask"][j] = inputs.masks[0].numpy()
            arrays["entries/state"][j] = c.state
            arrays["entries/history"][j] = calls.history(i, history_len)
            arrays["entries/episode"][j], arrays["entries/step"][j] = c.episode, c.call
            arrays["entries/frame"][j], arrays["entries/region"][j] = c.frame, c.region
            arrays["entries/initial"][j] = c.call == 0
            arrays["entries/noise_seed"][j] = seed
            arrays["masks/indices"][j] = torch.stack([torch.stack(g) for g in masks]).numpy()
            if on_entry:
                on_entry(j, n)
    if n >= 4:
        from builders.cluster import cluster_features

        labels, _, _ = cluster_features(arrays["entries/features"].reshape(n, -1).astype(np.float32), seed=0)
        arrays["entries/cluster"][:] = labels

    retrieval = calibrate_fallback_cosine(arrays["entries/features"].reshape(n, -1), arrays["entries/episode"],
                                          arrays["entries/initial"])
    attrs = {
        "retrieval": retrieval,
        "task": calls.meta["settings"].get("task", instruction), "instructions": [instruction],
        "model_fingerprint": fingerprint, "model_config": cfg.to_dict(), "model_source": bundle.source,
        "feature_layer": cfg.feature_layer, "rho_p": ratios.rho_p, "rho_n": ratios.rho_n,
        "groups": groups, "anchors": [g[0] for g in groups], "mask_order": "rank",
        "cameras": list(bundle.spec.cameras), "num_entries": n,
        "num_episodes": len({int(e) for e in arrays["entries/episode"]}),
        "regions": sorted({int(r) for r in arrays["entries/region"]}),
        "sizes": {"cameras": cams, "tokens_per_image": tok, "vision_width": cfg.vision.width,
                  "prompt_len": cfg.tokenizer_max_length, "state_dim": state_dim, "history_len": history_len,
                  "expert_layers": cfg.expert.depth, "groups": len(groups), "mask_k": k},
        "tool_version": __version__, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source_dataset": str(dataset), "profile": _profile_summary(prof),
    }
    out = str(out)
    pack_writer.remove_stale_temporaries(out, storage_options)
    tmp = pack_writer.temporary_sibling(out)
    manifest = pack_writer.write_arrays(tmp, arrays, storage_options)
    size = pack_writer.stored_bytes(tmp, storage_options)
    pack_writer.finish(tmp, {**attrs, "manifest": manifest, "stored_bytes": size}, storage_options)
    pack_writer.replace(tmp, out, storage_options)
    return BuildSummary(out, attrs["task"], n, attrs["num_episodes"], ratios.rho_p, ratios.rho_n, fingerprint, size,
                        time.perf_counter() - t_start)


def _profile_summary(prof: dict | None) -> dict | None:
    if prof is None:
        return None
    keep = ("rho_p", "rho_n", "coverage_p", "coverage_n", "targets", "model_fingerprint", "coverage_at_chosen")
    return {k: prof[k] for k in keep if k in prof}
