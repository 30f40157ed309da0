"""The plant's physics: open-loop accuracy, cable tension law, statics, friction, drives."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import MOTOR_STALL, DriverState, MotorCommand
from drivers.sim.calibrate import open_loop_command
from model.dynamics import static_tensions
from model.export import cable_length_offsets
from model.kinematics import CABLE_IN_JOINT, cable_jacobian, cable_lengths, cable_zero_lengths
from model.params import JOINT_CABLES
from sim_helpers import ZERO, make_driver, move_open_loop, ramp

DEG = np.pi / 180.0
TABLE2_30 = np.radians([[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [30, 0]])
TABLE5 = {k: np.radians([[0, 0], [0, 0], [k, -k], [k, k], [-k, k], [-k, -k]]) for k in (5, 15)}
RANDOM = np.random.default_rng(7).uniform(-12.0, 12.0, (6, 2)) * DEG


def nominal_free_lengths(params):
    return params.cable_base_length + cable_length_offsets(params) + cable_zero_lengths(params)


# ---------------------------------------------------------------------------- open loop
@pytest.mark.parametrize("target", [TABLE2_30, TABLE5[15], RANDOM], ids=["table2-30deg", "table5-15deg", "random"])
def test_ideal_open_loop_reaches_the_target(ideal, target):
    truth = move_open_loop(ideal, target)
    err = np.degrees(np.abs(truth.angles - target)).max()
    assert err < 0.01, f"ideal robot missed its open-loop target by {err:.4f} deg"
    assert np.abs(truth.joint_rates).max() < 1e-3                     # at rest


def test_prototype_open_loop_misses_by_the_papers_order(prototype):
    """Tenths of a degree, growing with angle (Table 5: 5 deg and 15 deg cases)."""
    errors = {}
    for k, target in TABLE5.items():
        truth = move_open_loop(prototype, target)
        driven = target != 0.0
        errors[k] = np.degrees(np.abs(truth.angles - target))[driven]
    # The paper's open loop: mean |error| 0.34 deg at 5 deg, 0.72 deg at 15 deg, max 1.09 deg.
    assert 0.05 < errors[5].mean() < 0.6
    assert 0.2 < errors[15].mean() < 1.5 and errors[15].max() < 3.0
    assert errors[15].mean() > 1.5 * errors[5].mean()


# ---------------------------------------------------------------------------- cables
def test_tension_law_slack_and_over_tightening(ideal):
    """T = EA (path - l) / l while taut; a cable paid out goes slack and reads zero; hauling the
    three cables of joint 6 in together raises each by its stiffness EA / l times the haul."""
    params = ideal.config.robot
    base = open_loop_command(ZERO, params)
    ramp(ideal, base, 0.3)
    ideal.advance(1.5)                                  # at rest: the material damping is ~0
    t0 = ideal.truth()
    taut = t0.tensions > 0
    law = params.cable_axial_stiffness * t0.stretch / t0.free_lengths
    np.testing.assert_allclose(t0.tensions[taut], law[taut], rtol=1e-4)
    f0 = ideal.read().cable_forces
    # Over-tightening: common mode of joint 6 (the arm stays straight, only the tensions rise).
    haul = 50e-6
    cables = JOINT_CABLES[5]
    goal = base.copy()
    goal[cables] -= haul
    ramp(ideal, goal, 0.2)
    ideal.advance(0.5)
    rise = ideal.read().cable_forces[cables] - f0[cables]
    expected = params.cable_axial_stiffness * haul / nominal_free_lengths(params)[cables]
    np.testing.assert_allclose(rise, expected, rtol=0.03)
    # Paid out too far: joint 6's cables all paid out 3 mm. The last link sags until one cable
    # takes its weight again; the others are slack (zero tension, negative stretch) and read 0.
    goal[cables] = base[cables] + 0.003
    ramp(ideal, goal, 0.2)
    ideal.advance(0.5)
    t1, f1 = ideal.truth(), ideal.read()
    slack = cables[t1.tensions[cables] == 0.0]
    assert len(slack) >= 2 and (t1.stretch[slack] < 0.0).all()
    assert (f1.cable_forces[slack] == 0.0).all()
    assert np.degrees(np.abs(t1.angles[5])).max() > 1.0                 # the last link sagged
    ramp(ideal, base, 0.3)


def test_tensions_never_negative_through_slack_and_snap(prototype):
    """Pay the cables of joints 4-6 out fast, then haul them back, twice: the true tension (motor
    side and in every gap) never goes negative, and the slack cables' transducers read ~0."""
    params = prototype.config.robot
    base = open_loop_command(ZERO, params)
    ramp(prototype, base, 0.3)
    cables = JOINT_CABLES[3:].ravel()
    lowest, seg_lowest, slack_reads = np.inf, np.inf, []
    for shift, duration in ((0.004, 0.1), (0.0, 0.1), (0.004, 0.05), (0.0, 0.05)):
        goal = base.copy()
        goal[cables] += shift
        start = prototype.plant.motor_setpoints
        for k in range(1, int(round(duration / 0.001)) + 1):
            prototype.write(MotorCommand(start + (goal - start) * (k * 0.001 / duration), 0.1))
            prototype.advance(0.001)
            truth = prototype.truth()
            lowest = min(lowest, truth.tensions.min())
            seg_lowest = min(seg_lowest, truth.segment_tensions.min())
        prototype.advance(0.3)
        if shift:
            truth, frame = prototype.truth(), prototype.read()
            slack = cables[truth.tensions[cables] == 0.0]
            assert len(slack) >= 4
            slack_reads.append(frame.cable_forces[slack])
    assert lowest >= 0.0 and seg_lowest >= 0.0
    assert np.abs(np.concatenate(slack_reads)).max() < 0.5             # offset 0.1 N, noise 0.05 N


