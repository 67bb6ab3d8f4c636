"""The Meta-World workstation: someone else's physics (MuJoCo, a Sawyer arm, 50 tasks), behind the
same interface as the synthetic one (`reset(seed, region)`, `step(action)`, `success()`, `expert()`).

Conventions follow LeRobot's own Meta-World wrapper (`lerobot.envs.metaworld`), so a checkpoint trained
in LeRobot on Meta-World sees what it saw there:
* the task's MT1 environment with its instruction from LeRobot's `metaworld_config.json` as the prompt;
* camera `corner2` moved to [0.75, 0.075, 0.7], its image flipped on both axes (it renders upside down);
* state = the observation's first 4 values (end-effector xyz, gripper), actions 4-D in [-1, 1];
* 500 steps per episode (MT1's `max_path_length`), 80 Hz control (frame skip 5 at 2.5 ms).

An episode's seed fixes the object and goal positions exactly, as LeRobot's `reset(seed=...)` does (the
task draws them from its generator seeded with it), so an episode replays bit for bit. Regions (the
workstation regions clustering and coverage use) bin the first two randomised coordinates of the task's
reset vector (mostly the object's x and y) at the middle of their ranges: 4 regions, or 2 where only one
coordinate varies. Shadows and multisampling are off (about 4x the render rate on these CPUs).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from runtime.errors import BadInputError

CAMERAS = ("corner2", "corner", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
CORNER2_POS = (0.75, 0.075, 0.7)  # LeRobot's placement of corner2
FLIPPED = ("corner", "corner2", "corner3", "corner4")  # rendered upside down: flipped on both axes
STATE_DIM = ACTION_DIM = 4
FPS = 80
MAX_STEPS = 500
MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")
# the evaluation's default tasks: the MT10 tasks the shipped policy (embedded-metaworld) clears at 100 %
EVAL_TASKS = ("door-open-v3", "drawer-close-v3", "window-close-v3")
INSTALL = "pip install 'metaworld==3.1.1' mujoco packaging"


@lru_cache(maxsize=1)
def _lerobot_config() -> dict:
    """LeRobot's Meta-World task table (instructions, difficulty groups): the prompts its checkpoints saw."""
    return json.loads(resources.files("lerobot.envs").joinpath("metaworld_config.json").read_text())


def task_names() -> list[str]:
    return sorted(_lerobot_config()["TASK_DESCRIPTIONS"])


def task_name(name: str) -> str:
    """'pick-place' or 'pick-place-v3' → 'pick-place-v3'; anything else is refused listing the valid names."""
    known = task_names()
    full = name if name.endswith("-v3") else f"{name}-v3"
    if full not in known:
        raise BadInputError(f"unknown Meta-World task {name!r}; choose one of "
                            f"{', '.join(n.removesuffix('-v3') for n in known)} (with or without -v3)")
    return full


def instruction(name: str) -> str:
    return _lerobot_config()["TASK_DESCRIPTIONS"][task_name(name)]


def _metaworld():
    """Import Meta-World and MuJoCo for rendering offscreen, or refuse in one line naming the fix."""
    if not os.environ.get("MUJOCO_GL") and not os.environ.get("DISPLAY"):
        raise BadInputError("the Meta-World workstation renders with MuJoCo, and this machine has no display: "
                            "set MUJOCO_GL=egl (or osmesa) before running, e.g. `MUJOCO_GL=egl rmuscle record ...`")
    try:
        import metaworld
        import mujoco
    except ImportError as exc:
        raise BadInputError(f"the Meta-World workstation needs metaworld and mujoco ({exc.name} is not installed): "
                            f"{INSTALL}") from None
    return metaworld, mujoco


@lru_cache(maxsize=None)
def _task_data(name: str):
    """The task's MT1 environment class and first train task (LeRobot's choice), made once per process."""
    metaworld, _ = _metaworld()
    mt1 = metaworld.MT1(name, seed=42)
    return mt1.train_classes[name], mt1.train_tasks[0]


