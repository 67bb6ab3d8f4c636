"""GR00T N1.6's state, action and language processing, read from the files Isaac-GR00T saves beside its weights.

- `processor_config.json`: `processor_kwargs` holds, per embodiment tag, the modality configs (the state's and the
  action's joint groups in order, which groups are mean/std-normalised or sin/cos-encoded, each action group's
  representation), the normalisation switches (`use_percentiles`, `clip_outliers`, `apply_sincos_state_encoding`,
  `use_relative_action`, `formalize_language`) and the padded sizes (`max_state_dim`, `max_action_dim`).
- `statistics.json`: per embodiment, modality (`state`, `action`, `relative_action`) and joint group: `min`, `max`,
  `mean`, `std`, `q01`, `q99`.
- `embodiment_id.json` (optional): embodiment tag → the index of the action head's per-embodiment layers; Isaac-GR00T's
  pre-registered tags fill in the ones it leaves out.

State: each group min-max mapped to [-1, 1] (q01/q99 with `use_percentiles`; a group dimension whose bounds coincide
maps to 0; clipped with `clip_outliers`), mean/std-normalised (a zero std passes the value through) or sin/cos
encoded, concatenated in the config's order and zero-padded to `max_state_dim`. Actions: the model's rows cut to the
config's horizon and each group's width, clipped to [-1, 1] and mapped back (or un-mean/std'ed); a relative joint
group adds the call's state of its reference group. Relative end-effector groups (pose composition) are refused.
Language: lower-cased with punctuation removed when `formalize_language` is on.

No torch: a checkpoint's processing files are checked before any tensor library loads.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import CheckpointError

CONFIG_FILE, STATISTICS_FILE, EMBODIMENT_FILE = "processor_config.json", "statistics.json", "embodiment_id.json"
# Isaac-GR00T's pre-registered embodiment tags → projector index (its processing_gr00t_n1d6.py)
PREREGISTERED = {"robocasa_panda_omron": 13, "gr1": 20, "behavior_r1_pro": 24, "unitree_g1": 8, "libero_panda": 2,
                 "oxe_google": 0, "oxe_widowx": 1, "oxe_droid": 16, "new_embodiment": 10}


@dataclass(frozen=True)
class Group:
    """One joint group of a state or an action: how it is normalised, and with which bounds."""

    name: str
    dim: int
    kind: str  # "minmax" | "meanstd" | "sincos"
    low: np.ndarray  # [dim] min (q01 with use_percentiles)
    high: np.ndarray  # [dim] max (q99)
    mean: np.ndarray
    std: np.ndarray
    relative_to: str | None = None  # an action group's reference state group, when relative


@dataclass(frozen=True)
class Embodiment:
    tag: str
    index: int  # the action head's per-embodiment layers
    state: tuple[Group, ...]
    action: tuple[Group, ...]
    horizon: int  # action rows the robot executes
    video: tuple[str, ...]  # camera keys, in the order the VLM sees them

    @property
    def state_dim(self) -> int:
        return sum(g.dim for g in self.state)

    @property
    def action_dim(self) -> int:
        return sum(g.dim for g in self.action)


def read_json(path: Path, what: str):
    """A GR00T checkpoint's JSON file, or a one-line refusal: missing (naming `what` it holds) or not valid JSON."""
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: a GR00T N1.6 checkpoint keeps its {what} there "
                              "(Isaac-GR00T's save_pretrained writes it beside the weights)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is not valid JSON ({exc}); re-export the checkpoint") from exc


def _vec(stats: dict, key: str, where: str, dim: int | None = None) -> np.ndarray:
    if key not in stats:
        raise CheckpointError(f"{where} has no {key!r}; re-export the checkpoint's statistics")
    v = np.asarray(stats[key], dtype=np.float64)
    if v.ndim != 1 or (dim is not None and v.shape[0] != dim):
        raise CheckpointError(f"{where}[{key!r}] has shape {list(v.shape)}, not [{dim if dim else 'D'}]; "
                              "re-export the checkpoint's statistics")
    return v


