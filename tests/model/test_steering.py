"""Steered follow-the-leader (model/planning/steering.py): the path grows where the tip is steered,
the body follows it, and retracting runs back along exactly that path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.kinematics import pose_from_angles, world_joint_centres
from model.params import RobotParams
from model.planning import PlanningError, follow_the_leader
from model.planning.steering import SteeredPath, curvature_from_steering, min_bend_radius, pursuit_rates

P = RobotParams()
STEP = 0.0005                     # m per update: 20 mm/s at 40 updates a second


def test_the_minimum_bend_radius_keeps_a_circle_s_joints_within_their_limits():
    radius = min_bend_radius(P)
    l = P.link_length_array()
    # two links of the same length on the circle turn by 2 asin(l / 2R) = 90 % of the limit
    assert math.isclose(2 * math.asin(l[1] / (2 * radius)), 0.9 * 0.60, rel_tol=1e-6)
    assert min_bend_radius(P, fraction=1.0) < radius


def test_zero_steering_on_a_straight_arm_is_a_pure_table_feed():
    sp = SteeredPath(np.zeros((6, 2)), 0.05, P)
    tip0 = world_joint_centres(sp.angles, sp.table, P)[-1]
    for k in range(1, 201):
        angles = sp.advance(STEP, [0.0, 0.0])
        assert np.abs(angles).max() <= 1e-12
    assert math.isclose(sp.table, 0.05 + 200 * STEP, abs_tol=1e-12)
    tip = world_joint_centres(sp.angles, sp.table, P)[-1]
    assert np.allclose(tip - tip0, [200 * STEP, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("yaw, pitch", [(0.08, 0.0), (0.0, -0.06), (0.05, 0.05)])   # rad/s: 4, 3, 3.5 1/m
def test_a_constant_steering_rate_draws_an_arc_of_the_commanded_curvature(yaw, pitch):
    speed = 0.02                                       # m/s
    kappa = curvature_from_steering(yaw, pitch, speed)
    sp = SteeredPath(np.zeros((6, 2)), 0.02, P)
    for _ in range(600):                               # 0.3 m: past the ramp (one link length)
        sp.advance(STEP, kappa)
    path = sp.path
    s = np.linspace(path.length - 0.15, path.length - 0.001, 40)
    assert np.allclose(path.curvature(s), np.linalg.norm(kappa), rtol=1e-4)
    # and it is an arc: the points on the last 0.15 m are all 1/kappa from one centre
    pts, normal = path.point(s), None
    t = path.tangent(s[0])
    d2 = (path.tangent(s[0] + 1e-4) - path.tangent(s[0] - 1e-4)) / 2e-4
    normal = d2 / np.linalg.norm(d2)
    centre = pts[0] + normal / np.linalg.norm(kappa)
    assert np.allclose(np.linalg.norm(pts - centre, axis=1), 1 / np.linalg.norm(kappa), rtol=1e-4)
    assert abs(t @ normal) < 1e-6
    # it bends the way the command says: yaw to world +y, pitch to world +z (straight start)
    turn = path.tangent(path.length - 0.001) - path.tangent(0.5 * sp.straight)
    assert np.sign(turn[1]) == np.sign(yaw) or yaw == 0.0
    assert np.sign(turn[2]) == np.sign(pitch) or pitch == 0.0
    # the body follows: every joint centre lies on the path
    centres = world_joint_centres(sp.angles, sp.table, P)
    _, distance = path.closest(centres[1:])
    assert distance.max() < 1e-9


def test_the_path_is_c2_and_never_bends_sharper_than_the_chain_can_follow():
    rng = np.random.default_rng(3)
    sp = SteeredPath(np.zeros((6, 2)), 0.02, P)
    for k in range(5):                                 # steering that changes hard every 50-150 mm
        kappa = rng.normal(size=2) * 40.0              # far beyond 1 / R_min = 5.4 1/m
        for _ in range(300 if k == 0 else 100):
            sp.advance(STEP, kappa)
    path = sp.path
    s = np.linspace(sp.straight + 1e-4, path.length - 1e-4, 4000)
    curvature = path.curvature(s)
    assert curvature.max() <= (1 + 1e-6) / sp.min_radius
    assert curvature.max() > 0.9 / sp.min_radius               # the bound was reached
    # the curvature is continuous (no kink at a change of steering) and changes at most at its rate
    ds = np.diff(s)
    assert np.all(np.abs(np.diff(curvature)) <= sp.max_curvature_rate * ds * 1.01 + 1e-9)
    # and the chain on it stays within its joint limits
    assert np.abs(sp.angles).max() < 0.60


def test_retract_after_advance_runs_back_along_the_same_path_to_the_start():
    start = np.zeros((6, 2))
    start[3:] = [[0.05, -0.03], [0.08, 0.02], [-0.04, 0.06]]       # bent distal joints
    sp = SteeredPath(start, 0.03, P)
    # the path starts through the current joint centres: the chain solved on it is the start pose
    assert np.allclose(follow_the_leader(sp.path, [0.03], P).angles[0], start, atol=1e-9)
    seen = {}
    for k in range(400):
        sp.advance(STEP, curvature_from_steering(0.15 * math.sin(k / 60), 0.1, 0.02))
        if k % 50 == 49 and k < 399:                   # (the last one is where the retract begins)
            seen[round(sp.table, 6)] = sp.angles.copy()
    recorded = sp.path
    for _ in range(400):
        sp.retract(STEP)
        key = round(sp.table, 6)
        if key in seen:                                # the same table, the same pose
            assert np.allclose(sp.angles, seen.pop(key), atol=1e-9)
    assert not seen
    assert sp.table == 0.03 and np.array_equal(sp.angles, start)
    tip_error = np.linalg.norm(pose_from_angles(sp.angles, P).tip - pose_from_angles(start, P).tip)
    assert tip_error == 0.0
    assert sp.retract(STEP) is sp.angles and sp.table == 0.03        # and no further
    assert np.array_equal(sp.path.coeffs, recorded.coeffs)           # retracting leaves the path


def test_advancing_after_a_retract_steers_from_where_the_tip_is():
    sp = SteeredPath(np.zeros((6, 2)), 0.02, P)
    for _ in range(300):
        sp.advance(STEP, [4.0, 0.0])                   # bending left
    length = sp.path.length
    for _ in range(100):
        sp.retract(STEP)
    tip_arc = sp.path.closest(world_joint_centres(sp.angles, sp.table, P)[-1])[0]
    sp.advance(STEP, [-4.0, 0.0])                      # now right: the old end is cut off at the tip
    assert sp.path.length < length - 0.04
    assert math.isclose(sp.path.length, tip_arc + STEP, abs_tol=3e-5)     # (and the lead kept ahead)
    assert sp.curvature[0] > 0                         # curvature continues from the path's (C2) ...
    for _ in range(400):
        sp.advance(STEP, [-4.0, 0.0])
    assert math.isclose(sp.curvature[0], -4.0, rel_tol=1e-4)   # ... and then reaches the command


def test_a_step_past_the_table_travel_is_refused_and_changes_nothing():
    sp = SteeredPath(np.zeros((6, 2)), 0.6 - 0.0008, P)
    sp.advance(STEP, [0.0, 0.0])
    before = (sp.table, sp.angles.copy(), sp.path.length)
    with pytest.raises(ValueError, match="table feed"):
        sp.advance(STEP, [2.0, 0.0])
    assert (sp.table, sp.path.length) == (before[0], before[2]) and np.array_equal(sp.angles, before[1])
    with pytest.raises(ValueError, match="ds must be a positive"):
        sp.advance(-STEP, [0.0, 0.0])
    with pytest.raises(ValueError, match="kappa"):
        sp.advance(STEP, [math.nan, 0.0])
    with pytest.raises(ValueError, match="start angles"):
        SteeredPath(np.full((6, 2), 0.7), 0.1, P)


def test_a_chain_that_cannot_follow_is_refused_and_changes_nothing():
    # a path bent far beyond what the joints allow (the bound lifted) stops at a joint limit
    sp = SteeredPath(np.zeros((6, 2)), 0.02, P, min_radius=0.05, max_curvature_rate=1e4)
    with pytest.raises(PlanningError, match="alpha|beta") as caught:
        for _ in range(2000):
            sp.advance(STEP, [20.0, 0.0])
    assert "limit" in str(caught.value)
    table, angles = sp.table, sp.angles.copy()
    with pytest.raises(PlanningError):
        sp.advance(STEP, [20.0, 0.0])
    assert sp.table == table and np.array_equal(sp.angles, angles)
    sp.retract(STEP)                                   # retracting is always allowed
    assert sp.table < table


def test_move_to_and_pose_at_stay_on_the_recorded_path():
    sp = SteeredPath(np.zeros((6, 2)), 0.02, P)
    poses = {}
    for k in range(200):
        sp.advance(STEP, [3.0, -1.0])
        if k % 40 == 39:
            poses[sp.table] = sp.angles.copy()
    furthest = sp.table
    tables = np.array(sorted(poses))
    assert np.allclose(sp.pose_at(tables), np.array([poses[t] for t in tables]), atol=1e-9)
    assert np.allclose(sp.move_to(tables[1]), poses[tables[1]], atol=1e-9)
    assert np.allclose(sp.move_to(furthest), poses[furthest], atol=1e-9)      # back out to the furthest
    with pytest.raises(ValueError, match="off the recorded path"):
        sp.move_to(furthest + 0.001)
    with pytest.raises(ValueError, match="recorded path"):
        sp.pose_at([0.0])
    assert np.array_equal(sp.pose_at([0.02])[0], np.zeros((6, 2)))


def test_pursuit_steers_on_the_arc_through_the_next_target_ahead():
    frame = np.eye(3)                                   # heading +x, y left, z up
    tip = np.zeros(3)
    behind, left_up = [-0.05, 0.0, 0.0], [0.1, 0.02, -0.01]
    yaw, pitch = pursuit_rates(tip, frame, [behind, left_up], 0.02)
    d2 = 0.1 ** 2 + 0.02 ** 2 + 0.01 ** 2
    assert yaw == pytest.approx(2 * 0.02 / d2 * 0.02) and pitch == pytest.approx(-2 * 0.01 / d2 * 0.02)
    # the circle of that curvature tangent to the heading at the tip passes through the target
    k = np.array([0.0, yaw, pitch]) / 0.02
    centre = k / (k @ k)                                # 1/kappa along the normal it turns towards
    assert np.linalg.norm(np.array(left_up) - centre) == pytest.approx(1 / np.linalg.norm(k), rel=1e-9)
    assert pursuit_rates(tip, frame, [[0.2, 0.0, 0.0]], 0.02) == (0.0, 0.0)        # dead ahead: straight on
    assert pursuit_rates(tip, frame, [behind, [0.005, 0.01, 0.0]], 0.02) == (0.0, 0.0)   # none 10 mm ahead
    assert pursuit_rates(tip, frame, [[0.01001, 0.05, 0.0]], 0.02, max_rate=0.3) == (0.3, 0.0)   # clipped


def test_the_path_keeps_the_chain_s_joint_centres_where_its_angles_put_them():
    params = RobotParams()
    path = SteeredPath(np.zeros((6, 2)), 0.05, params)
    for k in range(40):
        path.advance(0.002, [3.0 * math.sin(k / 7.0), 1.5])
        assert np.abs(path.centres - world_joint_centres(path.angles, path.table, params)).max() < 1e-9
    path.retract(0.03)
    assert np.abs(path.centres - world_joint_centres(path.angles, path.table, params)).max() < 1e-9
    path.move_to(path.start_table)
    assert np.array_equal(path.centres, world_joint_centres(np.zeros((6, 2)), 0.05, params))
