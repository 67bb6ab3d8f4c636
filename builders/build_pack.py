"""`rmuscle build-pack`: recorded episodes + model + ratios → a task pack.

Per recorded policy call: run the model on the call's inputs, keep the compact inputs (the
SigLIP features at the retrieval layer as fp16, the prompt tokens, state and joint history),
and build the group-shared neuron masks from the expert's contributions on that call (dense
denoise with a per-entry seeded noise, recorded in the pack). Masks are stored in rank order
(most important first) so one pack serves every ρn up to the one it was built with.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from builders import pack_writer
from builders.episodes import CallSource, load_calls
from runtime import __version__
from runtime.arrays import to_numpy
from runtime.caches import build_masks, expert_contributions
from runtime.pack import entry_noise_seed
from runtime.ratios import PRESETS, Ratios, groups_for, top_count
from runtime.errors import BadInputError, CheckFailedError
from runtime.pack import XVLA
from runtime.retrieval import ArmLayout, calibrate_fallback_cosine

HISTORY_LEN = 4


def ratios_from(profile: Path | None, preset: str | None, fingerprint: str) -> tuple[Ratios, dict | None]:
    if profile is not None:
        from builders.profile_format import read_profile

        prof = read_profile(profile)
        if prof.get("model_fingerprint") not in (None, fingerprint):
            raise BadInputError(f"{profile} was profiled on model {prof['model_fingerprint']}"
                                + (f" ({prof['model_source']})" if prof.get("model_source") else "")
                                + f", not this one ({fingerprint}); re-run `rmuscle profile` with this --model, "
                                  "or drop --profile")
        return Ratios(float(prof["rho_p"]), float(prof["rho_n"])), prof
    name = preset or "default"
    if name not in PRESETS:
        raise BadInputError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name], None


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
    version: int = 1
    arm_layout: str = ""
    notes: list[str] = field(default_factory=list)
    admitted: list[int] = field(default_factory=list)  # dataset episodes this build added
    dtype: str = "float32"  # the precision the entries were computed in

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["s_per_entry"] = self.seconds / max(self.entries, 1)
        return d


class NothingToAdmit(CheckFailedError):
    """A new version would add no coverage: every candidate episode's scenes are well covered."""