def test_path_geometry_is_the_as_built_one(ideal, prototype):
    """The ideal plant's cable paths are the nominal ones; the prototype's differ (tolerances)."""
    for drv, same in ((ideal, True), (prototype, False)):
        truth = drv.truth()
        params = drv.config.robot
        nominal = params.cable_base_length + cable_length_offsets(params) + cable_lengths(truth.angles, params)
        diff = np.abs(truth.path_lengths - nominal).max()
        assert (diff < 1e-9) if same else (diff > 1e-5), diff


# ---------------------------------------------------------------------------- statics
def test_ideal_tensions_at_rest_equal_the_inverse_dynamics(ideal):
    target = TABLE5[15]
    move_open_loop(ideal, target)
    frame = ideal.read()
    expected = static_tensions(target, ideal.config.robot).tensions
    np.testing.assert_allclose(frame.cable_forces, expected, rtol=1e-3, atol=0.01)


def test_prototype_tensions_at_rest_agree_with_the_model_within_its_errors(prototype):
    """At rest the measured tensions hold the arm against gravity as the model says: the joint
    torques -J^T T (nominal J at the measured angles) match model.inverse_dynamics within what
    the error sources allow: capstan friction (a segment's tension is within e^(+-mu theta) of
    the motor side), the transducers' offset and noise, the E_fir moment arms and the masses."""
    cfg = prototype.config
    params = cfg.robot
    target = TABLE5[15]
    move_open_loop(prototype, target)
    frame = prototype.read()
    a, t = frame.joint_angles, frame.cable_forces
    jac = cable_jacobian(a, params)                                    # (18, 12)
    measured, model = -(jac.T @ t), static_tensions(a, params).joint_forces
    gamma = np.arccos(np.cos(a[:, 0]) * np.cos(a[:, 1]))
    theta = np.repeat(np.cumsum(gamma) - 0.5 * gamma, 2)               # turning from the motor to gap i
    friction = np.abs(jac) * (t[:, None] * np.expm1(cfg.cables.hole_friction * theta)[None, :])
    sensors = np.abs(jac) * 3.0 * (cfg.sensors.force_offset_sigma + cfg.sensors.force_noise)
    play = 0.5 * (cfg.cables.hole_diameter + 3.0 * cfg.cables.hole_diameter_sigma - params.cable_diameter)
    efir = t[:, None] * np.repeat(CABLE_IN_JOINT.T, 2, axis=1) * play
    bound = (friction + sensors + efir).sum(axis=0) + 3.0 * cfg.tolerances.mass_sigma * np.abs(model)
    assert (np.abs(measured - model) <= bound).all(), np.c_[measured, model, bound]
    # and the bound is not vacuous: gravity torques are several times larger at the base
    assert np.abs(model[0]) > 3.0 * bound[0]


