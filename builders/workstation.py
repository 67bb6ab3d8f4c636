"""A synthetic tabletop workstation (numpy, seeded, deterministic): arms, objects, cameras,
task families with instructions, a scripted expert and a success predicate.

World: the table is the unit square seen from above (x right, y away from the robot). Each
arm is a planar two-link arm (shoulder, elbow) with a wrist yaw, a lift (end-effector height),
wrist roll/pitch and a gripper: 7 joints per arm, 14 for two arms, like ALOHA. An action is
the absolute joint target for the next step; joints follow it under per-joint speed limits.

Cameras draw the same scene through per-camera maps: `cam_high` looks straight down,
`cam_front` obliquely from the robot's side (height lifts things up the image, far things
shrink), `cam_wrist` is a zoomed view that follows the right gripper. Objects are placed per
workspace region (the table's quadrants), with small lighting, texture and pose variation.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from runtime.errors import BadInputError

L1, L2 = 0.55, 0.50  # link lengths (table units): every region is in reach of either arm
LIFT_HEIGHT = 0.20  # table units at lift = 1
GRASP_RADIUS = 0.06
JOINTS_PER_ARM = 7
SPEED = np.array([0.10, 0.10, 0.15, 0.12, 0.1, 0.1, 0.25], dtype=np.float32)  # max |Δq| per step
REGIONS = ((0.28, 0.72), (0.72, 0.72), (0.28, 0.32), (0.72, 0.32))  # quadrant centres: TL, TR, BL, BR
REGION_NAMES = ("top-left", "top-right", "bottom-left", "bottom-right")


@dataclass(frozen=True)
class TaskFamily:
    name: str
    instruction: str
    arms_needed: int
    description: str


TASKS = {
    "bottle_to_pad": TaskFamily("bottle_to_pad", "move the bottle to the pad", 1,
                                "pick the bottle in its region and put it down on the pad"),
    "stack_blocks": TaskFamily("stack_blocks", "stack the red block on the blue block", 1,
                               "pick the red block and place it on top of the blue block"),
    "handover": TaskFamily("handover", "hand over the block to the right arm", 2,
                           "left arm picks the block and hands it to the right arm, which puts it in the bin"),
}


def task(name: str) -> TaskFamily:
    try:
        return TASKS[name]
    except KeyError:
        raise BadInputError(f"unknown task {name!r}; choose one of {sorted(TASKS)} (rmuscle record --list-tasks)") from None


@dataclass
class Obj:
    kind: str  # bottle | block | pad | bin
    color: tuple[float, float, float]
    pos: np.ndarray  # [2] table units
    size: float
    z: float = 0.0
    held_by: int | None = None
    graspable: bool = True


@dataclass
class StationConfig:
    task: str = "bottle_to_pad"
    arms: int = 2
    image_size: int = 224
    cameras: tuple[str, ...] = ("cam_high", "cam_front", "cam_wrist")
    max_steps: int = 220
    station_seed: int = 0  # which workstation (table texture); episodes vary objects and lighting

    workstation = "synthetic"
    fps = 10
    regions = len(REGIONS)

    def __post_init__(self) -> None:
        t = task(self.task)
        if self.arms not in (1, 2):
            raise BadInputError(f"arms must be 1 or 2, got {self.arms}")
        if t.arms_needed > self.arms:
            raise BadInputError(f"task {self.task!r} needs {t.arms_needed} arms; use --arms {t.arms_needed}")
        unknown = set(self.cameras) - set(CAMERAS)
        if unknown or not self.cameras:
            raise BadInputError(f"unknown cameras {sorted(unknown)}; choose from {list(CAMERAS)}")
        if self.image_size < 16:
            raise BadInputError(f"image_size must be at least 16, got {self.image_size}")

    @property
    def state_dim(self) -> int:
        return JOINTS_PER_ARM * self.arms

    @property
    def instruction(self) -> str:
        return task(self.task).instruction

    def make(self) -> "Workstation":
        return Workstation(self)


CAMERAS = ("cam_high", "cam_front", "cam_wrist")


# ----------------------------------------------------------------------------- kinematics
def arm_bases(arms: int) -> np.ndarray:
    return np.array([[0.5, -0.1]] if arms == 1 else [[0.3, -0.1], [0.7, -0.1]], dtype=np.float32)


def forward_kinematics(base: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """→ elbow and end-effector positions [2] for joints q."""
    elbow = base + L1 * np.array([math.cos(q[0]), math.sin(q[0])])
    ee = elbow + L2 * np.array([math.cos(q[0] + q[1]), math.sin(q[0] + q[1])])
    return elbow, ee


def inverse_kinematics(base: np.ndarray, target: np.ndarray, elbow_sign: float) -> tuple[float, float]:
    d = target - base
    r = min(float(np.hypot(*d)), L1 + L2 - 1e-4)
    cos_e = (r * r - L1 * L1 - L2 * L2) / (2 * L1 * L2)
    q1 = elbow_sign * math.acos(max(-1.0, min(1.0, cos_e)))
    q0 = math.atan2(d[1], d[0]) - math.atan2(L2 * math.sin(q1), L1 + L2 * math.cos(q1))
    return q0, q1


def home_pose(arms: int, bases: np.ndarray) -> np.ndarray:
    """Grippers lifted and open just in front of their bases, elbows out."""
    q = np.tile(np.array([0, 0, 0, 1.0, 0, 0, 1.0], np.float32), arms)
    for arm in range(arms):
        sign = -1.0 if arms == 2 and arm == 0 else 1.0
        target = bases[arm] + np.array([-0.1 if arm == 0 and arms == 2 else 0.1, 0.3], np.float32)
        q0, q1 = inverse_kinematics(bases[arm], target, sign)
        j = arm * JOINTS_PER_ARM
        q[j : j + 3] = q0, q1, -(q0 + q1) + math.pi / 2
    return q


# ----------------------------------------------------------------------------- rendering
def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    return xs, ys


class Canvas:
    """Bounding-box limited rasteriser on an HxWx3 float32 image."""

    _grids: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __init__(self, img: np.ndarray):
        self.img = img
        self.size = img.shape[0]
        if self.size not in Canvas._grids:
            Canvas._grids[self.size] = _grid(self.size)
        self.xs, self.ys = Canvas._grids[self.size]

    def _box(self, cx, cy, r):
        return self._rect(cx - r, cx + r, cy - r, cy + r)

    def _rect(self, left, right, top, bottom):
        s = self.size
        x0, x1 = max(0, int(left - 1)), min(s, int(right + 2))
        y0, y1 = max(0, int(top - 1)), min(s, int(bottom + 2))
        if x0 >= x1 or y0 >= y1:
            return None
        sl = (slice(y0, y1), slice(x0, x1))
        return sl, self.xs[sl], self.ys[sl]

    def disc(self, cx, cy, r, color, alpha=1.0):
        b = self._box(cx, cy, r)
        if b is None:
            return
        sl, xs, ys = b
        m = ((xs - cx) ** 2 + (ys - cy) ** 2) <= r * r
        self._paint(sl, m, color, alpha)

    def square(self, cx, cy, half, angle, color, alpha=1.0):
        b = self._box(cx, cy, half * 1.42)
        if b is None:
            return
        sl, xs, ys = b
        c, s = math.cos(angle), math.sin(angle)
        u, v = (xs - cx) * c + (ys - cy) * s, -(xs - cx) * s + (ys - cy) * c
        m = (np.abs(u) <= half) & (np.abs(v) <= half)
        self._paint(sl, m, color, alpha)

    def capsule(self, p, q, r, color):
        # the segment's own bounds grown by r: a square around its centre would be up to twice the area
        b = self._rect(min(p[0], q[0]) - r, max(p[0], q[0]) + r, min(p[1], q[1]) - r, max(p[1], q[1]) + r)
        if b is None:
            return
        sl, xs, ys = b
        dx, dy = q[0] - p[0], q[1] - p[1]
        t = np.clip(((xs - p[0]) * dx + (ys - p[1]) * dy) / max(dx * dx + dy * dy, 1e-9), 0, 1)
        m = ((xs - p[0] - t * dx) ** 2 + (ys - p[1] - t * dy) ** 2) <= r * r
        self._paint(sl, m, color, 1.0)

    def _paint(self, sl, m, color, alpha):
        region = self.img[sl]
        if alpha >= 1.0:
            region[m] = color
        else:
            region[m] = region[m] * (1 - alpha) + np.asarray(color, np.float32) * alpha


@dataclass
class View:
    """World (x, y, z) → pixel (u, v) and a scale (pixels per table unit) for one camera."""

    name: str
    size: int
    centre: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.5]))
    zoom: float = 1.0

    def project(self, x: float, y: float, z: float = 0.0) -> tuple[float, float, float]:
        s = self.size
        if self.name == "cam_front":  # oblique: y compresses with depth, z rises up the image
            depth = 0.75 + 0.5 * y  # farther → smaller
            scale = s * 0.9 / depth
            u = s / 2 + (x - 0.5) * scale
            v = s * 0.95 - (0.12 + 0.55 * y) * s / depth * 0.9 - z * scale
            return u, v, scale
        scale = s * 0.92 * self.zoom
        u = s / 2 + (x - self.centre[0]) * scale
        v = s / 2 - (y - self.centre[1]) * scale - z * scale * 0.6
        return u, v, scale


# ----------------------------------------------------------------------------- the station
class Workstation:
    def __init__(self, config: StationConfig):
        self.config = config
        self.family = task(config.task)
        self.bases = arm_bases(config.arms)
        self.rng = np.random.default_rng(0)
        self.q = np.zeros(config.state_dim, dtype=np.float32)
        self.objects: list[Obj] = []
        self.t = 0
        self.region = 0
        self._bg: dict[str, np.ndarray] = {}
        self._light = np.ones(3, dtype=np.float32)

    @property
    def instruction(self) -> str:
        return self.family.instruction

    def expert(self) -> "ScriptedExpert":
        return ScriptedExpert(self)

    def close(self) -> None:
        """Nothing to release (numpy only); the Meta-World station frees its renderer here."""

    # -- episode ---------------------------------------------------------------------------
    def reset(self, seed: int, region: int) -> dict:
        if not 0 <= region < len(REGIONS):
            raise BadInputError(f"region must be in 0..{len(REGIONS) - 1}, got {region}")
        self.rng = rng = np.random.default_rng(seed)
        self.region, self.t = region, 0
        self.q = home_pose(self.config.arms, self.bases)
        self.q += rng.normal(0, 0.02, self.q.shape).astype(np.float32) * np.tile([1, 1, 1, 0, 1, 1, 0], self.config.arms)
        self.objects = self._place_objects(rng, region)
        # A fixed workstation: the table (texture) is the station's own; lighting drifts a little per episode.
        self._light = (1.0 + rng.normal(0, 0.015, 3)).astype(np.float32) * rng.uniform(0.96, 1.04)
        table = np.random.default_rng(self.config.station_seed)
        self._bg = {c: self._background(c, table) for c in self.config.cameras if c != "cam_wrist"}
        self._table = self._background("cam_high", np.random.default_rng(self.config.station_seed)) \
            if "cam_wrist" in self.config.cameras else None
        return self.observation()

    def _jitter(self, rng, centre, spread=0.06):
        return (np.asarray(centre) + rng.uniform(-spread, spread, 2)).astype(np.float32)

    def _place_objects(self, rng, region: int) -> list[Obj]:
        c = REGIONS[region]
        name = self.config.task
        tint = lambda base: tuple(np.clip(np.asarray(base) + rng.normal(0, 0.04, 3), 0, 1))  # noqa: E731
        if name == "bottle_to_pad":
            pad_region = {0: 3, 1: 2, 2: 1, 3: 0}[region]  # diagonally opposite
            return [Obj("pad", tint((0.2, 0.55, 0.25)), self._jitter(rng, REGIONS[pad_region], 0.04), 0.075, graspable=False),
                    Obj("bottle", tint((0.15, 0.35, 0.85)), self._jitter(rng, c), 0.035)]
        if name == "stack_blocks":
            other = {0: 1, 1: 0, 2: 3, 3: 2}[region]  # horizontally adjacent
            return [Obj("block", tint((0.2, 0.3, 0.9)), self._jitter(rng, REGIONS[other], 0.05), 0.04, graspable=False),
                    Obj("block", tint((0.9, 0.15, 0.15)), self._jitter(rng, c), 0.035)]
        # handover: the block starts in the left half (regions mapped onto it), the bin is on the right.
        left = (0.25 + 0.08 * (region % 2), c[1])
        return [Obj("bin", tint((0.55, 0.45, 0.3)), self._jitter(rng, (0.8, 0.45), 0.04), 0.08, graspable=False),
                Obj("block", tint((0.95, 0.75, 0.1)), self._jitter(rng, left, 0.05), 0.035)]

    @property
    def target(self) -> Obj:
        return self.objects[-1]  # the object to move

    @property
    def goal(self) -> Obj:
        return self.objects[0]

    def arm_joints(self, arm: int) -> np.ndarray:
        return self.q[arm * JOINTS_PER_ARM : (arm + 1) * JOINTS_PER_ARM]

    def ee(self, arm: int) -> tuple[np.ndarray, float]:
        q = self.arm_joints(arm)
        return forward_kinematics(self.bases[arm], q)[1], float(q[3]) * LIFT_HEIGHT

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        """Physics, then every camera's image: → (observation, episode over)."""
        done = self.advance(action)
        return self.observation(), done

    def advance(self, action: np.ndarray) -> bool:
        """Physics only (no rendering): → whether the episode's step budget is spent."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.q.shape or not np.all(np.isfinite(action)):
            raise BadInputError(f"action must be {self.q.shape[0]} finite joint targets, got {action.shape}")
        speed = np.tile(SPEED, self.config.arms)
        prev_grip = [self.arm_joints(a)[6] for a in range(self.config.arms)]
        self.q = (self.q + np.clip(action - self.q, -speed, speed)).astype(np.float32)
        lo = np.tile([-math.pi, -3.0, -math.pi, 0.0, -0.5, -0.5, 0.0], self.config.arms)
        hi = np.tile([2 * math.pi, 3.0, math.pi, 1.0, 0.5, 0.5, 1.0], self.config.arms)
        self.q = np.clip(self.q, lo, hi).astype(np.float32)
        for arm in range(self.config.arms):
            self._gripper_physics(arm, prev_grip[arm])
        self.t += 1
        return self.t >= self.config.max_steps

    def _gripper_physics(self, arm: int, prev_grip: float) -> None:
        grip = self.arm_joints(arm)[6]
        ee, z = self.ee(arm)
        held = [o for o in self.objects if o.held_by == arm]
        if held and grip > 0.6:  # release: drop where it is, onto whatever lies below
            o = held[0]
            o.held_by = None
            below = [b for b in self.objects if b is not o and b.kind == "block" and np.linalg.norm(b.pos - o.pos) < b.size]
            o.z = below[0].size * 1.2 if below else 0.0
        elif held:
            held[0].pos = ee.astype(np.float32).copy()
            held[0].z = max(z - 0.02, 0.0)
        elif grip < 0.35 <= prev_grip and z < 0.3 * LIFT_HEIGHT:  # closing near the table
            for o in self.objects:
                if o.graspable and o.held_by is None and np.linalg.norm(o.pos - ee) < GRASP_RADIUS:
                    o.held_by = arm
                    break
        elif grip < 0.35 <= prev_grip and z >= 0.3 * LIFT_HEIGHT:  # closing in the air: a handover
            for o in self.objects:
                if o.held_by is not None and o.held_by != arm and np.linalg.norm(o.pos - ee) < GRASP_RADIUS:
                    o.held_by = arm
                    break

    def success(self) -> bool:
        o, g = self.target, self.goal
        if o.held_by is not None:
            return False
        d = float(np.linalg.norm(o.pos - g.pos))
        if self.config.task == "stack_blocks":
            return d < g.size * 0.8 and o.z > 0
        return d < g.size * 0.9

    # -- observation -------------------------------------------------------------------------
    def observation(self) -> dict:
        return {"images": {c: self.render(c) for c in self.config.cameras}, "state": self.q.copy(), "task": self.family.instruction}

    def _background(self, cam: str, rng) -> np.ndarray:
        s = self.config.image_size
        base = np.array([0.62, 0.5, 0.36], dtype=np.float32)  # wood
        coarse = rng.normal(0, 1, (8, 8)).astype(np.float32)
        tex = np.kron(coarse, np.ones((s // 8 + 1, s // 8 + 1), np.float32))[:s, :s]
        xs, ys = _grid(s)
        grain = 0.04 * np.sin(ys / s * 40 + 3 * tex)
        vignette = 1.0 - 0.25 * (((xs - s / 2) ** 2 + (ys - s / 2) ** 2) / (s * s / 2))
        img = (base[None, None] * (1 + 0.05 * tex + grain)[..., None]) * vignette[..., None]
        if cam == "cam_front":  # the wall behind the table
            view = View(cam, s)
            horizon = int(view.project(0.5, 1.0)[1])
            img[: max(horizon, 0)] = np.array([0.78, 0.8, 0.84], np.float32)
        return np.clip(img * self._light, 0, 1).astype(np.float32)

    def _view(self, cam: str) -> View:
        s = self.config.image_size
        if cam == "cam_wrist":
            ee, _ = self.ee(self.config.arms - 1)
            return View(cam, s, centre=ee.astype(np.float64), zoom=2.5)
        return View(cam, s)

    def render(self, cam: str) -> np.ndarray:
        s = self.config.image_size
        view = self._view(cam)
        if cam == "cam_wrist":  # the table texture (as cam_high sees it), magnified around the gripper
            xs, ys = Canvas._grids.setdefault(s, _grid(s))
            scale, scale_high = view.project(0.5, 0.5)[2], s * 0.92
            wx = view.centre[0] + (xs[0] - s / 2) / scale  # world x of each pixel column
            wy = view.centre[1] - (ys[:, 0] - s / 2) / scale  # world y of each pixel row
            tj = np.clip((s / 2 + (wx - 0.5) * scale_high).astype(np.int32), 0, s - 1)
            ti = np.clip((s / 2 - (wy - 0.5) * scale_high).astype(np.int32), 0, s - 1)
            img = self._table[ti[:, None], tj[None, :]]
        else:
            img = self._bg[cam].copy()
        canvas = Canvas(img)
        scale = view.project(0.5, 0.5)[2]
        # objects on the table first (goals), then movable ones with shadows
        for o in sorted(self.objects, key=lambda o: (o.graspable, o.z)):
            u, v, sc = view.project(*o.pos, 0.0)
            if o.z > 0.005:
                canvas.disc(u, v, o.size * sc * 0.9, (0.1, 0.08, 0.06), alpha=0.35)  # shadow
            u, v, sc = view.project(*o.pos, o.z)
            color = np.asarray(o.color, np.float32) * self._light
            if o.kind in ("pad", "bin"):
                canvas.square(u, v, o.size * sc, 0.0, color * 0.8)
                canvas.square(u, v, o.size * sc * 0.75, 0.0, color)
            elif o.kind == "block":
                canvas.square(u, v, o.size * sc, 0.3 * o.pos[0], color)
            else:  # bottle: body and cap
                canvas.disc(u, v, o.size * sc, color)
                canvas.disc(u, v, o.size * sc * 0.45, (0.9, 0.9, 0.95))
        for arm in range(self.config.arms):
            q = self.arm_joints(arm)
            elbow, ee = forward_kinematics(self.bases[arm], q)
            z = float(q[3]) * LIFT_HEIGHT
            pts = [view.project(*self.bases[arm], 0.05), view.project(*elbow, 0.05 + 0.5 * z), view.project(*ee, z)]
            shade = np.array([0.25, 0.25, 0.28] if arm == 0 else [0.32, 0.3, 0.3], np.float32) * self._light
            canvas.capsule(pts[0][:2], pts[1][:2], 0.028 * scale, shade)
            canvas.capsule(pts[1][:2], pts[2][:2], 0.022 * scale, shade * 1.3)
            canvas.disc(*pts[0][:2], 0.04 * scale, shade * 0.8)
            # gripper fingers: open width follows the gripper joint, rotated by the wrist yaw
            yaw = float(q[0] + q[1] + q[2])
            width = (0.012 + 0.035 * float(q[6])) * pts[2][2]
            for sgn in (-1, 1):
                fx = pts[2][0] + sgn * width * math.cos(yaw + math.pi / 2)
                fy = pts[2][1] - sgn * width * math.sin(yaw + math.pi / 2)
                canvas.disc(fx, fy, 0.012 * pts[2][2], (0.85, 0.85, 0.2))
        return (np.clip(img, 0, 1) * 255).astype(np.uint8)


# ----------------------------------------------------------------------------- the expert
XY_TOL, XY_KEEP = 0.025, 0.05  # start descending within XY_TOL; keep descending while within XY_KEEP
LIFT_TOL = 0.03
LOW = 0.15  # lift below which a gripper may close on an object (grasps work below 0.3)
OPEN, CLOSED = 1.0, 0.0


class ScriptedExpert:
    """A closed-loop, memoryless expert (privileged access to the scene): each step it decides
    from the current state alone what to do next — reach above the object, descend, close, carry,
    lower, release — and commands that pose as the joint target (the joints get there under their
    speed limits).

    Being closed-loop, it recovers from any state (a gripper that closed on nothing backs up, opens
    and tries again), so it can label perturbed states with corrective actions (DART-style
    demonstrations), and its action chunk is its own rollout from the current state.
    """

    def __init__(self, station: Workstation):
        self.station = station

    # -- one decision ----------------------------------------------------------------------
    def action(self) -> np.ndarray:
        st = self.station
        target = self._park()
        o, g = st.target, st.goal
        if st.config.task != "handover":
            arm = st.config.arms - 1  # the right arm does single-arm tasks
            if o.held_by == arm:
                stack = st.config.task == "stack_blocks"
                place_tol = 0.5 * g.size * (0.8 if stack else 0.9)  # half the success radius
                self._set(target, arm, *self._carry(arm, g.pos, 0.35 if stack else 0.1, place_tol))
            else:
                self._set(target, arm, *self._pick(arm, o.pos))
            return target
        left, right = 0, 1
        if o.held_by is None:
            self._set(target, left, *self._pick(left, o.pos))
        elif o.held_by == left:  # carry it to the middle, high; the right arm meets it there and closes
            mid = np.array([0.5, 0.58], np.float32)
            self._set(target, left, mid, 1.0, CLOSED)
            left_ready = self._dist(left, mid) < XY_KEEP and self._lift(left) > 0.85
            meet = self._dist(right, o.pos)
            ready = left_ready and self._lift(right) > 0.85 and meet < (XY_KEEP if self._grip(right) < 0.95 else XY_TOL)
            self._set(target, right, o.pos, 1.0, self._close_or_retry(right) if ready else OPEN)
        else:  # the right arm holds it: the left lets go and retreats, the right puts it in the bin
            self._set(target, right, *self._carry(right, g.pos, 0.1, 0.5 * g.size * 0.9))
        return target

    def _pick(self, arm: int, xy: np.ndarray) -> tuple:
        dist, lift = self._dist(arm, xy), self._lift(arm)
        if not (dist < XY_TOL or (lift < 1 - LIFT_TOL and dist < XY_KEEP)):
            return xy, 1.0, OPEN  # reach above it
        if lift > LOW:
            return xy, 0.0, OPEN  # descend
        grip = self._close_or_retry(arm)
        return xy, (1.0 if grip == OPEN else 0.0), grip  # a retry backs up while it opens

    def _close_or_retry(self, arm: int) -> float:
        """A grasp happens when the gripper passes 0.35 closing; below that, holding nothing, it
        closed on nothing: open and try again."""
        return OPEN if self._grip(arm) < 0.35 else CLOSED

    def _carry(self, arm: int, xy: np.ndarray, place_lift: float, tol: float) -> tuple:
        dist, lift = self._dist(arm, xy), self._lift(arm)
        if not (dist < tol or (lift < 1 - LIFT_TOL and dist < XY_KEEP)):
            return xy, 1.0, CLOSED  # carry it high to above the goal
        if lift > place_lift + 0.08 or dist > tol:
            return xy, place_lift, CLOSED  # lower it
        return xy, place_lift, OPEN  # release

    # -- poses -----------------------------------------------------------------------------
    def _park(self) -> np.ndarray:
        """Every arm's home pose, open: where an arm with nothing to do waits."""
        st = self.station
        return home_pose(st.config.arms, st.bases)

    def _set(self, target: np.ndarray, arm: int, xy: np.ndarray, lift: float, grip: float) -> None:
        st = self.station
        j = arm * JOINTS_PER_ARM
        cur = st.q[j : j + JOINTS_PER_ARM]
        sign = -1.0 if st.config.arms == 2 and arm == 0 else 1.0  # elbows point outwards
        q0, q1 = inverse_kinematics(st.bases[arm], np.asarray(xy), sign)
        q0 = float(cur[0]) + ((q0 - float(cur[0]) + math.pi) % (2 * math.pi) - math.pi)  # shortest way round
        target[j : j + JOINTS_PER_ARM] = (q0, q1, -(q0 + q1) + math.pi / 2, lift, 0.05 * math.sin(q0), 0.0, grip)

    def _dist(self, arm: int, xy: np.ndarray) -> float:
        return float(np.linalg.norm(self.station.ee(arm)[0] - xy))

    def _grip(self, arm: int) -> float:
        return float(self.station.arm_joints(arm)[6])

    def _lift(self, arm: int) -> float:
        return float(self.station.arm_joints(arm)[3])

    # -- chunks ----------------------------------------------------------------------------
    def chunk(self, n: int) -> np.ndarray:
        """The next n actions: the expert's own rollout from the current state (physics only, on a
        copy of the scene; the station itself is left as it is)."""
        st = self.station
        saved = (st.q.copy(), copy.deepcopy(st.objects), st.t)
        out = []
        try:
            for _ in range(n):
                a = self.action()
                out.append(a)
                st.advance(a)
        finally:
            st.q, st.objects, st.t = saved
        return np.asarray(out, dtype=np.float32)


