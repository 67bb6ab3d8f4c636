"""Checks that need no model: a dataset's layout, the episodes and cameras the options name, the arm layout,
and the model the dataset was recorded with. They read JSON files only (no torch, transformers or lerobot),
so a bad command line is refused before those imports' seconds; `builders.episodes` reads the calls
themselves once these have passed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from runtime.dataset import META_FILE, read_meta, unread_features
from runtime.errors import BadInputError
from runtime.sources import EMBEDDED, EMBEDDED_NAMES, location

IMAGE_PREFIX = "observation.images."
STATE = "observation.state"


@dataclass
class CallSource:
    """How to read policy calls out of a dataset that rMuscle did not write (and which episodes
    become references in any dataset)."""

    call_every: int | None = None  # frames between calls; None: the model's n_action_steps
    success_episodes: tuple[int, ...] | None = None
    failed_episodes: tuple[int, ...] | None = None
    camera_map: dict[str, str] = field(default_factory=dict)  # dataset camera → checkpoint camera

    def __post_init__(self) -> None:
        if self.success_episodes is not None and self.failed_episodes is not None:
            raise BadInputError("--success-episodes and --failed-episodes exclude each other; pick one")
        if self.call_every is not None and self.call_every < 1:
            raise BadInputError(f"--call-every must be at least 1, got {self.call_every}")


def parse_episode_list(text: str | None, option: str) -> tuple[int, ...] | None:
    """'0,2,5' or '0-3,7' → (0, 2, 5) / (0, 1, 2, 3, 7)."""
    if text is None:
        return None
    out: list[int] = []
    try:
        for part in text.replace(" ", "").split(","):
            lo, _, hi = part.partition("-")
            out += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    except ValueError:
        raise BadInputError(f"{option} takes episode indices like 0,2,5 or 0-3, got {text!r}") from None
    if any(e < 0 for e in out):
        raise BadInputError(f"{option}: episode indices are 0 or more, got {text!r}")
    return tuple(sorted(set(out)))


def parse_camera_map(items: list[str] | None, left: str = "DATASET_CAMERA") -> dict[str, str]:
    """['front=cam_high', 'observation.images.wrist=observation.images.cam_wrist'] → {'front': 'cam_high', …}."""
    out = {}
    for item in items or []:
        src, sep, dst = item.partition("=")
        if not sep or not src or not dst:
            raise BadInputError(f"--camera-map takes {left}=CHECKPOINT_CAMERA, got {item!r}")
        out[src.removeprefix(IMAGE_PREFIX)] = dst.removeprefix(IMAGE_PREFIX)
    return out


@dataclass
class DatasetInfo:
    """A LeRobotDataset's metadata: meta/info.json, and meta/rmuscle.json when rMuscle recorded it."""

    root: Path
    info: dict
    meta: dict | None

    @property
    def cameras(self) -> list[str]:
        """Its colour cameras (a LeRobot 0.6 depth video is no camera a checkpoint takes: `unread`)."""
        unread = self.unread
        return [k.removeprefix(IMAGE_PREFIX) for k, f in self.info.get("features", {}).items()
                if k.startswith(IMAGE_PREFIX) and f.get("dtype") in ("image", "video") and k not in unread]

    @property
    def unread(self) -> dict[str, str]:
        """LeRobot 0.6 features rMuscle leaves unread, with why (runtime.dataset.unread_features)."""
        return unread_features(self.info.get("features", {}))

    @property
    def state_dim(self) -> int | None:
        f = self.info.get("features", {}).get(STATE)
        return int(f["shape"][0]) if f and f.get("shape") else None

    @property
    def episodes(self) -> int:
        return int(self.info.get("total_episodes", 0))

    def check_episodes(self, chosen: tuple[int, ...] | None, option: str) -> None:
        absent = [e for e in chosen or () if e >= self.episodes]
        if absent:
            held = f"0..{self.episodes - 1}" if self.episodes else "none"
            raise BadInputError(f"{option} names episode(s) {absent} that {self.root} does not hold (it has {held})")

    def check_source(self, source: CallSource) -> None:
        """The episodes and cameras a CallSource names exist in this dataset."""
        unknown = sorted(set(source.camera_map) - set(self.cameras))
        if unknown:
            raise BadInputError(f"--camera-map names dataset cameras {unknown} that {self.root} lacks "
                                f"(it has {self.cameras})")
        self.check_episodes(source.success_episodes, "--success-episodes")
        self.check_episodes(source.failed_episodes, "--failed-episodes")

    def check_arms(self, arms: str | None) -> None:
        if arms is not None and self.state_dim is not None:
            from runtime.retrieval import ArmLayout

            ArmLayout.parse(arms, self.state_dim)

    def choose_model(self, model: str | None, config: str | None, tokenizer: str | Path | None,
                     lerobot_version: str | None = None) -> ModelChoice:
        return choose_model(model, config, tokenizer, self.recorded_model(), str(self.root),
                            lerobot_version=lerobot_version)

    def recorded_model(self) -> dict | None:
        """The model rMuscle recorded this dataset with ({"model", "config", "tokenizer", "model_fingerprint"}),
        or None: another tool's dataset, or episodes of the scripted expert or of a remote server."""
        if self.meta is None:
            return None
        s = self.meta.get("settings", {})
        if self.meta.get("kind") == "served":
            model = s.get("model")
        else:
            policy = s.get("policy", "expert")
            model = None if policy == "expert" or str(policy).startswith(("ws://", "wss://")) else policy
        if not model:
            return None
        return {"model": str(model), "config": s.get("config"), "tokenizer": s.get("tokenizer"),
                "lerobot_version": s.get("lerobot_version"), "model_fingerprint": s.get("model_fingerprint")}