class GrootProcessor:
    """Every embodiment of one checkpoint, and the switches they share."""

    def __init__(self, embodiments: dict[str, Embodiment], max_state_dim: int, max_action_dim: int,
                 clip_outliers: bool, formalize_language: bool, kwargs: dict | None = None):
        self.embodiments = embodiments
        self.kwargs = kwargs or {}  # processor_config.json's processor_kwargs, as read (its image settings included)
        self.max_state_dim, self.max_action_dim = max_state_dim, max_action_dim
        self.clip_outliers, self.formalize_language = clip_outliers, formalize_language

    @classmethod
    def from_dir(cls, path: str | Path) -> GrootProcessor:
        path = Path(path)
        conf = read_json(path / CONFIG_FILE, "processing config")
        kw = conf.get("processor_kwargs") if isinstance(conf, dict) else None
        if not isinstance(kw, dict) or not isinstance(kw.get("modality_configs"), dict):
            raise CheckpointError(f"{path / CONFIG_FILE} has no processor_kwargs.modality_configs; it is not "
                                  "Isaac-GR00T's processor config")
        stats = read_json(path / STATISTICS_FILE, "normalisation statistics")
        ids = dict(PREREGISTERED)
        if (path / EMBODIMENT_FILE).is_file():
            ids.update(read_json(path / EMBODIMENT_FILE, "embodiment ids"))
        percentiles, sincos = bool(kw.get("use_percentiles", False)), bool(kw.get("apply_sincos_state_encoding", False))
        relative = bool(kw.get("use_relative_action", False))
        max_state, max_action = int(kw.get("max_state_dim", 29)), int(kw.get("max_action_dim", 29))
        embodiments = {}
        for tag, modalities in kw["modality_configs"].items():
            if tag not in stats:
                raise CheckpointError(f"{path / STATISTICS_FILE} has no statistics for embodiment {tag!r}, which "
                                      f"{CONFIG_FILE} configures; re-export the checkpoint")
            if tag not in ids:
                raise CheckpointError(f"embodiment {tag!r} has no projector index in {path / EMBODIMENT_FILE}; "
                                      "re-export the checkpoint")
            emb = _embodiment(tag, int(ids[tag]), modalities, stats[tag], percentiles, sincos, relative,
                              f"{path / STATISTICS_FILE}[{tag!r}]")
            width = sum(2 * g.dim if g.kind == "sincos" else g.dim for g in emb.state)  # the model's state row
            if width > max_state or emb.action_dim > max_action:
                raise CheckpointError(f"embodiment {tag!r}: a {width}-wide state row or {emb.action_dim}-D actions "
                                      f"exceed max_state_dim {max_state} / max_action_dim {max_action}")
            embodiments[tag] = emb
        return cls(embodiments, max_state, max_action, bool(kw.get("clip_outliers", True)),
                   bool(kw.get("formalize_language", True)), kw)

    def embodiment(self, tag: str) -> Embodiment:
        if tag not in self.embodiments:
            raise CheckpointError(f"embodiment {tag!r} is not one this checkpoint was trained for "
                                  f"({', '.join(sorted(self.embodiments))}); pass one of those")
        return self.embodiments[tag]

    def prompt(self, text: str) -> str:
        """The instruction as the model was trained on it."""
        return re.sub(r"[^\w\s]", "", text.lower()) if self.formalize_language else text

    def split_state(self, tag: str, flat: np.ndarray) -> dict[str, np.ndarray]:
        """A robot's flat state vector → its joint groups, in the config's order."""
        emb = self.embodiment(tag)
        flat = np.asarray(flat, dtype=np.float64).reshape(-1)
        if flat.shape[0] != emb.state_dim:
            raise CheckpointError(f"embodiment {tag!r} takes a {emb.state_dim}-D state "
                                  f"({', '.join(f'{g.name} {g.dim}' for g in emb.state)}), not {flat.shape[0]}-D")
        cuts = np.cumsum([0, *(g.dim for g in emb.state)])
        return {g.name: flat[a:b] for g, a, b in zip(emb.state, cuts[:-1], cuts[1:])}

    def state(self, tag: str, groups: dict[str, np.ndarray]) -> np.ndarray:
        """Raw joint groups → the model's state row [max_state_dim] (float32)."""
        emb = self.embodiment(tag)
        parts = []
        for g in emb.state:
            if g.name not in groups:
                raise CheckpointError(f"embodiment {tag!r}'s state has no group {g.name!r}")
            v = np.asarray(groups[g.name], dtype=np.float64)
            if g.kind == "sincos":
                parts.append(np.concatenate([np.sin(v), np.cos(v)], -1))
            elif g.kind == "meanstd":
                parts.append(_meanstd(v, g))
            else:
                n = _minmax(v, g)
                parts.append(np.clip(n, -1.0, 1.0) if self.clip_outliers else n)
        row = np.concatenate(parts, -1)
        return np.pad(row, (0, self.max_state_dim - row.shape[-1])).astype(np.float32)

    def actions(self, tag: str, out: np.ndarray, state: dict[str, np.ndarray]) -> np.ndarray:
        """The model's actions [rows, max_action_dim] → the robot's [horizon, action_dim]: unnormalised per group,
        relative joint groups made absolute from the call's raw `state` groups."""
        emb = self.embodiment(tag)
        out = np.asarray(out, dtype=np.float64)
        if out.ndim != 2 or out.shape[0] < emb.horizon or out.shape[1] < emb.action_dim:
            raise CheckpointError(f"embodiment {tag!r} needs at least [{emb.horizon}, {emb.action_dim}] actions, "
                                  f"the model gave {list(out.shape)}")
        rows, parts, at = out[:emb.horizon], [], 0
        for g in emb.action:
            v = rows[:, at:at + g.dim]
            at += g.dim
            v = _un_meanstd(v, g) if g.kind == "meanstd" else (np.clip(v, -1.0, 1.0) + 1.0) / 2.0 * (g.high - g.low) + g.low
            if g.relative_to is not None:
                ref = np.asarray(state[g.relative_to], dtype=np.float64).reshape(-1, g.dim)[-1]
                v = v + ref
            parts.append(v)
        return np.concatenate(parts, -1).astype(np.float32)