def run_expert_episode(config: StationConfig, seed: int, region: int) -> tuple[bool, int]:
    """Roll out the scripted expert; → (success, steps)."""
    st = Workstation(config)
    st.reset(seed, region)
    expert = ScriptedExpert(st)
    while st.t < config.max_steps and not st.success():
        st.advance(expert.action())
    return st.success(), st.t


WORKSTATIONS = ("synthetic", "metaworld")
WORKSTATION_LABELS = {"synthetic": "the synthetic workstation", "metaworld": "the Meta-World workstation"}


def eval_tasks(workstation: str) -> tuple[str, ...]:
    """The tasks the evaluation runs on `workstation` when none are named."""
    if workstation == "synthetic":
        return tuple(TASKS)
    if workstation == "metaworld":
        from builders.metaworld_station import EVAL_TASKS

        return EVAL_TASKS
    raise BadInputError(f"unknown workstation {workstation!r}; choose one of {', '.join(WORKSTATIONS)}")


def station_config(workstation: str, task: str, **kw):
    """The station config of `workstation` ('synthetic' | 'metaworld') for `task`, with its own defaults for
    whatever `kw` leaves out (None counts as left out)."""
    kw = {k: v for k, v in kw.items() if v is not None}
    if workstation == "synthetic":
        return StationConfig(task=task, **kw)
    if workstation == "metaworld":
        from builders.metaworld_station import MetaWorldConfig

        kw.pop("arms", None)  # one Sawyer arm
        return MetaWorldConfig(task=task, **kw)
    raise BadInputError(f"unknown workstation {workstation!r}; choose one of {', '.join(WORKSTATIONS)}")