def dataset_info(root: Path) -> DatasetInfo:
    root = Path(root)
    f = root / "meta" / "info.json"
    if not f.is_file():
        raise BadInputError(f"{root} is not a LeRobotDataset (no meta/info.json); record one with `lerobot-record`, "
                            "`rmuscle serve --record` or `rmuscle record`")
    try:
        info = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInputError(f"{f} is not valid JSON ({exc}); restore it or re-record the dataset") from exc
    return DatasetInfo(root, info, read_meta(root))


@dataclass
class ModelChoice:
    """The model a command runs on a dataset, and the one line that says why (None: nothing to say)."""

    model: str
    config: str | None
    tokenizer: str | None
    said: str | None
    recorded: dict | None  # the dataset's recorded model, if it names one
    lerobot_version: str | None = None  # `--lerobot-version` (or the recorded one): settles an undecidable checkpoint


def choose_model(model: str | None, config: str | None, tokenizer: str | Path | None, recorded: dict | None,
                 origin: str, verb: str = "recorded", lerobot_version: str | None = None) -> ModelChoice:
    """`--model` when given, else the model that `verb` (recorded, built) `origin` (a dataset, a pack), else the
    embedded policy; said.

    A recorded checkpoint that is not here is refused naming it; a `--model` other than the recorded one is
    run (on a dataset, its references are recomputed by it), and said."""
    tok = str(tokenizer) if tokenizer is not None else None
    if model is not None:
        said = None
        if recorded is not None and location(model) != location(recorded["model"]):
            said = f"{origin} was {verb} by model {recorded['model']}; running --model {model} instead"
        return ModelChoice(model, config, tok, said, recorded, lerobot_version)
    if recorded is None:
        return ModelChoice(EMBEDDED, config, tok, f"model: {EMBEDDED} (the default; {origin} names no model it was "
                                                  f"{verb} by; pass --model to choose)", None, lerobot_version)
    name = recorded["model"]
    if name not in EMBEDDED_NAMES and not Path(name).is_dir():
        raise BadInputError(f"{origin} was {verb} by model {name}, which is not here; pass --model CHECKPOINT_DIR "
                            "(that checkpoint, or another to run instead)")
    if name not in EMBEDDED_NAMES:  # a checkpoint: the options it was loaded with, unless given again
        config = config if config is not None else recorded.get("config")
        tok = tok if tok is not None else recorded.get("tokenizer")
        lerobot_version = lerobot_version if lerobot_version is not None else recorded.get("lerobot_version")
    return ModelChoice(name, config, tok, f"model: {name} ({verb} {origin}; pass --model to choose another)", recorded,
                       lerobot_version)


def pack_model(model: str | None, config: str | None, tokenizer: str | Path | None, attrs: dict, url: str,
               lerobot_version: str | None = None) -> ModelChoice:
    """The model to check a pack against: `--model`, else the one that built it (its `model_source`)."""
    built = attrs.get("model_source")
    opts = attrs.get("model_options") or {}
    recorded = {"model": str(built), "config": opts.get("config"), "tokenizer": opts.get("tokenizer"),
                "lerobot_version": opts.get("lerobot_version"),
                "model_fingerprint": attrs.get("model_fingerprint")} if built else None
    return choose_model(model, config, tokenizer, recorded, url, verb="built", lerobot_version=lerobot_version)


__all__ = ["CallSource", "DatasetInfo", "IMAGE_PREFIX", "META_FILE", "ModelChoice", "STATE", "choose_model",
           "dataset_info", "parse_camera_map", "parse_episode_list"]