def build_pack(dataset: Path, out: str, model="embedded", profile: Path | None = None, preset: str | None = None,
               task: str | None = None, storage_options: dict | None = None, history_len: int = HISTORY_LEN,
               on_entry: Callable[[int, int], None] | None = None, ratios: Ratios | None = None,
               source: CallSource | None = None, arms: str | None = None, base: str | None = None,
               admit: str = "all", max_new_episodes: int | None = None, overwrite: bool = False) -> BuildSummary:
    """`ratios` (library callers) stand in for a profile or preset; `source` says how to read a dataset
    rMuscle did not record; `arms` (e.g. "6+1,6+1") the state's arm layout. With `base` (a pack of the
    same model) the result is its next version: its entries plus those of the dataset's reference
    episodes, at its ratios; `admit="thin"` keeps only episodes that add coverage to it (scenes it has
    no reference for, or its thin clusters), best first, at most `max_new_episodes`. `out` must be free or
    hold a pack (replaced only with `overwrite`); anything else there is refused before any compute."""
    from runtime.policy import load_bundle

    t_start = time.perf_counter()
    pack_writer.check_target(str(out), overwrite, storage_options)
    bundle = load_bundle(model)
    cfg = bundle.cfg
    calls = load_calls(dataset, spec=bundle.spec, source=source, call_every=bundle.call_every)
    tasks = sorted({c.task for c in calls.calls})
    if task is None and len(tasks) > 1:
        raise BadInputError(f"{dataset} holds several tasks {tasks}; a pack serves one: pass --task")
    instruction = task or tasks[0]
    selected = [i for i, c in enumerate(calls.calls) if c.task == instruction]
    if not selected:
        raise BadInputError(f"{dataset} has no policy calls for task {instruction!r}; its tasks are {tasks}")
    state_dim = len(calls.calls[0].state)
    fingerprint = bundle.fingerprint()
    prior = _base_pack(base, storage_options, fingerprint, history_len, state_dim, bundle.family) if base else None
    if prior is not None:
        if profile is not None or preset is not None or ratios is not None:
            raise BadInputError("a new version keeps its base pack's ratios: drop --profile/--preset with --base")
        ratios, prof = Ratios(*prior.ratios), None
    else:
        ratios, prof = (ratios, None) if ratios is not None else ratios_from(profile, preset, fingerprint)
    notes = list(calls.notes)
    admitted = sorted({calls.calls[i].episode for i in selected})
    if prior is not None and admit == "thin":
        selected, admitted = _admit_thin(bundle, calls, selected, prior, max_new_episodes, notes)
    elif max_new_episodes is not None:
        admitted = admitted[:max_new_episodes]
        selected = [i for i in selected if calls.calls[i].episode in admitted]
    groups = groups_for(cfg.num_steps)
    entries = _xvla_entries if bundle.family == XVLA else _pi05_entries
    arrays, family_attrs = entries(bundle, calls, selected, ratios, groups, history_len, on_entry)
    if prior is not None:
        arrays = _merge(prior, arrays, notes)
    n = len(arrays["entries/episode"])
    if n >= 4:
        from builders.cluster import cluster_features

        labels, _, _ = cluster_features(arrays["entries/features"].reshape(n, -1).astype(np.float32), seed=0)
        arrays["entries/cluster"][:] = labels
    layout = ArmLayout.parse(arms, state_dim) if arms else (calls.layout or ArmLayout.default_for(state_dim))
    if not arms and calls.layout is None:
        notes.append(f"arms: {layout.spec} (the default for a {state_dim}-D state; pass --arms to say the layout)")
    layout = layout.with_active(arrays["entries/state"])
    if len(layout.arms) > 1 and layout.active is not None and len(layout.active) < len(layout.arms):
        notes.append(f"arms: {layout.spec}, the task moves arm(s) {list(layout.active)} only; retrieval compares those")
    retrieval = calibrate_fallback_cosine(arrays["entries/features"].reshape(n, -1), arrays["entries/episode"],
                                          arrays["entries/initial"])
    version = int(prior.attrs.get("version", 1)) + 1 if prior is not None else 1
    if prior is not None and prior.precision != cfg.dtype:
        notes.append(f"the base's entries were built in {prior.precision}, the new ones in {cfg.dtype}; the pack says {cfg.dtype}")
    attrs = {
        "retrieval": retrieval,
        "task": prior.task if prior is not None else _task_name(calls.task_name, instruction),
        "instructions": [instruction],
        "model_family": bundle.family, "model_fingerprint": fingerprint, "model_config": cfg.to_dict(),
        "model_source": bundle.source, "model_options": bundle.meta.get("load_options"),
        "lerobot_format": bundle.format.as_dict(),
        "precision": cfg.dtype,
        "rho_p": ratios.rho_p, "rho_n": ratios.rho_n, "groups": groups, "anchors": [g[0] for g in groups],
        "cameras": list(bundle.spec.cameras), "num_entries": n,
        "num_episodes": len({int(e) for e in arrays["entries/episode"]}),
        "regions": sorted({int(r) for r in arrays["entries/region"] if r >= 0}),
        "arm_layout": layout.to_dict(), **family_attrs,
        "tool_version": __version__, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source_dataset": str(dataset), "profile": _profile_summary(prof) if prior is None else prior.attrs.get("profile"),
        "version": version, "parent": prior.pack_id if prior is not None else None,
        "sources": (list(prior.attrs.get("sources", [])) if prior is not None else [])
                   + [{"dataset": str(dataset), "episodes": admitted}],
    }
    out = str(out)
    pack_writer.remove_stale_temporaries(out, storage_options)
    tmp = pack_writer.temporary_sibling(out)
    manifest = pack_writer.write_arrays(tmp, arrays, storage_options)
    size = pack_writer.stored_bytes(tmp, storage_options)
    pack_writer.finish(tmp, {**attrs, "manifest": manifest, "stored_bytes": size}, storage_options)
    pack_writer.replace(tmp, out, storage_options)
    return BuildSummary(out, attrs["task"], n, attrs["num_episodes"], ratios.rho_p, ratios.rho_n, fingerprint, size,
                        time.perf_counter() - t_start, version, layout.spec, notes, admitted, cfg.dtype)


def _common_columns(n: int, state_dim: int, history_len: int) -> dict[str, np.ndarray]:
    return {
        "entries/state": np.zeros((n, state_dim), np.float32),
        "entries/history": np.zeros((n, history_len, state_dim), np.float32),
        "entries/episode": np.zeros(n, np.int32), "entries/step": np.zeros(n, np.int32),
        "entries/frame": np.zeros(n, np.int32), "entries/region": np.zeros(n, np.int32),
        "entries/cluster": np.full(n, -1, np.int32), "entries/initial": np.zeros(n, bool),
        "entries/noise_seed": np.zeros(n, np.int64),
    }


def _fill_common(arrays: dict, j: int, calls, i: int, history_len: int) -> int:
    """Entry j's common columns from call i → its noise seed."""
    c = calls.calls[i]
    seed = entry_noise_seed(c.seed, c.call)
    arrays["entries/state"][j] = c.state
    arrays["entries/history"][j] = calls.history(i, history_len)
    arrays["entries/episode"][j], arrays["entries/step"][j] = c.episode, c.call
    arrays["entries/frame"][j], arrays["entries/region"][j] = c.frame, c.region
    arrays["entries/initial"][j] = c.call == 0
    arrays["entries/noise_seed"][j] = seed
    return seed


