"""The synthetic workstation: determinism, expert success, and images that show the scene move."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from builders.rollout import ExpertActor, run_episode
from builders.workstation import TASKS, Canvas, StationConfig, Workstation, inverse_kinematics, forward_kinematics, arm_bases
from runtime.errors import BadInputError

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts" / "test_frames"


def test_same_seed_gives_identical_episodes_and_images():
    cfg = StationConfig(task="bottle_to_pad", image_size=32)
    a = run_episode(cfg, ExpertActor(), seed=5, region=2, n_action_steps=10)
    b = run_episode(cfg, ExpertActor(), seed=5, region=2, n_action_steps=10)
    c = run_episode(cfg, ExpertActor(), seed=6, region=2, n_action_steps=10)
    assert a.steps == b.steps and len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames):
        assert np.array_equal(fa.state, fb.state) and np.array_equal(fa.action, fb.action)
        assert all(np.array_equal(fa.images[k], fb.images[k]) for k in fa.images)
    assert not np.array_equal(a.frames[0].images["cam_high"], c.frames[0].images["cam_high"])


@pytest.mark.parametrize("name", sorted(TASKS))
def test_expert_succeeds_on_every_task_family(name):
    cfg = StationConfig(task=name, image_size=16, cameras=("cam_high",))
    results = [run_episode(cfg, ExpertActor(), seed=s, region=s % 4, n_action_steps=10, keep_frames=False).success
               for s in range(24)]
    assert sum(results) / len(results) >= 0.95, results


def test_single_arm_station_has_7d_state():
    cfg = StationConfig(task="stack_blocks", arms=1, image_size=32)
    ep = run_episode(cfg, ExpertActor(), seed=1, region=0, n_action_steps=10)
    assert ep.success and ep.frames[0].state.shape == (7,)
    with pytest.raises(BadInputError, match=r"task 'handover' needs 2 arms"):
        StationConfig(task="handover", arms=1)


def test_capsule_paints_exactly_the_pixels_within_its_radius_of_the_segment():
    rng = np.random.default_rng(0)
    size = 48
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    for _ in range(50):  # any direction, partly off the image too
        p, q = rng.uniform(-10, size + 10, 2), rng.uniform(-10, size + 10, 2)
        r = float(rng.uniform(0.5, 6))
        img = np.zeros((size, size, 3), np.float32)
        Canvas(img).capsule(p, q, r, (1.0, 1.0, 1.0))
        d = q - p
        t = np.clip(((xs - p[0]) * d[0] + (ys - p[1]) * d[1]) / max(float(d @ d), 1e-9), 0, 1)
        inside = (xs - p[0] - t * d[0]) ** 2 + (ys - p[1] - t * d[1]) ** 2 <= r * r
        assert np.array_equal(img[..., 0] == 1.0, inside)


def test_images_show_arms_and_objects_moving():
    """Saves frames as PNGs under artifacts/test_frames/ for a person to look at."""
    from PIL import Image

    cfg = StationConfig(task="handover", image_size=224)
    ep = run_episode(cfg, ExpertActor(), seed=3, region=1, n_action_steps=10)
    assert ep.success
    picks = [0, len(ep.frames) // 3, 2 * len(ep.frames) // 3, len(ep.frames) - 1]
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    rows = [np.concatenate([ep.frames[i].images[c] for c in cfg.cameras], axis=1) for i in picks]
    Image.fromarray(np.concatenate(rows, axis=0)).save(ARTIFACTS / "handover.png")
    for cam in cfg.cameras:
        first, last = ep.frames[picks[0]].images[cam], ep.frames[picks[-1]].images[cam]
        assert first.shape == (224, 224, 3) and first.dtype == np.uint8
        assert np.mean(np.any(first != last, axis=-1)) > 0.005, cam  # the scene changed in every view
        assert len(np.unique(first.reshape(-1, 3), axis=0)) > 50  # not a flat image


def test_inverse_kinematics_reaches_every_region():
    bases = arm_bases(2)
    for arm in range(2):
        for target in ((0.22, 0.78), (0.78, 0.78), (0.22, 0.26), (0.78, 0.26)):
            q0, q1 = inverse_kinematics(bases[arm], np.array(target), 1.0)
            _, ee = forward_kinematics(bases[arm], np.array([q0, q1]))
            assert np.allclose(ee, target, atol=1e-4)


def test_bad_station_input():
    with pytest.raises(BadInputError, match=r"unknown task 'pour'"):
        StationConfig(task="pour")
    st = Workstation(StationConfig(image_size=16))
    with pytest.raises(BadInputError, match=r"region must be in 0..3"):
        st.reset(0, 7)
    st.reset(0, 0)
    with pytest.raises(BadInputError, match=r"action must be 14 finite joint targets"):
        st.step(np.full(14, np.nan))


def test_expert_chunk_is_its_own_rollout_and_leaves_the_scene_alone():
    from builders.workstation import ScriptedExpert

    st = Workstation(StationConfig(task="stack_blocks", image_size=16, cameras=("cam_high",)))
    st.reset(4, 1)
    expert = ScriptedExpert(st)
    q0, pos0 = st.q.copy(), [o.pos.copy() for o in st.objects]
    chunk = expert.chunk(30)
    assert np.array_equal(st.q, q0) and all(np.array_equal(o.pos, p) for o, p in zip(st.objects, pos0)) and st.t == 0
    for planned in chunk:  # executing step by step gives the same actions
        assert np.array_equal(expert.action(), planned)
        st.advance(planned)
    assert st.target.held_by is not None  # 30 steps reach the block and grasp it


@pytest.mark.parametrize("name", sorted(TASKS))
def test_expert_recovers_from_perturbed_joints(name):
    """Closed loop: with joint noise on every step (DART's perturbations), it still finishes."""
    from builders.workstation import SPEED, ScriptedExpert

    cfg = StationConfig(task=name, image_size=16, cameras=("cam_high",))
    rng = np.random.default_rng(0)
    speed = np.tile(SPEED, 2)
    sigma = 0.3 * speed * np.tile([1, 1, 1, 1, 1, 1, 0], 2)
    wins = 0
    for s in range(12):
        st = Workstation(cfg)
        st.reset(s, s % 4)
        expert = ScriptedExpert(st)
        while st.t < cfg.max_steps and not st.success():
            st.advance(st.q + np.clip(expert.action() - st.q, -speed, speed) + rng.normal(0, 1, 14) * sigma)
        wins += st.success()
    assert wins >= 10


def test_expert_recovers_after_closing_on_nothing():
    from builders.workstation import ScriptedExpert

    st = Workstation(StationConfig(task="bottle_to_pad", image_size=16, cameras=("cam_high",)))
    st.reset(2, 3)
    lowered_and_closed = st.q.copy()
    lowered_and_closed[[10, 13]] = 0.0  # the right arm's lift and gripper, far from the bottle
    for _ in range(12):
        st.advance(lowered_and_closed)
    assert st.target.held_by is None and st.arm_joints(1)[6] == 0.0
    expert = ScriptedExpert(st)
    while st.t < 220 and not st.success():
        st.advance(expert.action())
    assert st.success()
