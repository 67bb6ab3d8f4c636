"""Arm layouts: parsed, defaulted by state size, active arms found, and used by the joint rerank."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import BadInputError
from runtime.retrieval import ArmLayout, joint_distance


@pytest.mark.parametrize("dim, spec, grippers", [(14, "6+1,6+1", [6, 13]), (8, "7+1", [7]), (6, "5+1", [5]),
                                                 (7, "7", []), (3, "3", [])])
def test_defaults_by_state_size(dim, spec, grippers):
    layout = ArmLayout.default_for(dim)
    assert layout.spec == spec and layout.grippers == grippers
    assert ArmLayout.from_dict(layout.to_dict()) == layout


def test_parse_refuses_what_does_not_cover_the_state():
    assert ArmLayout.parse("6+2", 8).arms == ((tuple(range(6)), (6, 7)),)
    with pytest.raises(BadInputError, match=r"covers 14 state columns, the state has 8"):
        ArmLayout.parse("6+1,6+1", 8)
    with pytest.raises(BadInputError, match=r"each arm is JOINTS\[\+GRIPPERS\]"):
        ArmLayout.parse("six", 6)


def test_franka_distance_ignores_its_gripper_and_counts_joint_7():
    layout = ArmLayout.default_for(8)
    q = np.zeros((4, 8))
    c = np.zeros((1, 4, 8))
    c[0, :, 7] = 9.0  # the gripper
    assert joint_distance(q, c, layout)[0] == 0.0
    c[0, :, 6] = 0.7  # the seventh joint (an ALOHA-shaped layout would have skipped it as a gripper)
    assert joint_distance(q, c, layout)[0] == pytest.approx(0.7 / np.sqrt(7))


def test_a_single_arm_task_on_two_arms_compares_the_working_arm():
    rng = np.random.default_rng(0)
    states = np.zeros((40, 14), np.float32)
    states[:, 7:13] = rng.uniform(-1, 1, (40, 6))  # the right arm works, the left one holds still
    states[:, :6] = 1e-4 * rng.normal(size=(40, 6))
    layout = ArmLayout.default_for(14).with_active(states)
    assert layout.active == (1,)
    q = np.zeros((4, 14))
    c = np.zeros((2, 4, 14))
    c[0, :, :6] = 0.3  # the idle arm differs: ignored
    c[1, :, 7:13] = 0.3
    d = joint_distance(q, c, layout)
    assert d[0] == 0.0 and d[1] == pytest.approx(0.3)
    assert joint_distance(q, c, ArmLayout.default_for(14))[0] == pytest.approx(0.3)  # both arms count without it


def test_unit_rows_match_numpy_and_flag_every_non_finite_row():
    from runtime.retrieval import unit_rows

    rng = np.random.default_rng(0)
    x = rng.normal(size=(70, 3, 5)).astype(np.float16)  # more rows than one block
    x[3, 1, 2], x[40, 0, 0], x[69, 2, 4] = np.inf, np.nan, -np.inf
    unit, norms = unit_rows(x)
    finite = np.isfinite(norms)
    assert finite.tolist() == [i not in (3, 40, 69) for i in range(70)]
    ref = x.reshape(70, -1).astype(np.float32)
    ref = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(unit[finite], ref[finite], rtol=1e-6, atol=1e-6)
    assert unit.dtype == np.float32 and unit.shape == (70, 15)