def _pi05_entries(bundle, calls, selected, ratios: Ratios, groups, history_len: int, on_entry):
    """π0.5: per call the SigLIP features at the retrieval layer, the prompt tokens, and the ranked masks
    of a dense denoise from the entry's seeded noise."""
    import torch

    from runtime.observation import Observation
    from runtime.policy import prepare_inputs

    cfg, model = bundle.cfg, bundle.model
    n, state_dim = len(selected), len(calls.calls[0].state)
    k = top_count(ratios.rho_n, cfg.expert.mlp_dim)
    cams, tok = len(bundle.spec.cameras), cfg.vision.tokens_per_image
    arrays = {
        "entries/features": np.zeros((n, cams, tok, cfg.vision.width), np.float16),
        "entries/img_masks": np.ones((n, cams), bool),
        "entries/tokens": np.zeros((n, cfg.tokenizer_max_length), np.int32),
        "entries/token_mask": np.zeros((n, cfg.tokenizer_max_length), bool),
        **_common_columns(n, state_dim, history_len),
        "masks/indices": np.zeros((n, cfg.expert.depth, len(groups), k), np.int32),
    }
    with torch.inference_mode():
        for j, i in enumerate(selected):
            c = calls.calls[i]
            inputs = prepare_inputs(bundle, [Observation(c.images, c.state, c.task)])
            prefix = model.prefill(*inputs.as_args(), want_feature=True)
            seed = _fill_common(arrays, j, calls, i, history_len)
            noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))
            masks = build_masks(expert_contributions(model, prefix, noise), ratios.rho_n, groups)
            arrays["entries/features"][j] = to_numpy(prefix.vit_feature[0].reshape(cams, tok, -1), np.float16)
            arrays["entries/img_masks"][j] = [bool(m[0]) for m in inputs.img_masks]
            arrays["entries/tokens"][j] = to_numpy(inputs.tokens[0])
            arrays["entries/token_mask"][j] = to_numpy(inputs.masks[0])
            arrays["masks/indices"][j] = to_numpy(torch.stack([torch.stack(g) for g in masks]), np.int32)
            if on_entry:
                on_entry(j, n)
    sizes = {"cameras": cams, "tokens_per_image": tok, "vision_width": cfg.vision.width,
             "prompt_len": cfg.tokenizer_max_length, "state_dim": state_dim, "history_len": history_len,
             "expert_layers": cfg.expert.depth, "groups": len(groups), "mask_k": k}
    return arrays, {"feature_layer": cfg.feature_layer, "mask_order": "rank", "sizes": sizes}


def _xvla_entries(bundle, calls, selected, ratios: Ratios, groups, history_len: int, on_entry):
    """X-VLA: per call Florence-2's context (its retrieval key and compact input), proprio and domain;
    a replay of the denoising loop from the entry's seeded noise rebuilds x̄, ȳ and the masks at deploy."""
    from runtime.family import runner_for
    from runtime.observation import Observation

    cfg, runner = bundle.cfg, runner_for(bundle)
    n, state_dim = len(selected), len(calls.calls[0].state)
    arrays: dict[str, np.ndarray] = {}
    vlm_rows = 0
    for j, i in enumerate(selected):
        c = calls.calls[i]
        front = runner.front(Observation(c.images, c.state, c.task))
        inputs, ctx = front.inputs
        if not arrays:  # the context's row count follows from the views and the prompt length
            vlm_rows, rows = ctx.vlm_features.shape[1], ctx.vlm_features.shape[1] + ctx.aux_visual_inputs.shape[1]
            arrays = {"entries/features": np.zeros((n, rows, cfg.projection_dim), np.float16),
                      "entries/proprio": np.zeros((n, cfg.dim_proprio), np.float32),
                      "entries/domain": np.zeros(n, np.int32), **_common_columns(n, state_dim, history_len)}
        _fill_common(arrays, j, calls, i, history_len)
        arrays["entries/features"][j] = front.key.reshape(-1, cfg.projection_dim).astype(np.float16)
        arrays["entries/proprio"][j] = to_numpy(inputs.proprio[0])
        arrays["entries/domain"][j] = int(inputs.domain_id[0])
        if on_entry:
            on_entry(j, n)
    sizes = {"cameras": len(bundle.spec.cameras), "context_rows": int(arrays["entries/features"].shape[1]),
             "vlm_rows": int(vlm_rows), "projection_dim": cfg.projection_dim, "proprio_dim": cfg.dim_proprio,
             "state_dim": state_dim, "history_len": history_len, "depth": cfg.depth, "groups": len(groups)}
    return arrays, {"domain_id": int(bundle.meta.get("domain_id", 0)), "sizes": sizes}


