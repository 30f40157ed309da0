"""Tip inverse kinematics for teleoperation: accuracy, limits, continuity, refusals."""

import numpy as np
import pytest

from model import kinematics as kin
from model.tip_ik import UnreachableError, solve_tip_ik, tip_jacobian
from tests.conftest import random_angles

STRAIGHT = np.zeros((6, 2))


def tip_of(angles, params):
    return kin.pose_from_angles(angles, params).tip


def test_reaches_random_reachable_targets_within_limits(params, rng):
    for _ in range(40):
        current = random_angles(rng, params, fraction=0.5)
        target = tip_of(random_angles(rng, params, fraction=0.5), params)
        q = solve_tip_ik(target, current, params)
        kin.check_within_limits(q, params)
        assert np.linalg.norm(tip_of(q, params) - target) < 1e-6


def test_reaches_position_and_direction(params, rng):
    for _ in range(20):
        goal = kin.pose_from_angles(random_angles(rng, params, fraction=0.5), params)
        direction = goal.link_frames[6][:, 0]
        q = solve_tip_ik(goal.tip, random_angles(rng, params, fraction=0.5), params, direction=2.0 * direction)
        pose = kin.pose_from_angles(q, params)
        assert np.linalg.norm(pose.tip - goal.tip) < 1e-6
        assert pose.link_frames[6][:, 0] @ direction > np.cos(1e-5)
        kin.check_within_limits(q, params)


def test_honours_joint_limits_when_they_bind(params):
    # The tip of the arm curled as far as the yaw limits go: the only way there is on the limits.
    curl = np.zeros((6, 2))
    curl[:, 1] = params.joint_limit_array()[:, 1, 1]
    target = tip_of(curl, params)
    q = solve_tip_ik(target, STRAIGHT, params)
    kin.check_within_limits(q, params)
    np.testing.assert_allclose(q, curl, atol=1e-6)
    assert np.linalg.norm(tip_of(q, params) - target) < 1e-6
    # With tighter limits (at most ~16 deg of tilt per joint) a 20-deg-per-joint curl is out of reach.
    tight = params.model_copy(update={"joint_limits": ((-0.2, 0.2),) * 12})
    curl[:, 1] = 0.35
    with pytest.raises(UnreachableError, match="not reachable within the joint limits") as err:
        solve_tip_ik(tip_of(curl, params), STRAIGHT, tight)
    kin.check_within_limits(err.value.closest, tight)
    q = solve_tip_ik(tip_of(curl, params), STRAIGHT, params)
    kin.check_within_limits(q, params)


def test_small_target_changes_give_small_angle_changes(params, rng):
    current = random_angles(rng, params, fraction=0.3)
    tip = tip_of(current, params)
    # A drag in 0.5 mm steps, each solve warm-started from the last answer (the teleop loop).
    inward = np.array([0.35, 0.1, 0.1]) - tip
    step = inward / np.linalg.norm(inward) * 0.5e-3
    q = current
    for k in range(1, 121):
        q_next = solve_tip_ik(tip + k * step, q, params)
        assert np.abs(q_next - q).max() < 0.01, f"jump of {np.abs(q_next - q).max():.4f} rad at step {k}"
        q = q_next
    # From one start, nearby targets give nearby answers.
    a = solve_tip_ik(tip + 40 * step, current, params)
    b = solve_tip_ik(tip + 40 * step + [1e-4, 0, 0], current, params)
    assert np.abs(a - b).max() < 2e-3
    # Already on target: nothing moves.
    np.testing.assert_array_equal(solve_tip_ik(tip, current, params), current)


def test_pulling_the_straight_arm_back_bends_it(params):
    tip = tip_of(STRAIGHT, params)
    q = solve_tip_ik(tip - [0.03, 0.0, 0.0], STRAIGHT, params)
    assert np.linalg.norm(tip_of(q, params) - (tip - [0.03, 0, 0])) < 1e-6
    assert np.array_equal(q, solve_tip_ik(tip - [0.03, 0.0, 0.0], STRAIGHT, params))    # deterministic


def test_beyond_reach_is_refused_with_the_distance(params):
    tip = tip_of(STRAIGHT, params)
    with pytest.raises(UnreachableError, match="beyond the arm's reach") as err:
        solve_tip_ik(tip + [0.01, 0.0, 0.0], STRAIGHT, params)
    assert err.value.distance == pytest.approx(0.01)


def test_unreachable_within_the_reach_sphere_is_refused_not_approximated(params):
    # Behind the base: inside the reach sphere of O_m1, but the joint limits cannot curl that far.
    with pytest.raises(UnreachableError, match="not reachable within the joint limits") as err:
        solve_tip_ik([0.0, 0.0, -0.05], STRAIGHT, params)
    assert err.value.distance > 5e-4
    kin.check_within_limits(err.value.closest, params)
    # Full stretch with the tip pointing sideways cannot be met either.
    tip = tip_of(STRAIGHT, params)
    with pytest.raises(UnreachableError, match="off the direction"):
        solve_tip_ik(tip - [1e-4, 0, 0], STRAIGHT, params, direction=[0.0, 1.0, 0.0])


def test_jacobian_matches_finite_differences(params, rng):
    q = random_angles(rng, params)
    tip, jac = tip_jacobian(q, params)
    np.testing.assert_allclose(tip, tip_of(q, params), atol=1e-15)
    h = 1e-6
    for c in range(12):
        dq = np.zeros(12)
        dq[c] = h
        fd = (tip_of(q + dq.reshape(6, 2), params) - tip_of(q - dq.reshape(6, 2), params)) / (2 * h)
        np.testing.assert_allclose(jac[:, c], fd, atol=1e-8)


def test_bad_input_is_refused(params):
    with pytest.raises(ValueError, match="target"):
        solve_tip_ik([0.1, 0.2], STRAIGHT, params)
    with pytest.raises(ValueError, match="direction"):
        solve_tip_ik([0.5, 0.1, 0.0], STRAIGHT, params, direction=[0, 0, 0])
    with pytest.raises(ValueError, match=r"6, 2\)"):
        solve_tip_ik([0.5, 0.1, 0.0], np.zeros((5, 2)), params)