@lru_cache(maxsize=None)
def _probe(name: str):
    """An environment of the task kept for drawing reset vectors (no renderer)."""
    env_cls, task = _task_data(name)
    env = env_cls()
    env.set_task(task)
    return env


def seeded_reset(env, seed: int) -> np.ndarray:
    """Reset `env` to the episode of `seed`, as LeRobot's wrapper does (`seeded_rand_vec`, `seed(seed)`): the
    task draws its object and goal positions from the seeded generator, redrawing where they fall too close
    (a frozen vector that did would never end its reset). → the observation."""
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.seed(seed)
    obs, _ = env.reset()
    return obs


def reset_space(name: str) -> tuple[np.ndarray, np.ndarray]:
    """The task's random reset box (object and goal coordinates): low, high."""
    space = _probe(name)._random_reset_space
    return np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)


def region_count(name: str) -> int:
    low, high = reset_space(name)
    return 2 ** min(2, int(np.sum(high > low)))


def region_of_vector(name: str, vec: np.ndarray) -> int:
    """The first two randomised coordinates of a reset vector, each above or below the middle of its range."""
    low, high = reset_space(name)
    dims = np.flatnonzero(high > low)[:2]
    return int(sum(int(vec[d] > (low[d] + high[d]) / 2) << i for i, d in enumerate(dims)))


@lru_cache(maxsize=4096)
def region_of(name: str, seed: int) -> int:
    """The region the episode of `seed` starts in."""
    env = _probe(name)
    seeded_reset(env, seed)
    return region_of_vector(name, env._last_rand_vec)


@dataclass
class MetaWorldConfig:
    """A Meta-World station: one task, its cameras at one square size, an episode budget."""

    task: str = "pick-place-v3"
    image_size: int = 84
    cameras: tuple[str, ...] = ("corner2",)
    max_steps: int = MAX_STEPS

    workstation = "metaworld"
    state_dim = STATE_DIM
    fps = FPS

    def __post_init__(self) -> None:
        self.task = task_name(self.task)
        self.cameras = tuple(self.cameras)
        unknown = sorted(set(self.cameras) - set(CAMERAS))
        if unknown or not self.cameras:
            raise BadInputError(f"unknown Meta-World cameras {unknown}; choose from {list(CAMERAS)}")
        if self.image_size < 16:
            raise BadInputError(f"image_size must be at least 16, got {self.image_size}")
        if not 1 <= self.max_steps <= MAX_STEPS:
            raise BadInputError(f"max_steps must be in 1..{MAX_STEPS} (Meta-World's episode length), got {self.max_steps}")

    @property
    def instruction(self) -> str:
        return instruction(self.task)

    @property
    def regions(self) -> int:
        return region_count(self.task)

    def region_of(self, seed: int) -> int:
        return region_of(self.task, seed)

    def make(self) -> "MetaWorldStation":
        return MetaWorldStation(self)