# ---------------------------------------------------------------------------- friction, E_sec
def test_capstan_friction_leaves_hysteresis():
    """Approaching the same command from opposite sides ends at different angles with friction
    (mu = 0.14, the Dahl state remembers the last slip), at the same angles without."""
    rest = {}
    for mu in (0.0, 0.14):
        drv = make_driver("ideal", cables={"hole_friction": mu})
        params = drv.config.robot
        ends = []
        for side in (+1, -1):
            ramp(drv, open_loop_command(np.array([[0, 0]] * 5 + [[(10 + side * 10) * DEG, side * 5 * DEG]]), params), 0.5)
            drv.advance(0.2)
            ramp(drv, open_loop_command(np.array([[0, 0]] * 5 + [[10 * DEG, 0]]), params), 0.5)
            drv.advance(0.8)
            ends.append(drv.truth().angles[5])
            sigma = drv.truth().friction_state
        drv.close()
        rest[mu] = np.degrees(np.abs(ends[0] - ends[1])).max()
        assert np.abs(sigma).max() <= 1.0
    assert rest[0.0] < 2e-4, rest
    assert rest[0.14] > 10 * 2e-4, rest


def test_axial_compression_follows_the_cable_forces(prototype):
    truth = prototype.truth()
    k = prototype.config.joints.axial_stiffness
    axial = (truth.segment_tensions).sum(axis=1)                        # ~ axial force, small angles
    np.testing.assert_allclose(truth.axial_compression, axial / k, rtol=0.05)
    assert truth.axial_compression[0] > truth.axial_compression[5] > 0.0


# ---------------------------------------------------------------------------- drives
def test_drive_speed_limit_and_settling(ideal):
    params = ideal.config.robot
    base = open_loop_command(ZERO, params)
    ramp(ideal, base, 0.2)
    ideal.advance(0.3)
    goal = base.copy()
    goal[[0, 6, 12]] += 0.004                                           # a 4 mm step, paid out
    ideal.write(MotorCommand(goal, 0.0))
    speeds = []
    for _ in range(150):
        ideal.advance(0.001)
        speeds.append(np.abs(ideal.truth().motor_velocities).max())
    assert max(speeds) <= ideal.config.motors.max_speed * (1 + 1e-9)
    assert max(speeds) > 0.9 * ideal.config.motors.max_speed           # the limit is what bounds it
    ideal.advance(0.2)
    np.testing.assert_allclose(ideal.read().motor_positions, goal, atol=1.5e-6)


def test_drive_stalls_at_its_current_limit_and_faults():
    """Hauling joint 1's three cables in by 4 mm would need ~350 N each. A drive never hauls in
    against a tension at its current limit (the gearbox then holds), it does not chatter there,
    and one held back for ``stall_time`` raises MOTOR_STALL, which turns the drives off."""
    drv = make_driver("ideal")
    base = open_loop_command(ZERO, drv.config.robot)
    ramp(drv, base, 0.2)
    goal = base.copy()
    goal[JOINT_CABLES[0]] -= 0.004
    f_max = drv.config.motors.max_force
    start = drv.plant.motor_setpoints
    held_speeds, steps, before = [], 0, drv.truth()
    while drv.state is DriverState.ACTIVE and steps < 3000:
        s = min(1.0, steps / 300)
        drv.write(MotorCommand(start + (goal - start) * s, 0.1))
        drv.advance(0.001)
        steps += 1
        truth = drv.truth()
        at_limit = before.tensions >= f_max            # the tension the drive saw in this step
        assert (truth.motor_velocities[at_limit] >= 0.0).all()          # no haul-in at the limit
        held_speeds.extend(np.abs(truth.motor_velocities[at_limit]))
        before = truth
    stalls = [f for f in drv.faults() if f.code == MOTOR_STALL]
    assert stalls and drv.state is DriverState.INACTIVE and not drv.plant.drives_on
    assert {f.source for f in stalls} <= {"motor C1", "motor C7", "motor C13"}
    assert steps * 0.001 >= drv.config.motors.stall_time
    assert held_speeds and max(held_speeds) < 1e-3                      # held still, no chatter
    truth = drv.truth()
    assert (truth.tensions[JOINT_CABLES[0]] >= 0.95 * f_max).all()
    assert (truth.motor_positions[JOINT_CABLES[0]] > goal[JOINT_CABLES[0]] + 1e-4).all()   # not reached
    drv.reset()
    drv.enable()                                                        # setpoints restart where it stalled
    np.testing.assert_allclose(drv.plant.motor_setpoints, truth.motor_positions)
    drv.close()


