"""Follow-the-leader planning: on-path guarantee, limits, obstacles, refusals, joint moves."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from model import kinematics as kin
from model import planning as pl
from model.obstacles import Box, Cylinder, Sphere, backbone_clearance, sphere_clearances

STRAIGHT = np.zeros((6, 2))


def random_tip_path(rng, params, table=0.0, segments=5, step=0.06, max_turn_deg=12.0):
    """Seeded random 3D waypoints ahead of the straight arm's tip, turning at most ``max_turn_deg``
    per ``step`` m (curvature ~3.5 1/m at most: about 20 deg per joint, inside the 34 deg limits)."""
    tip = np.array([table + params.link_length_array().sum(), 0.0, 0.0])
    heading = np.array([1.0, 0.0, 0.0])
    points = []
    p = tip.copy()
    for _ in range(segments):
        axis = np.cross(heading, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        turn = np.radians(rng.uniform(-max_turn_deg, max_turn_deg))
        k = axis
        heading = (heading * np.cos(turn) + np.cross(k, heading) * np.sin(turn)
                   + k * (k @ heading) * (1.0 - np.cos(turn)))
        p = p + step * heading
        points.append(p)
    return np.array(points)


def world_centres(angles, table, params, chunk=2000):
    """O_m1..O_m7 (N, 7, 3) in the world frame straight from kinematics.pose_from_angles."""
    out = []
    for k in range(0, len(angles), chunk):
        c = kin.pose_from_angles(angles[k:k + chunk], params).joint_centers.copy()
        c[..., 0] += table[k:k + chunk, None]
        out.append(c)
    return np.concatenate(out)


def path_deviation(path, points, spacing=2e-5):
    """Distance of each of ``points`` (..., 3) to the path, by a dense independent sampling."""
    s = np.arange(0.0, path.length + 0.25, spacing)
    tree = cKDTree(path.point(s))
    d, _ = tree.query(points.reshape(-1, 3))
    return d.reshape(points.shape[:-1])


@pytest.fixture(scope="module")
def fast_limits():
    return pl.PlanLimits(path_speed=0.05, path_accel=0.2, table_accel=0.3, tension_dt=0.05)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_every_joint_centre_stays_on_random_paths(params, fast_limits, seed):
    rng = np.random.default_rng(seed)
    table0 = rng.uniform(0.0, 0.05)
    waypoints = random_tip_path(rng, params, table=table0)
    plan = pl.plan_tip_path(waypoints, STRAIGHT, table0, params, fast_limits)
    assert plan.report.ok, plan.report.summary()
    centres = world_centres(plan.angles, plan.table, params)          # every sample
    dev = path_deviation(plan.path, centres)
    assert dev.max() < 0.5e-3, f"deviation {dev.max() * 1e3:.3f} mm"
    # The planner's own (exact) measure agrees, and is round-off.
    assert plan.report.max_deviation.max() < 1e-9
    # The tip ends on the last waypoint, and the first sample is the current state.
    assert np.linalg.norm(centres[-1, -1] - waypoints[-1]) < 1e-9
    np.testing.assert_array_equal(plan.angles[0], STRAIGHT)
    assert plan.table[0] == table0
    # The joints really bend (the test is not vacuous) and stay inside the limits.
    assert np.abs(plan.angles).max() > np.radians(5.0)
    kin.check_within_limits(plan.angles, params)


def test_limits_hold_at_every_sample(params):
    rng = np.random.default_rng(7)
    waypoints = random_tip_path(rng, params, segments=4, max_turn_deg=15.0)
    limits = pl.PlanLimits(path_speed=0.04, path_accel=0.1, joint_rate=0.08, table_speed=0.035, table_accel=0.2,
                           tension_dt=0.05)
    plan = pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, limits)
    dt = plan.dt
    assert np.allclose(np.diff(plan.times), dt)
    kin.check_within_limits(plan.angles, params)
    rates = np.abs(np.diff(plan.angles, axis=0)) / dt
    assert rates.max() <= 0.08 * (1 + 1e-9)
    assert rates.max() > 0.07                       # the rate limit is what shaped the motion
    v_table = np.diff(plan.table) / dt
    assert v_table.min() >= -1e-12 and v_table.max() <= 0.035 * (1 + 1e-9)
    assert np.abs(np.diff(plan.table, 2)).max() / dt ** 2 <= 0.2 * (1 + 1e-6)
    lo, hi = params.table_travel
    assert plan.table.min() >= lo and plan.table.max() <= hi
    # Tip speed and acceleration along the path, from the tip positions themselves.
    tips = world_centres(plan.angles, plan.table, params)[:, -1]
    arc, dist = plan.path.closest(tips, guess_arc=plan.tip_arc)
    assert dist.max() < 1e-9
    v_tip = np.diff(arc) / dt
    assert v_tip.max() <= 0.04 * (1 + 1e-6)
    assert np.abs(np.diff(arc, 2)).max() / dt ** 2 <= 0.1 * (1 + 1e-3)
    # Starts and ends at rest.
    assert np.abs(plan.rates[[0, -1]]).max() < 1e-3 and abs(v_table[0]) < 1e-3 and abs(v_table[-1]) < 1e-3


def test_chain_angles_reproduce_the_centres_through_eq_2_and_eqs_14_15(params):
    rng = np.random.default_rng(11)
    waypoints = random_tip_path(rng, params, segments=6, max_turn_deg=14.0)
    path = pl.tip_path(waypoints, STRAIGHT, 0.0, params)
    taus = np.linspace(0.0, 0.3, 31)
    res = pl.follow_the_leader(path, taus, params)
    assert not res.status.any()
    # Link directions -> eq 2 frames -> eqs 14-15 angles, with the kinematics module itself.
    lengths = params.link_length_array()
    u_x = np.diff(res.centres, axis=1) / lengths[1:, None]
    frames = kin.frames_from_link_directions(u_x)
    np.testing.assert_allclose(kin.angles_from_pose(SimpleNamespace(link_frames=frames)), res.angles, atol=1e-12)
    # ... and the forward kinematics of those angles puts every centre back where it was.
    centres = kin.pose_from_angles(res.angles, params).joint_centers
    centres[..., 0] += taus[:, None]
    np.testing.assert_allclose(centres, res.centres, atol=1e-12)
    # Consecutive centres are exactly one link apart, all on the path.
    np.testing.assert_allclose(np.linalg.norm(np.diff(res.centres, axis=1), axis=-1), np.broadcast_to(lengths[1:], (31, 6)),
                               atol=1e-12)
    assert path_deviation(path, res.centres[:, 1:]).max() < 3e-5


def test_path_starts_along_the_backbone_and_has_arc_length_parameter(params):
    waypoints = pl.paper_continuous_path(params, 0.1)
    path = pl.tip_path(waypoints, STRAIGHT, 0.1, params)
    tip_x = 0.1 + params.link_length_array().sum()
    assert path.straight_length == pytest.approx(tip_x - 0.1)
    s = np.linspace(0.0, path.straight_length, 50)
    np.testing.assert_allclose(path.point(s), np.stack([0.1 + s, 0 * s, 0 * s], axis=1), atol=1e-12)
    np.testing.assert_allclose(path.tangent(path.straight_length + 1e-9), [1.0, 0.0, 0.0], atol=1e-6)
    assert path.curvature(path.straight_length + 1e-6) < 1e-3              # C2 join
    fine = np.linspace(path.straight_length, path.length, 20001)
    chord = np.linalg.norm(np.diff(path.point(fine), axis=0), axis=1)
    np.testing.assert_allclose(chord, np.diff(fine), rtol=1e-6)
    np.testing.assert_allclose(path.point(path.waypoint_arcs), waypoints, atol=1e-12)


def test_bent_start_threads_the_current_backbone(params, fast_limits):
    start = STRAIGHT.copy()
    start[4] = [0.08, -0.05]
    start[5] = [0.12, 0.04]
    pose = kin.pose_from_angles(start, params)
    tip, u6 = pose.tip + [0.02, 0, 0], pose.link_frames[6][:, 0]
    waypoints = [tip + 0.08 * u6, tip + 0.16 * u6 + [0.0, 0.01, 0.0]]
    plan = pl.plan_tip_path(waypoints, start, 0.02, params, fast_limits)
    np.testing.assert_allclose(plan.angles[:3], np.broadcast_to(start, (3, 6, 2)), atol=2e-6)
    dev = path_deviation(plan.path, world_centres(plan.angles, plan.table, params))
    assert dev.max() < 0.5e-3


def test_bent_first_joint_leaves_o_m1_off_the_path_and_is_refused(params, fast_limits):
    start = STRAIGHT.copy()
    start[0] = [0.1, 0.0]
    pose = kin.pose_from_angles(start, params)
    u6 = pose.link_frames[6][:, 0]
    with pytest.raises(pl.PlanningError, match="O_m1 leaves the path") as err:
        pl.plan_tip_path([pose.tip + 0.1 * u6, pose.tip + 0.2 * u6], start, 0.0, params, fast_limits)
    assert err.value.reason == "deviation" and err.value.time > 0.0
    assert err.value.problems[0].joint == 1


@pytest.mark.parametrize("shape", ["sphere", "box", "cylinder"])
def test_obstacle_on_the_path_is_refused_with_time_and_waypoint(params, fast_limits, shape):
    waypoints = pl.paper_continuous_path(params)
    path = pl.tip_path(waypoints, STRAIGHT, 0.0, params)
    s_ob = path.start_tip_arc + 0.15
    c = path.point(s_ob)
    ob = {"sphere": Sphere(c, 0.01, "ball"),
          "box": Box(c, (0.01, 0.01, 0.01), name="crate"),
          "cylinder": Cylinder(c - [0, 0.05, 0], c + [0, 0.05, 0], 0.005, "rod")}[shape]
    with pytest.raises(pl.PlanningError, match=f"obstacle '{ob.name}'") as err:
        pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, fast_limits, obstacles=[ob])
    e = err.value
    assert e.reason == "collision" and e.problems[0].obstacle == ob.name
    assert abs(e.waypoint - int(path.nearest_waypoint(s_ob))) <= 1
    plan = e.plan
    k = int(np.searchsorted(plan.times, e.time))
    # At the reported time the tip is about to touch: within tube radius + obstacle size (+ the check spacing).
    gap = np.linalg.norm(world_centres(plan.angles[k:k + 1], plan.table[k:k + 1], params)[0, -1] - c)
    assert gap < params.disc_radius + 0.012 + 0.002
    # Half a second earlier it was clear.
    k0 = int(np.searchsorted(plan.times, e.time - 0.5))
    cen = world_centres(plan.angles[k0:k0 + 1], plan.table[k0:k0 + 1], params)
    assert backbone_clearance(ob, cen, [[plan.table[k0], 0, 0]], params.disc_radius).min() > 0.0
    assert e.report.min_clearance < 0.0


def test_obstacle_beside_the_path_is_cleared_and_measured(params, fast_limits):
    waypoints = pl.paper_continuous_path(params)
    path = pl.tip_path(waypoints, STRAIGHT, 0.0, params)
    c = path.point(path.start_tip_arc + 0.15) + [0.0, 0.1, 0.0]
    plan = pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, fast_limits, obstacles=[Sphere(c, 0.02)])
    # The backbone passes ~0.1 m from the centre: clearance ~0.1 - 0.02 - 0.024 m (conservative by <= 2 mm).
    assert 0.1 - 0.02 - params.disc_radius - 0.004 < plan.report.min_clearance < 0.1 - 0.02 - params.disc_radius


def test_required_clearance_is_enforced(params, fast_limits):
    waypoints = pl.paper_continuous_path(params)
    path = pl.tip_path(waypoints, STRAIGHT, 0.0, params)
    c = path.point(path.start_tip_arc + 0.15) + [0.0, 0.06, 0.0]
    ob = Sphere(c, 0.02, "post")
    pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, fast_limits, obstacles=[ob])
    strict = dataclasses.replace(fast_limits, min_clearance=0.03)
    with pytest.raises(pl.PlanningError, match="'post'"):
        pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, strict, obstacles=[ob])


def test_too_sharp_a_turn_is_refused_naming_joint_waypoint_and_time(params, fast_limits):
    tip = np.array([params.link_length_array().sum(), 0.0, 0.0])
    waypoints = [tip + [0.05, 0, 0], tip + [0.07, 0.08, 0], tip + [0.07, 0.2, 0]]
    with pytest.raises(pl.PlanningError, match=r"beta_\d reaches .* near waypoint \d") as err:
        pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, fast_limits)
    e = err.value
    assert e.reason == "joint_limit" and e.time is not None and 0 <= e.waypoint <= 2
    assert "curvature" in str(e)
    preview = pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, fast_limits, check=False)
    assert not preview.report.ok and preview.report.problems[0].kind == "joint_limit"


def test_table_travel_and_tension_limits_are_reported(params, fast_limits):
    with pytest.raises(pl.PlanningError, match="outside its travel") as err:
        pl.plan_tip_path(pl.paper_continuous_path(params, 0.45), STRAIGHT, 0.45, params, fast_limits)
    assert err.value.reason == "table_travel" and err.value.time > 0.0
    weak = params.model_copy(update={"max_tension": 30.0})
    with pytest.raises(pl.PlanningError, match=r"cable C\d+ needs .* N, outside \[10, 30\] N") as err:
        pl.plan_tip_path(pl.paper_continuous_path(weak), STRAIGHT, 0.0, weak, fast_limits)
    assert err.value.reason == "tension" and err.value.problems[0].cable is not None


def test_report_tensions_are_within_pretension_and_max(params, fast_limits):
    plan = pl.plan_tip_path(pl.paper_continuous_path(params), STRAIGHT, 0.0, params, fast_limits)
    r = plan.report
    assert r.ok
    assert np.nanmax(r.tension_max) <= params.max_tension
    assert np.nanmin(r.tension_min) > 0.9 * params.pretension      # friction may dip the motor side a little


def test_paper_continuous_path_bends_the_distal_pitch_joints(params):
    waypoints = pl.paper_continuous_path(params)
    plan = pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params)
    assert plan.report.ok
    peak = np.degrees(np.abs(plan.angles).max(axis=0))       # (6, 2)
    assert 12.0 <= peak[3:, 0].max() <= 22.0
    assert peak[:, 1].max() < 1e-6                           # a vertical-plane motion: no yaw
    assert peak[3:, 0].min() > 3.0 * peak[:3, 0].max()       # alpha_4..alpha_6 move the most
    assert 0.2 <= plan.table[-1] - plan.table[0] <= 0.35


def test_tip_directions_are_followed(params, fast_limits):
    waypoints = pl.paper_continuous_path(params)
    directions = [None] * len(waypoints)
    directions[5] = [1.0, 0.0, 0.35]                          # steeper than the free path there
    directions[-1] = [1.0, 0.0, -0.1]
    path = pl.tip_path(waypoints, STRAIGHT, 0.0, params, directions)
    free = pl.tip_path(waypoints, STRAIGHT, 0.0, params)
    for k in (5, len(waypoints) - 1):
        want = np.array(directions[k]) / np.linalg.norm(directions[k])
        np.testing.assert_allclose(path.tangent(path.waypoint_arcs[k]), want, atol=1e-9)
        assert free.tangent(free.waypoint_arcs[k]) @ want < np.cos(np.radians(1.0))
    np.testing.assert_allclose(path.point(path.waypoint_arcs), waypoints, atol=1e-12)
    plan = pl.plan_tip_path(waypoints, STRAIGHT, 0.0, params, fast_limits, directions=directions)
    assert plan.report.ok
    with pytest.raises(pl.PlanningError, match="direction of waypoint 2"):
        pl.tip_path(waypoints, STRAIGHT, 0.0, params, [None, None, [0, 0, 0]] + [None] * (len(waypoints) - 3))


def test_bad_waypoints_are_refused_with_their_index(params):
    tip = np.array([params.link_length_array().sum(), 0.0, 0.0])
    with pytest.raises(pl.PlanningError, match="waypoint 2 coincides with waypoint 1") as err:
        pl.plan_tip_path([tip + [0.05, 0, 0], tip + [0.1, 0, 0], tip + [0.1, 0, 0]], STRAIGHT, 0.0, params)
    assert err.value.waypoint == 2
    with pytest.raises(pl.PlanningError, match="waypoint 1 is not finite"):
        pl.plan_tip_path([tip + [0.05, 0, 0], [np.nan, 0, 0]], STRAIGHT, 0.0, params)
    with pytest.raises(pl.PlanningError, match="shape"):
        pl.plan_tip_path(np.zeros((2, 2)), STRAIGHT, 0.0, params)
    outside = STRAIGHT.copy()
    outside[2, 1] = 1.0
    with pytest.raises(pl.PlanningError, match="beta_3"):
        pl.plan_tip_path([tip + [0.05, 0, 0]], outside, 0.0, params)


# ---------------------------------------------------------------------------- joint-space moves
def test_joint_move_is_synchronised_smooth_and_within_limits(params, rng):
    lim = params.joint_limit_array() * 0.9
    start, goal = rng.uniform(lim[..., 0], lim[..., 1], size=(2, 6, 2))
    limits = pl.PlanLimits(joint_rate=0.4, joint_accel=0.8, tension_dt=0.05)
    move = pl.plan_joint_move(start, goal, params, limits)
    assert move.report.ok, move.report.summary()
    np.testing.assert_allclose(move.angles[0], start, atol=1e-15)
    np.testing.assert_allclose(move.angles[-1], goal, atol=1e-12)
    # Synchronised: every angle is at the same fraction of its own move at every sample.
    frac = (move.angles - start) / (goal - start)
    np.testing.assert_allclose(frac, np.broadcast_to(frac[:, :1, :1], frac.shape), atol=1e-12)
    dt = move.dt
    fd = np.abs(np.diff(move.angles, axis=0)) / dt
    assert fd.max() <= 0.4 * (1 + 1e-9) and fd.max() > 0.3
    acc = np.abs(np.diff(move.angles, 2, axis=0)) / dt ** 2
    assert acc.max() <= 0.8 * (1 + 1e-3)
    assert np.abs(move.rates[[0, -1]]).max() == 0.0 and np.abs(move.accels[[0, -1]]).max() < 1e-12
    np.testing.assert_allclose(np.gradient(move.angles, dt, axis=0)[1:-1], move.rates[1:-1], atol=1e-5)
    kin.check_within_limits(move.angles, params)


def test_joint_move_refuses_goal_outside_limits_and_collisions(params):
    goal = STRAIGHT.copy()
    goal[3, 0] = 0.7
    with pytest.raises(pl.PlanningError, match="goal: alpha_4"):
        pl.plan_joint_move(STRAIGHT, goal, params)
    goal[3, 0] = -0.5                                        # pitch up: the tip rises
    tip = kin.pose_from_angles(goal, params).tip
    with pytest.raises(pl.PlanningError, match="obstacle 'lamp'") as err:
        pl.plan_joint_move(STRAIGHT, goal, params, obstacles=[Sphere(tip + [0, 0, 0.03], 0.01, "lamp")])
    assert err.value.reason == "collision" and err.value.time > 0.0 and err.value.waypoint is None


# ---------------------------------------------------------------------------- obstacles
def test_signed_distances_are_exact_on_known_points():
    s = Sphere((1.0, 0.0, 0.0), 0.5)
    np.testing.assert_allclose(s.distance([[1, 0, 0], [2, 0, 0], [1, 0.5, 0]]), [-0.5, 0.5, 0.0])
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])     # box axes: x along world y
    b = Box((0, 0, 0), (0.3, 0.1, 0.2), rotation=rot)
    np.testing.assert_allclose(b.distance([[0, 0, 0], [0, 0.5, 0], [0.5, 0, 0], [0.2, 0.4, 0.3]]),
                               [-0.1, 0.2, 0.4, np.sqrt(0.1 ** 2 + 0.1 ** 2 + 0.1 ** 2)])
    c = Cylinder((0, 0, 0), (0, 0, 1), 0.2)
    np.testing.assert_allclose(c.distance([[0, 0, 0.5], [0.5, 0, 0.5], [0, 0, 1.5], [0.5, 0, 1.4], [0.1, 0, 0.5]]),
                               [-0.2, 0.3, 0.5, 0.5, -0.1])


def test_backbone_clearance_is_conservative(params, rng):
    angles = rng.uniform(-0.5, 0.5, size=(20, 6, 2))
    centres = kin.pose_from_angles(angles, params).joint_centers
    base = np.zeros((20, 3))
    ob = Box((0.3, 0.05, 0.0), (0.03, 0.02, 0.05))
    fast = backbone_clearance(ob, centres, base, params.disc_radius, spacing=0.004)
    fine = backbone_clearance(ob, centres, base, params.disc_radius, spacing=0.0001) + 0.00005
    assert np.all(fast <= fine + 1e-12) and np.all(fine - fast <= 0.004)


def test_sphere_clearances_are_exact_and_agree_with_the_sampled_clearance(params, rng):
    angles = rng.uniform(-0.5, 0.5, size=(6, 2))
    centres = kin.pose_from_angles(angles, params).joint_centers
    base = np.zeros(3)
    spheres = [Sphere(tuple(rng.uniform([0.0, -0.2, -0.2], [0.8, 0.2, 0.2])), float(rng.uniform(0.005, 0.05)),
                      f"s{k}") for k in range(12)]
    exact = sphere_clearances([s.center for s in spheres], [s.radius for s in spheres], centres, base,
                              params.disc_radius)
    assert exact.shape == (12, 7)
    for k, s in enumerate(spheres):
        fine = backbone_clearance(s, centres, base, params.disc_radius, spacing=1e-5) + 0.5e-5
        # the sampled clearance approaches the exact one from above within the sampling's reach
        assert np.all(fine >= exact[k] - 1e-12) and np.all(fine - exact[k] <= 1e-6), (k, fine - exact[k])
    # a sphere touching a link's middle: clearance zero there
    mid, along = 0.5 * (centres[2] + centres[3]), centres[3] - centres[2]
    normal = np.cross(along, [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    touching = sphere_clearances([mid + (0.03 + params.disc_radius) * normal], [0.03], centres, base,
                                 params.disc_radius)
    assert abs(touching[0, 3]) < 1e-12 and touching.min() > -1e-12


def test_the_deviation_oracle_sees_a_small_angle_error(params, fast_limits):
    plan = pl.plan_tip_path(pl.paper_continuous_path(params), STRAIGHT, 0.0, params, fast_limits)
    wrong = plan.angles.copy()
    wrong[:, 1, 0] += 0.01                                   # 0.01 rad on alpha_2 moves O_m3.. off the path
    dev = path_deviation(plan.path, world_centres(wrong, plan.table, params))
    assert dev[:, 2:].max() > 0.5e-3


@pytest.mark.parametrize("waypoints, message", [
    ([[0.0, 0.0, 0.0]], "waypoint 0 .* is not ahead of the tip"),
    ([[-5.0, 0.0, 0.0]], "waypoint 0 .* is not ahead of the tip"),
    ([[1e6, 0.0, 0.0]], "waypoint 0 is 1000000.000 m from the ground origin, beyond the reach"),
])
def test_waypoints_behind_the_tip_or_out_of_reach_are_refused(params, waypoints, message):
    with pytest.raises(pl.PlanningError, match=message) as err:
        pl.plan_tip_path(np.array(waypoints), STRAIGHT, 0.0, params)
    assert err.value.waypoint == 0
