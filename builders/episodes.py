"""Reading recorded episodes back as policy calls, from any LeRobotDataset v3.

* Datasets rMuscle wrote (`rmuscle record`, `rmuscle serve --record`) mark each policy call
  (`rmuscle.call` ≥ 0) and carry the episode's outcome (`rmuscle.success`).
* Any other LeRobotDataset (lerobot-record, LeRobot's own API): a policy call every `call_every`
  frames (the checkpoint's `n_action_steps`), outcomes from `--success-episodes`/`--failed-episodes`
  or a boolean `success`/`next.success` column, else every episode counts; workspace regions from
  clustering the episodes' first frames. Image and video camera features both work (video decoded
  with pyav).

Cameras and state map to the checkpoint's `input_features` by name (`observation.images.<name>`,
`observation.state`), or through `camera_map` (dataset name → checkpoint name). A dataset that
does not fit is refused in one line naming the missing or mismatched keys and shapes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from builders.preflight import IMAGE_PREFIX, STATE, CallSource, dataset_info
from runtime.arrays import to_numpy
from runtime.dataset import open_dataset
from runtime.errors import BadInputError
from runtime.policy import padded_history
from runtime.retrieval import ArmLayout
from builders.metaworld_station import CAMERAS as METAWORLD_CAMERAS
from builders.workstation import CAMERAS as SYNTHETIC_CAMERAS, JOINTS_PER_ARM, WORKSTATION_LABELS

OUTCOME_COLUMNS = ("rmuscle.success", "success", "next.success")


@dataclass
class PolicyCall:
    episode: int
    frame: int  # frame index within the episode
    call: int  # policy-call index within the episode
    region: int
    seed: int
    success: bool | None  # the episode's outcome (None: not known)
    task: str
    images: dict[str, np.ndarray]  # checkpoint camera → uint8 [H, W, 3], native size
    state: np.ndarray  # [D]
    hit: bool | None = None  # a served recording: whether the call was served from a pack


@dataclass
class Calls:
    root: Path
    meta: dict  # meta/rmuscle.json (synthesised for other tools' datasets)
    calls: list[PolicyCall]
    cameras: tuple[str, ...] = ()  # checkpoint camera names, in the model's order
    layout: ArmLayout | None = None  # the recording's arm layout when it knows one
    notes: list[str] = field(default_factory=list)  # what was inferred (references, regions), for the CLI

    @property
    def task_name(self) -> str | None:
        return self.meta.get("settings", {}).get("task")

    def episodes(self) -> list[int]:
        return sorted({c.episode for c in self.calls})

    def history(self, i: int, length: int) -> np.ndarray:
        """States at the last `length` calls of call i's episode, oldest first ([L, D]), padded
        with the episode's first state."""
        c = self.calls[i]
        return padded_history([x.state for x in self.calls[: i + 1] if x.episode == c.episode], length)