class MetaWorldStation:
    def __init__(self, config: MetaWorldConfig):
        _, mujoco = _metaworld()
        self.config = config
        env_cls, task = _task_data(config.task)
        env = env_cls()
        env.set_task(task)
        env.model.cam_pos[env.model.camera("corner2").id] = CORNER2_POS
        env.model.vis.quality.shadowsize = 0
        env.model.vis.quality.offsamples = 0
        self.env = env
        try:
            self.renderer = mujoco.Renderer(env.model, config.image_size, config.image_size)
        except Exception as exc:  # MuJoCo's GL backends raise their own types
            env.close()
            raise BadInputError(f"MuJoCo cannot render offscreen here ({type(exc).__name__}: {exc}); "
                                "set MUJOCO_GL=egl and install Mesa's EGL (Debian: libegl1)") from None
        self._mujoco = mujoco
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._policy = None
        self.t = 0
        self.region = 0
        self._obs = np.zeros(39)
        self._success = False

    @property
    def instruction(self) -> str:
        return self.config.instruction

    def close(self) -> None:
        self.renderer.close()
        self.env.close()

    # -- episode ---------------------------------------------------------------------------
    def reset(self, seed: int, region: int | None = None) -> dict:
        """The episode of `seed`. The seed places the objects, so it decides the region (`self.region`); the
        synthetic station's `region` argument has no say here (`RecordSettings.plan` picks seeds by region)."""
        self._obs = seeded_reset(self.env, seed)
        self.region = region_of_vector(self.config.task, self.env._last_rand_vec)
        self.t, self._success = 0, False
        return self.observation()

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        done = self.advance(action)
        return self.observation(), done

    def advance(self, action: np.ndarray) -> bool:
        """Physics only (no rendering): → whether the episode's step budget is spent."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise BadInputError(f"action must be {ACTION_DIM} finite values (end-effector xyz, gripper), got "
                                f"{action.shape}")
        self._obs, _, _, _, info = self.env.step(action)
        self._success = bool(info.get("success", 0))
        self.t += 1
        return self.t >= self.config.max_steps

    def success(self) -> bool:
        return self._success

    # -- observation -------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        return np.asarray(self._obs[:STATE_DIM], np.float32)

    def observation(self) -> dict:
        return {"images": {c: self.render(c) for c in self.config.cameras}, "state": self.state,
                "task": self.instruction}

    def render(self, cam: str) -> np.ndarray:
        self.renderer.update_scene(self.env.data, camera=cam)
        img = self.renderer.render()
        return np.ascontiguousarray(np.flip(img, (0, 1)) if cam in FLIPPED else img)

    # -- the expert ------------------------------------------------------------------------
    def expert(self) -> "MetaWorldExpert":
        return MetaWorldExpert(self)

    def snapshot(self) -> tuple:
        m = self._mujoco
        state = np.empty(m.mj_stateSize(self.env.model, self._state_spec))
        m.mj_getState(self.env.model, self.env.data, state, self._state_spec)
        e = self.env
        return (state, e.data.site_xpos.copy(), e.curr_path_length, e._prev_obs.copy(), e._last_stable_obs,
                e._did_see_sim_exception, self._obs.copy(), self._success, self.t)

    def restore(self, snap: tuple) -> None:
        state, e = snap[0], self.env
        m = self._mujoco
        m.mj_setState(e.model, e.data, state, self._state_spec)
        m.mj_forward(e.model, e.data)  # positions from the restored state (the renderer reads them)
        m.mj_setState(e.model, e.data, state, self._state_spec)  # and the solver's warm start as it was
        e.data.site_xpos[:] = snap[1]  # Meta-World writes its goal markers into the data, not the model
        (e.curr_path_length, e._prev_obs, e._last_stable_obs, e._did_see_sim_exception,
         self._obs, self._success, self.t) = snap[2:]


class MetaWorldExpert:
    """Meta-World's scripted policy for the task: stateless (any state → an action), privileged (it reads
    object and goal positions from the full observation). Its chunk is its own rollout from the current
    state on the station, which is then put back exactly as it was."""

    def __init__(self, station: MetaWorldStation):
        from metaworld.policies import ENV_POLICY_MAP

        self.station = station
        self.policy = ENV_POLICY_MAP[station.config.task]()

    def action(self) -> np.ndarray:
        return np.asarray(self.policy.get_action(self.station._obs), np.float32)

    def chunk(self, n: int) -> np.ndarray:
        st = self.station
        snap = st.snapshot()
        out = []
        try:
            for _ in range(n):
                a = self.action()
                out.append(a)
                if st.advance(a) or st.env.curr_path_length >= st.env.max_path_length:
                    break
        finally:
            st.restore(snap)
        out += [out[-1]] * (n - len(out))  # past the episode's end: the last action held
        return np.asarray(out, dtype=np.float32)


def run_expert_episode(config: MetaWorldConfig, seed: int) -> tuple[bool, int]:
    """Roll out the scripted expert step by step, physics only; → (success, steps)."""
    st = config.make()
    try:
        st.reset(seed)
        expert = st.expert()
        while st.t < config.max_steps and not st.success():
            st.advance(expert.action())
        return st.success(), st.t
    finally:
        st.close()
