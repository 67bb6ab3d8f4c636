"""`rmuscle record`: episodes on the workstation into a LeRobotDataset (v3), with LeRobot's API.

Per frame: every camera image, `observation.state`, `action`, the task text, and rMuscle's
columns — `rmuscle.call` (policy-call index within the episode, -1 between calls),
`rmuscle.region`, `rmuscle.episode_seed`, `rmuscle.success` (the episode's outcome).
`meta/rmuscle.json` records how the dataset was made, so `--resume` and `cluster --fill`
continue with the same settings.

Crash safety: each episode is written by reopening the dataset, saving the episode and
finalising (LeRobot writes parquet footers only on finalize), so a run killed mid-episode
loses at most that episode, and `--resume` continues after the last finished one.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from builders.rollout import Actor, Episode, ExpertActor, PolicyActor, run_episode
from builders.workstation import JOINTS_PER_ARM, REGIONS, WORKSTATIONS, station_config
from runtime import __version__, dataset
from runtime.dataset import META_FILE
from runtime.errors import BadInputError
from runtime.policy import EMBEDDED_CAMERAS

RMUSCLE_COLUMNS = ("rmuscle.call", "rmuscle.region", "rmuscle.episode_seed", "rmuscle.success")


# What `record` uses where an option is left out, per workstation: the embedded policy's cameras and size
# on the synthetic one, LeRobot's Meta-World camera at a small size there.
RECORD_DEFAULTS = {
    "synthetic": {"image_size": 56, "cameras": EMBEDDED_CAMERAS, "fps": 10},
    "metaworld": {"image_size": 84, "cameras": ("corner2",), "fps": 80},
}
ARM_LAYOUTS = {"metaworld": "3+1"}  # end-effector xyz + gripper; the synthetic robot's follows from --arms


@dataclass
class RecordSettings:
    task: str
    policy: str = "expert"
    episodes_per_region: int = 2
    regions: int = 4
    seed: int = 0
    arms: int = 2
    image_size: int | None = None  # None: the workstation's default (RECORD_DEFAULTS)
    cameras: tuple[str, ...] | None = None
    n_action_steps: int = 10
    fps: int | None = None
    max_steps: int | None = None  # None: the station's episode budget (220 synthetic, 500 Meta-World)
    region_list: list[int] | None = None  # explicit regions (cluster --fill); else range(regions)
    config: str | None = None  # a checkpoint policy's named sizes and tokenizer (--config, --tokenizer)
    tokenizer: str | None = None
    lerobot_version: str | None = None  # --lerobot-version, for a checkpoint whose files cannot tell
    dtype: str | None = None  # a model policy's precision (runtime.precision); not part of the recipe
    tool_version: str = __version__
    workstation: str = "synthetic"  # synthetic | metaworld
    arm_layout: str | None = None  # the state's arm layout where --arms does not say it (Meta-World: 3+1)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.workstation not in WORKSTATIONS:
            raise BadInputError(f"unknown workstation {self.workstation!r}; choose one of {', '.join(WORKSTATIONS)}")
        for k, v in RECORD_DEFAULTS[self.workstation].items():
            if getattr(self, k) is None:
                setattr(self, k, v)
        self.cameras = tuple(self.cameras)
        if self.workstation != "synthetic":
            self.arms = 1
            self.arm_layout = ARM_LAYOUTS[self.workstation]
        st = self.station()  # checks the task, cameras and sizes
        self.task, self.max_steps = st.task, st.max_steps
        if self.episodes_per_region < 1:
            raise BadInputError(f"--episodes-per-region must be at least 1, got {self.episodes_per_region}")
        if not 1 <= self.regions <= st.regions:
            raise BadInputError(f"--regions must be in 1..{st.regions} for {self.task}, got {self.regions}")
        if self.region_list is not None and not set(self.region_list) <= set(range(st.regions)):
            raise BadInputError(f"regions {sorted(self.region_list)} are not all in 0..{st.regions - 1} for {self.task}")

    @property
    def runs_model(self) -> bool:
        """The policy is a model run here (the embedded one or a checkpoint), not the expert or a server."""
        return self.policy != "expert" and not self.policy.startswith(("ws://", "wss://"))

    def station(self):
        return station_config(self.workstation, self.task, arms=self.arms, image_size=self.image_size,
                              cameras=self.cameras, max_steps=self.max_steps)

    def plan(self) -> list[tuple[int, int]]:
        """(region, episode seed) for every episode, in recording order (region-interleaved)."""
        regions = self.region_list if self.region_list is not None else list(range(self.regions))
        base = self.seed * 100_003
        if self.workstation == "synthetic":  # the region is chosen; the seed varies the scene within it
            return [(r, base + i * len(REGIONS) + r) for i in range(self.episodes_per_region) for r in regions]
        # Meta-World: the seed places object and goal, so the region follows from it: take seeds in order
        st, found, k = self.station(), {r: [] for r in regions}, 0
        while any(len(v) < self.episodes_per_region for v in found.values()):
            r = st.region_of(base + k)
            if r in found and len(found[r]) < self.episodes_per_region:
                found[r].append(base + k)
            k += 1
        return [(r, found[r][i]) for i in range(self.episodes_per_region) for r in regions]

    def same_recipe(self, other: dict) -> list[str]:
        keys = ("task", "policy", "arms", "image_size", "cameras", "n_action_steps", "fps", "workstation")
        mine = asdict(self)
        other = {"workstation": "synthetic", **other}  # recorded before Meta-World: the synthetic workstation
        return [k for k in keys if (list(mine[k]) if isinstance(mine[k], tuple) else mine[k]) != other.get(k)]


def features(s: RecordSettings) -> dict:
    dim = s.station().state_dim
    f = {f"observation.images.{c}": {"dtype": "image", "shape": (s.image_size, s.image_size, 3),
                                     "names": ["height", "width", "channels"]} for c in s.cameras}
    f["observation.state"] = {"dtype": "float32", "shape": (dim,), "names": None}
    f["action"] = {"dtype": "float32", "shape": (dim,), "names": None}
    f["rmuscle.call"] = {"dtype": "int64", "shape": (1,), "names": None}
    f["rmuscle.region"] = {"dtype": "int64", "shape": (1,), "names": None}
    f["rmuscle.episode_seed"] = {"dtype": "int64", "shape": (1,), "names": None}
    f["rmuscle.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    return f


def read_meta(root: Path) -> dict:
    meta = dataset.read_meta(root)
    if meta is None:
        raise BadInputError(f"{root} has no {META_FILE}: it was not recorded by rmuscle record "
                            "(record episodes with `rmuscle record --task NAME --out DIR`)")
    return meta


def _write_episode(root: Path, s: RecordSettings, ep: Episode) -> None:
    frames = []
    for fr in ep.frames:
        frame = {f"observation.images.{c}": fr.images[c] for c in s.cameras}
        frame.update({"observation.state": fr.state, "action": fr.action, "task": ep.instruction,
                      "rmuscle.call": np.array([fr.call], np.int64), "rmuscle.region": np.array([ep.region], np.int64),
                      "rmuscle.episode_seed": np.array([ep.seed], np.int64),
                      "rmuscle.success": np.array([ep.success])})
        frames.append(frame)
    dataset.append_episode(root, features(s), s.fps, frames,
                           {"tool": "rmuscle", "version": __version__, "settings": _jsonable(asdict(s))})


def make_actor(policy: str, s: RecordSettings) -> Actor:
    if policy == "expert":
        return ExpertActor()
    if policy.startswith(("ws://", "wss://")):
        from runtime.client import WebsocketPolicy

        return PolicyActor(WebsocketPolicy(policy), name="remote")
    from runtime.policy import DensePolicy, load_bundle

    bundle = load_bundle(policy, config=s.config, tokenizer=s.tokenizer, dtype=s.dtype, lerobot_version=s.lerobot_version)
    return PolicyActor(DensePolicy(bundle, seed=s.seed), name="embedded" if policy == "embedded" else "checkpoint")


def settings_for_policy(policy: str, **kw) -> RecordSettings:
    """Cameras and image size follow the policy's model (the expert records for the embedded one)."""
    if policy.startswith(("ws://", "wss://")):
        from runtime.client import WebsocketPolicy
        from runtime.observation import IMAGE_PREFIX

        remote = WebsocketPolicy(policy)
        spec = remote.metadata.get("observation_spec", {})
        remote.close()
        cams = tuple(k.removeprefix(IMAGE_PREFIX) for k in spec if k.startswith(IMAGE_PREFIX))
        if cams:
            kw.setdefault("cameras", cams)
            kw.setdefault("image_size", int(spec[IMAGE_PREFIX + cams[0]]["shape"][0]))
        shape = remote.metadata.get("action_spec", {}).get("shape")
        if shape:
            kw.setdefault("n_action_steps", int(shape[0]))
    elif policy == "embedded" and kw.get("workstation", "synthetic") != "synthetic":
        raise BadInputError(f"the embedded policy was trained on the synthetic workstation, not on {kw['workstation']}: "
                            "record with --policy expert, a checkpoint trained there, or ws://HOST:PORT")
    elif policy not in ("expert", "embedded"):
        from runtime.policy import load_bundle

        b = load_bundle(policy, config=kw.get("config"), tokenizer=kw.get("tokenizer"),
                        lerobot_version=kw.get("lerobot_version"))
        if kw.get("workstation", "synthetic") == "synthetic":
            arms = {JOINTS_PER_ARM: 1, 2 * JOINTS_PER_ARM: 2}.get(b.spec.state_dim)
            if arms is None:
                raise BadInputError(f"{policy} takes {b.spec.state_dim}-D states; the synthetic workstation's robot has "
                                    f"{JOINTS_PER_ARM} (one arm) or {2 * JOINTS_PER_ARM} (two arms), Meta-World's 4 "
                                    "(--workstation metaworld): record this checkpoint on its own robot "
                                    "(`rmuscle serve --model CKPT --record DIR`)")
            kw["arms"] = arms
        elif b.spec.state_dim != 4:
            raise BadInputError(f"{policy} takes {b.spec.state_dim}-D states; Meta-World's Sawyer has 4 (end-effector "
                                "xyz, gripper): record it on the workstation it was trained for")
        kw.setdefault("cameras", b.spec.cameras)
        kw.setdefault("image_size", b.spec.image_size)
        kw.setdefault("n_action_steps", b.call_every)
    return RecordSettings(policy=policy, **kw)