def action_targets(processor: GrootProcessor, tag: str, actions: np.ndarray, state: dict[str, np.ndarray]) -> np.ndarray:
    """`GrootProcessor.actions`' inverse, for training: the robot's actions [horizon, action_dim] → the model's rows
    [horizon, max_action_dim] (relative groups taken from the call's raw state, normalised, clipped, zero-padded)."""
    emb = processor.embodiment(tag)
    actions = np.asarray(actions, dtype=np.float64)
    parts, at = [], 0
    for g in emb.action:
        v = actions[..., at:at + g.dim]
        at += g.dim
        if g.relative_to is not None:
            v = v - np.asarray(state[g.relative_to], dtype=np.float64).reshape(-1, g.dim)[-1]
        parts.append(_meanstd(v, g) if g.kind == "meanstd" else np.clip(_minmax(v, g), -1.0, 1.0))
    row = np.concatenate(parts, -1)
    pad = np.zeros((*row.shape[:-1], processor.max_action_dim - row.shape[-1]))
    return np.concatenate([row, pad], -1).astype(np.float32)


def _minmax(v: np.ndarray, g: Group) -> np.ndarray:
    out = np.zeros_like(v)
    live = ~np.isclose(g.high, g.low)
    out[..., live] = 2 * (v[..., live] - g.low[live]) / (g.high[live] - g.low[live]) - 1
    return out


def _meanstd(v: np.ndarray, g: Group) -> np.ndarray:
    live = g.std != 0
    return np.where(live, (v - g.mean) / np.where(live, g.std, 1.0), v)


def _un_meanstd(v: np.ndarray, g: Group) -> np.ndarray:
    live = g.std != 0
    return np.where(live, v * g.std + g.mean, v)


def _embodiment(tag: str, index: int, modalities: dict, stats: dict, percentiles: bool, sincos: bool, relative: bool,
                where: str) -> Embodiment:
    def groups(modality: str) -> tuple[Group, ...]:
        mc = modalities.get(modality)
        if not isinstance(mc, dict) or not mc.get("modality_keys"):
            raise CheckpointError(f"embodiment {tag!r} configures no {modality} groups; re-export the checkpoint")
        if modality == "state" and len(mc.get("delta_indices") or [0]) != 1:
            raise CheckpointError(f"embodiment {tag!r} takes {len(mc['delta_indices'])} past states; rMuscle's "
                                  "GR00T takes the current one only")
        mean_std = set(mc.get("mean_std_embedding_keys") or ())
        sin_cos = set(mc.get("sin_cos_embedding_keys") or ()) if sincos and modality == "state" else set()
        configs = mc.get("action_configs") or [None] * len(mc["modality_keys"])
        out = []
        for name, ac in zip(mc["modality_keys"], configs):
            rel = None
            if modality == "action" and relative and ac and ac.get("rep") == "RELATIVE":
                if ac.get("type") != "NON_EEF":
                    raise CheckpointError(f"embodiment {tag!r}'s action group {name!r} is a relative end-effector "
                                          "pose; rMuscle makes relative joint groups absolute only")
                rel = ac.get("state_key") or name
            source = "relative_action" if rel else modality
            s = (stats.get(source) or {}).get(name)
            if not isinstance(s, dict):
                raise CheckpointError(f"{where} has no {source} statistics for group {name!r}; re-export the checkpoint")
            at = f"{where}[{source!r}][{name!r}]"
            low = _vec(s, "q01" if percentiles else "min", at)
            dim = low.shape[0]
            kind = "sincos" if name in sin_cos else "meanstd" if name in mean_std else "minmax"
            out.append(Group(name, dim, kind, low, _vec(s, "q99" if percentiles else "max", at, dim),
                             _vec(s, "mean", at, dim), _vec(s, "std", at, dim), rel))
        return tuple(out)

    state, action = groups("state"), groups("action")
    names = {g.name: g.dim for g in state}
    for g in action:
        if g.relative_to is not None and names.get(g.relative_to) != g.dim:
            raise CheckpointError(f"embodiment {tag!r}'s relative action group {g.name!r} needs a {g.dim}-D state "
                                  f"group {g.relative_to!r}; the state has {names.get(g.relative_to)}")
    video = tuple((modalities.get("video") or {}).get("modality_keys") or ())
    return Embodiment(tag, index, state, action, len(modalities["action"].get("delta_indices") or []) or 1, video)
