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
from runtime import pack_schema as col
from runtime.pack import entry_noise_seed
from runtime.ratios import PRESETS, Ratios, groups_for
from runtime.errors import BadInputError, CheckFailedError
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
    arrays, family_attrs = _entries(bundle, calls, selected, ratios, groups, history_len, on_entry)
    if prior is not None:
        arrays = _merge(prior, arrays, notes)
    n = len(arrays[col.EPISODE])
    if n >= 4:
        from builders.cluster import cluster_features

        labels, _, _ = cluster_features(arrays[col.FEATURES].reshape(n, -1).astype(np.float32), seed=0)
        arrays[col.CLUSTER][:] = labels
    layout = ArmLayout.parse(arms, state_dim) if arms else (calls.layout or ArmLayout.default_for(state_dim))
    if not arms and calls.layout is None:
        notes.append(f"arms: {layout.spec} (the default for a {state_dim}-D state; pass --arms to say the layout)")
    layout = layout.with_active(arrays[col.STATE])
    if len(layout.arms) > 1 and layout.active is not None and len(layout.active) < len(layout.arms):
        notes.append(f"arms: {layout.spec}, the task moves arm(s) {list(layout.active)} only; retrieval compares those")
    retrieval = calibrate_fallback_cosine(arrays[col.FEATURES].reshape(n, -1), arrays[col.EPISODE],
                                          arrays[col.INITIAL])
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
        "num_episodes": len({int(e) for e in arrays[col.EPISODE]}),
        "regions": sorted({int(r) for r in arrays[col.REGION] if r >= 0}),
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


def _entries(bundle, calls, selected, ratios: Ratios, groups, history_len: int, on_entry):
    """The selected calls as pack columns, in the family's schema: each call's own columns from the family's runner
    (π0.5: SigLIP features, prompt tokens, masks of a dense denoise from the entry's seeded noise; X-VLA:
    Florence-2's context, proprio, domain), then the columns every family stores → (arrays, the family's attrs)."""
    from runtime.family import runner_for
    from runtime.observation import Observation

    runner, schema = runner_for(bundle), bundle.family_spec.pack_schema
    n, state_dim = len(selected), len(calls.calls[0].state)
    sizes = {"N": n, "state_dim": state_dim, "history_len": history_len}
    arrays = {name: np.zeros(tuple(sizes[d] for d in dims), dtype) for name, (dtype, dims) in col.COMMON_COLUMNS.items()}
    arrays[col.CLUSTER][:] = -1  # set by clustering once every entry is in
    for j, i in enumerate(selected):
        c = calls.calls[i]
        seed = entry_noise_seed(c.seed, c.call)
        row = runner.pack_entry(Observation(c.images, c.state, c.task), seed, ratios, groups)
        for name, v in row.items():
            if name not in arrays:  # the family's columns take their shapes from the first entry (X-VLA's context)
                arrays[name] = np.zeros((n, *np.shape(v)), schema[name][0])
            arrays[name][j] = v
        arrays[col.STATE][j], arrays[col.HISTORY][j] = c.state, calls.history(i, history_len)
        arrays[col.EPISODE][j], arrays[col.STEP][j] = c.episode, c.call
        arrays[col.FRAME][j], arrays[col.REGION][j] = c.frame, c.region
        arrays[col.INITIAL][j], arrays[col.NOISE_SEED][j] = c.call == 0, seed
        if on_entry:
            on_entry(j, n)
    attrs = runner.pack_attrs(arrays, groups, ratios)
    attrs["sizes"] |= {"state_dim": state_dim, "history_len": history_len}
    return {name: arrays[name] for name in schema}, attrs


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
    offset = int(old[col.EPISODE].max()) + 1
    new[col.EPISODE] = new[col.EPISODE] + offset
    if len(new[col.REGION]) and np.all(new[col.REGION] < 0) and old[col.INITIAL].any():
        starts = np.flatnonzero(old[col.INITIAL])
        keys = normalise_rows(old[col.FEATURES][starts].reshape(len(starts), -1))
        query = normalise_rows(new[col.FEATURES].reshape(len(new[col.FEATURES]), -1))
        for e in np.unique(new[col.EPISODE]):
            rows = np.flatnonzero(new[col.EPISODE] == e)
            first = rows[np.argmin(new[col.STEP][rows])]
            new[col.REGION][rows] = old[col.REGION][starts[int(np.argmax(keys @ query[first]))]]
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
    keys = normalise_rows(prior.array(col.FEATURES).reshape(prior.num_entries, -1))
    cluster = prior.array(col.CLUSTER)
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


def build_pack_unit(cache: dict, dataset: str, out: str, model: str, dtype: str, config: str | None = None,
                    tokenizer: str | None = None, lerobot_version: str | None = None, profile: str | None = None,
                    preset: str | None = None, task: str | None = None, storage_options: dict | None = None,
                    source: dict | None = None, arms: str | None = None, base: str | None = None, admit: str = "all",
                    max_new_episodes: int | None = None, overwrite: bool = False) -> dict:
    """`build_pack` as a unit (builders/units.py): the model loads once per worker; `dtype` is the driver's
    resolved precision (never "auto": every node builds in the same one) → the summary and the pack's digest."""
    from builders.units import worker_bundle
    from runtime.pack import open_pack

    bundle = worker_bundle(cache, model, dtype, config, tokenizer, lerobot_version)
    src = source or {}
    call_source = CallSource(src.get("call_every"), *(tuple(src[k]) if src.get(k) is not None else None
                                                     for k in ("success_episodes", "failed_episodes")),
                             dict(src.get("camera_map") or {}))
    summary = build_pack(Path(dataset), out, bundle, Path(profile) if profile else None, preset, task, storage_options,
                         source=call_source, arms=arms, base=base, admit=admit, max_new_episodes=max_new_episodes,
                         overwrite=overwrite)
    return {**summary.as_dict(), "content": open_pack(out, storage_options).content_digest()}