@dataclass
class RecordSummary:
    out: str
    task: str
    policy: str
    episodes: int  # in the dataset after this run
    recorded: int  # by this run
    skipped: int  # already there (resume)
    successes: int  # of this run's episodes
    frames: int
    calls: int
    per_region: dict[int, int]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["success_rate"] = self.successes / self.recorded if self.recorded else None
        return d


def record(out: Path, s: RecordSettings, resume: bool = False, overwrite: bool = False, append: bool = False,
           on_episode_start: Callable[[int, int, int], None] | None = None,
           on_step: Callable[[int], None] | None = None) -> RecordSummary:
    """Record `s.plan()` into `out`. `append` adds the plan after what is there (cluster --fill)."""
    out = Path(out)
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()  # an empty directory holds nothing to protect
    existing = out.exists()
    if existing and not (resume or overwrite or append):
        raise BadInputError(f"{out} already exists; pass --resume to continue it or --overwrite to replace it")
    if existing and overwrite:
        shutil.rmtree(out) if out.is_dir() else out.unlink()
        existing = False
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = out.parent / f".{out.name}.write-test"
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise BadInputError(f"cannot write to {out} ({exc.strerror}); choose a writable --out") from exc

    done = 0
    if existing and (resume or append) and (out / "meta" / "info.json").is_file() and dataset.read_meta(out) is None \
            and dataset.finished_episodes(out) == 0:
        shutil.rmtree(out)  # killed between LeRobot creating it and its first episode: nothing saved to keep
        existing = False
    if existing:
        if not (out / "meta" / "info.json").is_file():
            raise BadInputError(f"{out} exists but is not a LeRobotDataset; choose another --out or pass --overwrite")
        meta = read_meta(out)
        diff = s.same_recipe(meta["settings"])
        if diff:
            raise BadInputError(f"{out} was recorded with other settings ({', '.join(diff)} differ); "
                                "use the same options, or --overwrite")
        dataset.recover_interrupted(out)
        done = dataset.finished_episodes(out)
    plan = s.plan()
    skip = 0 if append else min(done, len(plan))
    actor = make_actor(s.policy, s)
    summary = RecordSummary(str(out), s.task, s.policy, done, 0, skip, 0, 0, 0, {})
    for i, (region, seed) in enumerate(plan[skip:], start=skip):
        if on_episode_start:
            on_episode_start(i, len(plan), region)
        ep = run_episode(s.station(), actor, seed, region, s.n_action_steps, on_step=on_step)
        _write_episode(out, s, ep)
        summary.episodes += 1
        summary.recorded += 1
        summary.successes += ep.success
        summary.frames += ep.steps
        summary.calls += ep.calls
        summary.per_region[region] = summary.per_region.get(region, 0) + 1
    return summary


def _jsonable(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