def load_calls(root: Path, with_images: bool = True, spec=None, source: CallSource | None = None,
               call_every: int | None = None) -> Calls:
    """Every reference episode's policy calls. `spec` (the model's `ObservationSpec`) checks and maps
    cameras and state; `call_every` is the model's default for datasets without call marks."""
    root = Path(root)
    source = source or CallSource()
    ds = open_dataset(root)  # an interrupted write undone first: the metadata below is what LeRobot reads
    info = dataset_info(root)
    info.check_source(source)  # the cameras and episodes the options name exist
    meta = info.meta
    features = ds.meta.features
    marked = "rmuscle.call" in features
    _check_workstation(root, meta, spec, info.cameras,
                       int(features[STATE]["shape"][0]) if STATE in features else None)
    names = _camera_names(root, info.cameras, spec, source.camera_map)  # checkpoint camera → dataset camera
    cams = list(names)
    state_dim = int(features[STATE]["shape"][0]) if STATE in features else None
    if state_dim is None:
        raise BadInputError(f"{root} has no {STATE} feature; rMuscle needs the robot's joint state")
    if spec is not None and state_dim != spec.state_dim:
        raise BadInputError(f"{root} has {state_dim}-D {STATE}, the checkpoint expects {spec.state_dim}-D; "
                            "record with this robot's checkpoint")
    hf = ds.hf_dataset
    cols = ["episode_index", "frame_index", "task_index", STATE] + [c for c in OUTCOME_COLUMNS + (
        "rmuscle.call", "rmuscle.region", "rmuscle.episode_seed", "rmuscle.hit") if c in hf.column_names]
    table = hf.with_format("numpy", columns=cols)[:]
    col = {k: np.asarray(table[k]).reshape(len(table[k]), -1)[:, 0] for k in cols if k != STATE}
    episode, frame = col["episode_index"].astype(int), col["frame_index"].astype(int)
    notes: list[str] = [f"{key} left unread: {why}" for key, why in info.unread.items()]
    if marked:
        call = col["rmuscle.call"].astype(int)
    else:
        every = source.call_every or call_every or 1
        call = np.where(frame % every == 0, frame // every, -1)
        notes.append(f"policy calls every {every} frames (--call-every; the checkpoint's n_action_steps by default)")
    outcome, references = _outcomes(root, episode, col, source, notes)
    all_eps = sorted(set(episode.tolist()))
    without = [e for e in all_eps if not np.any((episode == e) & (call >= 0))]
    if without:
        raise BadInputError(f"{root}: episode(s) {without[:10]} hold no policy call (no frame with rmuscle.call >= 0); "
                            "re-record them or drop them from the dataset")
    keep = np.isin(episode, sorted(references))
    idx = np.flatnonzero((call >= 0) & keep)
    if len(idx) == 0:
        raise BadInputError(f"{root} holds no policy calls of a reference episode; record successful episodes or "
                            "pass --success-episodes")
    images = _images(ds, hf, idx, names, features) if with_images else {c: [None] * len(idx) for c in cams}
    tasks = {int(v): k for k, v in ds.meta.tasks["task_index"].items()}
    region = col["rmuscle.region"].astype(int) if "rmuscle.region" in col else np.full(len(episode), -1)
    seeds = col["rmuscle.episode_seed"].astype(int) if "rmuscle.episode_seed" in col else episode.copy()
    states = np.asarray(table[STATE], dtype=np.float32)
    hits = col.get("rmuscle.hit")
    calls = [PolicyCall(episode=int(episode[i]), frame=int(frame[i]), call=int(call[i]), region=int(region[i]),
                        seed=int(seeds[i]), success=outcome.get(int(episode[i])), task=tasks[int(col["task_index"][i])],
                        images={c: images[c][j] for c in cams}, state=states[i],
                        hit=bool(hits[i]) if hits is not None else None)
             for j, i in enumerate(idx)]
    if with_images and all(c.region < 0 for c in calls):
        _regions_by_clustering(calls, cams, notes)
    meta = meta or {"tool": "lerobot", "settings": {}}
    settings = meta.setdefault("settings", {})
    settings.setdefault("cameras", list(cams))
    layout = ArmLayout.parse(settings["arm_layout"], state_dim) if settings.get("arm_layout") else (
        ArmLayout.parse(",".join(["6+1"] * int(settings["arms"])), state_dim) if settings.get("arms") else None)
    return Calls(root, meta, calls, tuple(cams), layout, notes)


def _check_workstation(root: Path, meta: dict | None, spec, cameras: list[str], state_dim: int | None) -> None:
    """A dataset rMuscle recorded on one workstation, given to a model that takes another's robot: refused
    naming both (before the camera and state checks, whose hints would not help)."""
    settings = (meta or {}).get("settings", {})
    if spec is None or (meta or {}).get("tool") != "rmuscle" or "task" not in settings:
        return
    if set(spec.cameras) <= set(cameras) and spec.state_dim == state_dim:
        return
    where = settings.get("workstation", "synthetic")
    robots = {"synthetic": (set(SYNTHETIC_CAMERAS), {JOINTS_PER_ARM, 2 * JOINTS_PER_ARM}),
              "metaworld": (set(METAWORLD_CAMERAS), {4})}
    theirs = next((k for k, (cams, dims) in robots.items()
                   if k != where and set(spec.cameras) <= cams and spec.state_dim in dims), None)
    if theirs is None:
        return  # not another workstation's model: the camera and state checks say what differs
    raise BadInputError(f"{root} was recorded on {WORKSTATION_LABELS[where]} ({settings['task']}: {state_dim}-D state, "
                        f"cameras {', '.join(cameras)}), and the model takes {WORKSTATION_LABELS[theirs]}'s robot "
                        f"({spec.state_dim}-D states, cameras {', '.join(spec.cameras)}): use a model trained on "
                        f"{WORKSTATION_LABELS[where]}, or record this model's episodes with --workstation {theirs}")


def _camera_names(root: Path, have: list[str], spec, camera_map: dict[str, str]) -> dict[str, str]:
    """Checkpoint camera → dataset camera (`have`: the dataset's), in the model's order; refuses missing ones."""
    renamed = {camera_map.get(c, c): c for c in have}
    if spec is None:
        return {c: renamed[c] for c in sorted(renamed)}
    missing = [c for c in spec.cameras if c not in renamed]
    if missing:
        raise BadInputError(f"{root} lacks the checkpoint's cameras {missing} (it has {have}); pass --camera-map "
                            f"DATASET_CAMERA=CHECKPOINT_CAMERA, e.g. --camera-map {have[0] if have else 'front'}={missing[0]}")
    return {c: renamed[c] for c in spec.cameras}


def _outcomes(root: Path, episode: np.ndarray, col: dict, source: CallSource, notes: list[str]
              ) -> tuple[dict[int, bool | None], set[int]]:
    """Episode → outcome (True, False, None: not known), and the episodes that become references:
    the chosen ones, else the successful ones once any outcome is known, else all."""
    eps = sorted(set(episode.tolist()))
    if source.success_episodes is not None:
        notes.append(f"references: episodes {list(source.success_episodes)} (--success-episodes)")
        return {e: e in source.success_episodes for e in eps}, set(source.success_episodes)
    if source.failed_episodes is not None:
        notes.append(f"references: every episode but {list(source.failed_episodes)} (--failed-episodes)")
        return {e: e not in source.failed_episodes for e in eps}, set(eps) - set(source.failed_episodes)
    name = next((c for c in OUTCOME_COLUMNS if c in col), None)
    if name is None:
        notes.append(f"references: all {len(eps)} episodes (the dataset records no outcome; choose with "
                     "--success-episodes or --failed-episodes)")
        return {e: None for e in eps}, set(eps)
    values = col[name].astype(np.int64)
    out: dict[int, bool | None] = {}
    for e in eps:
        known = values[(episode == e) & (values >= 0)]  # rmuscle.success is -1 where no outcome was reported
        # rmuscle.success holds the outcome on every frame; success/next.success mark the frames it holds on
        out[e] = None if len(known) == 0 else bool(known[-1] > 0) if name == "rmuscle.success" else bool(known.max() > 0)
    if all(o is None for o in out.values()):
        notes.append(f"references: all {len(eps)} episodes (no outcome was reported; set them with `rmuscle label` "
                     "or choose with --success-episodes)")
        return out, set(eps)
    good = {e for e, o in out.items() if o}
    unknown = [e for e, o in out.items() if o is None]
    notes.append(f"references: the {len(good)} successful episode(s) of {len(eps)} ({name})"
                 + (f"; {len(unknown)} without an outcome left out (`rmuscle label` sets them)" if unknown else ""))
    return out, good


def _images(ds, hf, idx: np.ndarray, names: dict[str, str], features: dict) -> dict[str, list[np.ndarray]]:
    """uint8 [H, W, 3] frames of the selected rows: image columns read from the table, video decoded."""
    cams = list(names)
    images: dict[str, list] = {c: [] for c in cams}
    keys = {c: IMAGE_PREFIX + names[c] for c in cams}
    stills = [c for c in cams if features[keys[c]]["dtype"] == "image"]
    if stills:
        sel = hf.select(idx.tolist()).with_format("numpy", columns=[keys[c] for c in stills])
        for start in range(0, len(idx), 256):
            batch = sel[start : start + 256]
            for c in stills:
                images[c].extend(_hwc_uint8(x) for x in batch[keys[c]])
    videos = [c for c in cams if c not in stills]
    if videos:
        for i in idx:
            item = ds[int(i)]
            for c in videos:
                images[c].append(_hwc_uint8(to_numpy(item[keys[c]])))
    shapes = {c: {im.shape for im in images[c]} for c in cams}
    changed = {c: sorted(s) for c, s in shapes.items() if len(s) > 1}
    if changed:
        raise BadInputError(f"{ds.root}: camera frames change shape mid-dataset {changed}; record each camera at one size")
    return images


def _hwc_uint8(x: np.ndarray) -> np.ndarray:
    """A frame as LeRobot returns it (uint8 HWC from an image column, float [0, 1] CHW from video) → uint8 HWC."""
    x = np.asarray(x)
    if x.ndim == 3 and x.shape[0] == 3 and x.shape[-1] != 3:
        x = x.transpose(1, 2, 0)
    if x.dtype != np.uint8:
        x = np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(x)


def _regions_by_clustering(calls: list[PolicyCall], cams: list[str], notes: list[str], max_regions: int = 4) -> None:
    """Workspace regions for datasets that recorded none: k-means of each episode's first frame."""
    from builders.cluster import cluster_features, pooled_embedding

    eps = sorted({c.episode for c in calls})
    first = {e: next(c for c in calls if c.episode == e) for e in eps}
    if len(eps) < 3:
        labels = {e: 0 for e in eps}
        notes.append(f"regions: one ({len(eps)} episodes are too few to cluster)")
    else:
        x = np.stack([pooled_embedding([first[e].images[c] for c in cams]) for e in eps])
        found, k, _ = cluster_features(x, seed=0, k_max=min(max_regions, len(eps) - 1))
        labels = dict(zip(eps, (int(v) for v in found)))
        notes.append(f"regions: {k}, from clustering the episodes' first frames (none were recorded)")
    for c in calls:
        c.region = labels[c.episode]