def _task_name(recorded: str | None, instruction: str) -> str:
    """The dataset's task name when it is a plain name (it becomes part of file names), else the instruction's slug."""
    from runtime.pack import safe_task_name

    return recorded if recorded and safe_task_name(recorded) else task_slug(instruction)


def task_slug(instruction: str) -> str:
    """A pack's task name from its instruction, for datasets that record none: 'Pick the cube!' → 'pick_the_cube'."""
    import re

    return re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")[:64] or "task"


def _base_pack(url: str, storage_options, fingerprint: str, history_len: int, state_dim: int, family: str):
    from runtime.pack import check_fingerprint, open_pack

    prior = open_pack(url, storage_options)
    try:
        check_fingerprint(prior, fingerprint, family)
    except CheckFailedError as exc:
        raise BadInputError(f"--base {url}: {exc}") from exc
    sizes = prior.attrs["sizes"]
    if (int(sizes["history_len"]), int(sizes["state_dim"])) != (history_len, state_dim):
        raise BadInputError(f"--base {url} holds {sizes['state_dim']}-D states with history {sizes['history_len']}, "
                            f"the dataset {state_dim}-D with {history_len}; build a new pack instead")
    return prior


def _merge(prior, arrays: dict[str, np.ndarray], notes: list[str]) -> dict[str, np.ndarray]:
    """The base pack's entries, then the new ones, with episode ids moved past the base's; new
    episodes without a recorded region take the region of the base start they look most like."""
    from runtime.retrieval import normalise_rows

    old = {name: prior.array(name) for name in prior.schema}
    new = dict(arrays)
    offset = int(old["entries/episode"].max()) + 1
    new["entries/episode"] = new["entries/episode"] + offset
    if len(new["entries/region"]) and np.all(new["entries/region"] < 0) and old["entries/initial"].any():
        starts = np.flatnonzero(old["entries/initial"])
        keys = normalise_rows(old["entries/features"][starts].reshape(len(starts), -1))
        query = normalise_rows(new["entries/features"].reshape(len(new["entries/features"]), -1))
        for e in np.unique(new["entries/episode"]):
            rows = np.flatnonzero(new["entries/episode"] == e)
            first = rows[np.argmin(new["entries/step"][rows])]
            new["entries/region"][rows] = old["entries/region"][starts[int(np.argmax(keys @ query[first]))]]
        notes.append("regions of the new episodes: those of the base pack's most similar starts")
    return {name: np.concatenate([old[name], new[name]]) for name in prior.schema}


def _admit_thin(bundle, calls, selected: list[int], prior, max_new: int | None, notes: list[str]):
    """Candidate episodes scored against the base pack by the share of their calls it covers thinly:
    the call was not served from a pack (a served recording knows), no entry reaches the pack's
    fallback cosine, or the nearest entry sits in a cluster under half the mean size. Episodes with
    most calls thin are admitted, the thinnest first."""
    import math

    from runtime.family import runner_for
    from runtime.observation import Observation
    from runtime.retrieval import normalise_rows

    runner = runner_for(bundle)
    keys = normalise_rows(prior.array("entries/features").reshape(prior.num_entries, -1))
    cluster = prior.array("entries/cluster")
    sizes = {int(c): int((cluster == c).sum()) for c in np.unique(cluster)}
    thin_under = max(2, math.ceil(0.5 * prior.num_entries / max(1, len(sizes))))
    thin: dict[int, list[bool]] = {}
    for i in selected:
        c = calls.calls[i]
        cos = keys @ normalise_rows(runner.front(Observation(c.images, c.state, c.task)).key[None])[0]
        best = int(np.argmax(cos))
        thin.setdefault(c.episode, []).append(c.hit is False or bool(cos[best] < prior.fallback_cosine)
                                              or sizes.get(int(cluster[best]), 0) < thin_under)
    share = {e: float(np.mean(v)) for e, v in thin.items()}
    ranked = sorted((e for e in share if share[e] > 0.5), key=lambda e: (-share[e], e))
    admitted = sorted(ranked[:max_new] if max_new is not None else ranked)
    covered = sorted(set(share) - set(ranked))
    if not admitted:
        raise NothingToAdmit(f"episodes {covered} add no coverage to {prior.pack_id}: it served or covers most of "
                             "their calls well")
    notes.append(f"admitted episodes {admitted} (most of their calls thinly covered)"
                 + (f"; {covered} are well covered" if covered else ""))
    return [i for i in selected if calls.calls[i].episode in admitted], admitted


def _profile_summary(prof: dict | None) -> dict | None:
    if prof is None:
        return None
    keep = ("rho_p", "rho_n", "coverage_p", "coverage_n", "targets", "model_fingerprint", "coverage_at_chosen")
    return {k: prof[k] for k in keep if k in prof}
