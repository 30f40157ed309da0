"""The simulator behind the driver interface: lifecycle, refusals, determinism, time, sensors."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.base import (ESTOP_INPUT, SENSOR, CommandError, DriverBusyError, DriverState, DriverStateError,
                          MotorCommand, RobotDriver)
from drivers.sim import SimConfig, SimDriver, load_config
from drivers.sim.asbuilt import build_asbuilt
from drivers.sim.calibrate import open_loop_command
from sim_helpers import ZERO, make_driver, ramp

A_SMALL = np.radians([[0, 0], [0, 0], [0, 0], [4, -3], [0, 0], [6, 2]])


def same_truth(a, b) -> bool:
    ta, tb = a.truth(), b.truth()
    return all(np.array_equal(getattr(ta, f), getattr(tb, f)) for f in ta.__dataclass_fields__)


# ---------------------------------------------------------------------------- presets
def test_presets_load_and_differ_where_documented():
    ideal, proto = load_config("ideal"), load_config("prototype", seed=3)
    assert proto.seed == 3 and ideal.name == "ideal" and proto.name == "prototype"
    assert ideal.cables.hole_friction == 0.0 and proto.cables.hole_friction == pytest.approx(0.14)
    assert ideal.joints.axial_stiffness is None and proto.joints.axial_stiffness > 0
    assert ideal.sensors.angle_noise == 0.0 and proto.sensors.angle_resolution == pytest.approx(2 * np.pi / 2**15)
    with pytest.raises(ValueError, match="unknown simulator preset|no such preset"):
        load_config("nonexistent")


def test_config_validation_names_the_knob():
    with pytest.raises(ValueError, match="axial_stiffness"):
        SimConfig(joints={"axial_stiffness": 1e5})
    with pytest.raises(ValueError, match="hole_diameter"):
        SimConfig(cables={"hole_diameter": 1e-4})
    with pytest.raises(ValueError, match="travel"):
        SimConfig(motors={"travel": (0.01, 0.02)})
    with pytest.raises(ValueError, match="extra|not permitted"):
        SimConfig(cables={"hole_frcition": 0.1})


def test_as_built_robot_is_seeded():
    a, b, c = (build_asbuilt(load_config("prototype", seed=s)) for s in (0, 0, 1))
    np.testing.assert_array_equal(a.p_sites, b.p_sites)
    np.testing.assert_array_equal(a.zero_offsets, b.zero_offsets)
    assert np.abs(a.p_sites - c.p_sites).max() > 1e-5
    ideal = build_asbuilt(load_config("ideal"))
    from model.export import hole_site_positions
    p, d = hole_site_positions(ideal.params)
    np.testing.assert_array_equal(ideal.p_sites, p)
    np.testing.assert_array_equal(ideal.d_sites, d)
    assert not ideal.radial_play_d.any() and not ideal.zero_offsets.any()


# ---------------------------------------------------------------------------- lifecycle
def test_lifecycle_on_the_simulator():
    drv = SimDriver.from_preset("prototype", seed=0)
    assert isinstance(drv, RobotDriver) and drv.is_simulated and drv.state is DriverState.DISCONNECTED
    with pytest.raises(DriverStateError):
        drv.read()
    drv.connect("console")
    with pytest.raises(DriverBusyError):
        drv.connect("script")
    frame = drv.read()                                       # inactive: readable
    assert frame.joint_angles.shape == (6, 2) and frame.cable_forces.shape == (18,)
    assert frame.motor_positions.shape == (18,) and frame.joint_angles_age.shape == (6, 2)
    assert not frame.drives_on and frame.all_valid
    with pytest.raises(DriverStateError, match="inactive"):
        drv.write(MotorCommand(frame.motor_positions, 0.1))
    drv.enable()
    drv.advance(0.2)                                         # enabling moves nothing
    np.testing.assert_allclose(drv.read().motor_positions, frame.motor_positions, atol=1e-6)
    assert drv.motor_travel.shape == (18, 2) and drv.table_travel == (0.0, 0.6)
    drv.disable()
    drv.close()
    assert drv.state is DriverState.CLOSED
    with pytest.raises(DriverStateError):
        drv.advance(0.01)


def test_bad_commands_are_refused_and_the_plant_keeps_its_state():
    """A twin that never got the bad commands ends bit-identical (same seed, same sequence)."""
    a, b = make_driver("prototype", seed=5), make_driver("prototype", seed=5)
    good = open_loop_command(A_SMALL, a.config.robot)
    for drv in (a, b):
        ramp(drv, good, 0.3)
    x = good.copy()
    bad = [(np.r_[x[:3], np.nan, x[4:]], r"\[3\] \(cable C4\) is nan"),
           (np.r_[x[:17], 0.2], r"\(cable C18\) = 0.2 m is beyond the motor travel \[-0.08, 0.08\] m"),
           (x[:12], r"shape \(18,\)")]
    for values, message in bad:
        with pytest.raises(CommandError, match=message):
            a.write(MotorCommand(values, 0.1))
    with pytest.raises(CommandError, match="table travel"):
        a.write(MotorCommand(x, 0.7))
    for drv in (a, b):
        drv.advance(0.3)
    assert same_truth(a, b)
    # writing while inactive is refused too, and the drives hold
    a.disable()
    b.disable()
    with pytest.raises(DriverStateError):
        a.write(MotorCommand(x * 0.5, 0.2))
    for drv in (a, b):
        drv.advance(0.2)
    assert same_truth(a, b)
    a.close()
    b.close()


def test_deterministic_for_a_seed_including_sensor_noise():
    runs = []
    for seed in (2, 2, 3):
        drv = make_driver("prototype", seed=seed)
        ramp(drv, open_loop_command(A_SMALL, drv.config.robot), 0.3)
        drv.advance(0.1)
        runs.append((drv.truth(), drv.read()))
        drv.close()
    (t0, f0), (t1, f1), (t2, _) = runs
    np.testing.assert_array_equal(t0.angles, t1.angles)
    np.testing.assert_array_equal(f0.joint_angles, f1.joint_angles)
    np.testing.assert_array_equal(f0.cable_forces, f1.cable_forces)
    assert np.abs(t0.angles - t2.angles).max() > 1e-6


def test_estop_input_latches_until_released_and_reset():
    drv = make_driver("ideal")
    drv.set_estop_input(True)
    assert drv.state is DriverState.INACTIVE and not drv.plant.drives_on
    assert [f.code for f in drv.faults()] == [ESTOP_INPUT]
    with pytest.raises(DriverStateError, match="still present"):
        drv.reset()
    with pytest.raises(DriverStateError, match="latched"):
        drv.enable()
    drv.set_estop_input(False)
    drv.reset()
    drv.enable()
    assert drv.state is DriverState.ACTIVE and not drv.faults()
    drv.estop()                                              # software e-stop, same latching
    assert drv.faulted and not drv.plant.drives_on
    drv.reset()
    drv.close()


# ---------------------------------------------------------------------------- sensors and truth
def test_sensors_report_delayed_noisy_quantised_truth(prototype):
    cfg = prototype.config.sensors
    params = prototype.config.robot
    ramp(prototype, open_loop_command(ZERO, params), 0.2)
    # moving: the angle sensors lag the truth by their delay
    prototype.write(MotorCommand(open_loop_command(A_SMALL, params), 0.1))
    prototype.advance(0.05)
    delay_steps = round(cfg.angle_delay / prototype.dt)
    truth_past, tension_past = prototype.plant.history(delay_steps)
    frame, truth = prototype.read(), prototype.truth()
    res = cfg.angle_resolution
    np.testing.assert_allclose(frame.joint_angles_age, cfg.angle_delay)
    np.testing.assert_allclose(frame.cable_forces_age, cfg.force_delay)
    assert np.allclose(frame.joint_angles / res, np.round(frame.joint_angles / res))        # quantised
    sensors = prototype.sensors
    # a calibration error per channel: (1 + scale) q + offset, of the configured sizes
    read_as = truth_past.reshape(6, 2) * (1 + sensors.angle_scales) + sensors.angle_offsets
    assert np.abs(frame.joint_angles - read_as).max() <= res / 2 + 6 * cfg.angle_noise
    assert np.abs(frame.joint_angles.ravel() - truth_past).max() > 2 * res     # not the truth
    assert 0.4 < np.std(sensors.angle_offsets) / cfg.angle_offset_sigma < 1.8
    assert 0.4 < np.std(sensors.angle_scales) / cfg.angle_scale_sigma < 1.8
    assert np.abs(frame.joint_angles - truth.angles).max() > res                            # it lags
    # force transducers: true motor-side tension x seeded gain + seeded offset + noise
    offsets = frame.cable_forces - tension_past * (1 + sensors.force_gains)
    assert np.abs(offsets - sensors.force_offsets).max() < 6 * cfg.force_noise
    assert 0.4 < np.std(sensors.force_gains) / cfg.force_gain_sigma < 1.8
    # encoders: 1 um counts, no delay
    np.testing.assert_allclose(frame.motor_positions, truth.motor_positions, atol=cfg.encoder_resolution / 2 + 1e-12)
    assert np.allclose(frame.motor_positions / 1e-6, np.round(frame.motor_positions / 1e-6))


def test_ideal_sensors_read_the_truth(ideal):
    frame, truth = ideal.read(), ideal.truth()
    np.testing.assert_array_equal(frame.joint_angles, truth.angles)
    np.testing.assert_array_equal(frame.cable_forces, truth.tensions)
    np.testing.assert_array_equal(frame.motor_positions, truth.motor_positions)
    assert frame.time == truth.time == ideal.time


def test_invalid_sensor_channels_read_nan_and_are_reported(ideal):
    ideal.set_sensor_valid("cable_forces", 4, False)
    frame = ideal.read()
    assert np.isnan(frame.cable_forces[4]) and not frame.cable_forces_valid[4] and not frame.all_valid
    assert np.isfinite(np.delete(frame.cable_forces, 4)).all()
    assert [f.code for f in ideal.faults()] == [SENSOR]
    ideal.set_sensor_valid("cable_forces", 4, True)
    assert ideal.read().all_valid and not ideal.faults()


# ---------------------------------------------------------------------------- time
def test_realtime_thread_paces_steps_and_stops_on_close():
    drv = SimDriver.from_preset("ideal", realtime=True, rate=1.0)
    try:
        drv.connect("console")
        drv.enable()
        with pytest.raises(DriverStateError, match="batch mode"):
            drv.advance(0.01)
        t0 = drv.read().time
        time.sleep(0.3)
        frame = drv.read()
        assert frame.time > t0                                 # the physics runs by itself
        drv.write(MotorCommand(frame.motor_positions, 0.12))   # thread-safe write
        deadline = time.monotonic() + 10.0
        while drv.truth().table_position < 0.101 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert drv.truth().table_position >= 0.101
        assert drv.realtime
    finally:
        drv.close()
    assert not drv.realtime
    after = drv.time
    time.sleep(0.05)
    assert drv.time == after                                   # stopped


def test_batch_advance_rounds_to_whole_steps(ideal):
    t0 = ideal.time
    ideal.advance(0.0104)
    assert ideal.time == pytest.approx(t0 + 0.010, abs=1e-12)
    with pytest.raises(Exception, match="non-negative"):
        ideal.advance(-1.0)


def test_python_fallback_loop_gives_the_same_physics(monkeypatch):
    """Where numba cannot call MuJoCo directly, the Python loop around the same kernel runs
    the same physics, bit for bit."""
    import drivers.sim.plant as plant_module

    results = []
    for compiled in (True, False):
        drv = make_driver("prototype", seed=1)
        if not compiled:
            monkeypatch.setattr(plant_module, "_LOOP", False)
        ramp(drv, open_loop_command(A_SMALL, drv.config.robot), 0.2)
        results.append(drv.truth())
        drv.close()
        monkeypatch.undo()
    a, b = results
    for field in ("angles", "joint_rates", "tensions", "segment_tensions", "friction_state"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