def test_table_moves_at_its_speed_limit(ideal):
    params = ideal.config.robot
    positions = ideal.read().motor_positions
    start = ideal.truth().table_position
    ideal.write(MotorCommand(positions, start + 0.05))
    ideal.advance(0.5)
    mid = ideal.truth().table_position
    assert 0.5 * params.table_max_speed * 0.5 < mid - start <= params.table_max_speed * 0.5 + 1e-4
    ideal.advance(1.5)
    assert abs(ideal.read().table_position - (start + 0.05)) < 1e-4
    ideal.write(MotorCommand(positions, start))
    ideal.advance(2.0)


def test_radial_play_shortens_the_path_at_every_bent_hole():
    """E_fir alone (rigid joints, exact holes): the path is the nominal hole-to-hole path minus
    2 delta_h sin(theta/2) at each of the two holes of every gap it crosses, theta ~ gamma/2."""
    drv = make_driver("ideal", cables={"hole_diameter": 0.0012})
    params = drv.config.robot
    target = TABLE5[15]
    truth = move_open_loop(drv, target, ramp_time=0.8, settle=0.3)
    play = 0.5 * (0.0012 - params.cable_diameter)
    a = truth.angles
    gamma = np.arccos(np.cos(a[:, 0]) * np.cos(a[:, 1]))
    gamma_s = np.hypot(gamma, 0.01) - 0.01                            # smoothed below 0.01 rad
    per_gap = 2.0 * (2.0 * play) * np.sin(gamma_s / 4.0)               # two holes per gap
    nominal = params.cable_base_length + cable_length_offsets(params) + cable_lengths(a, params)
    expected = nominal - (CABLE_IN_JOINT * per_gap[:, None]).sum(axis=0)
    np.testing.assert_allclose(truth.path_lengths, expected, atol=1e-9)
    assert (nominal - truth.path_lengths).max() > 1e-4                # a tenth of a mm: not negligible
    drv.close()


def test_capstan_direction_follows_the_sliding():
    """Bending joint 6 hauls some of its cables in and pays the others out: a hauled cable
    slides towards the motor through every link it passes (friction state +1) and its motor
    side carries more than the gap it drives, by at most exp(mu theta) (theta = gamma/2 at the
    bent gap's hole D_6, the only one that turns it); a paid-out cable shows the reverse."""
    drv = make_driver("ideal", cables={"hole_friction": 0.14})
    params = drv.config.robot
    j = JOINT_CABLES[5]
    ramp(drv, open_loop_command(ZERO, params), 0.3)
    drv.advance(0.2)
    before = drv.read().motor_positions[j]
    bend = 12 * DEG
    truth = move_open_loop(drv, np.array([[0.0, 0.0]] * 5 + [[bend, 0.0]]), ramp_time=0.8, settle=0.3)
    hauled = np.sign(before - truth.motor_positions[j])               # +1 hauled in, -1 paid out
    assert set(hauled) == {-1.0, 1.0} and (np.abs(before - truth.motor_positions[j]) > 1e-3).all()
    assert (hauled[None, :] * truth.friction_state[:, j] > 0.9).all(), truth.friction_state[:, j]
    log_ratio = np.log(truth.tensions[j] / truth.segment_tensions[5, j])
    assert (hauled * log_ratio > 0.0).all()
    assert (np.abs(log_ratio) <= 0.14 * 0.5 * bend * 1.05).all()
    assert (np.abs(log_ratio) >= 0.14 * 0.5 * bend * 0.8).all()       # fully developed
    drv.close()
