"""The control loop on the simulated robot: smooth references, stops, e-stop, bumpless switching."""

import numpy as np
import pytest

from backend.control.loop import ControlLoop, LoopCommandError, LoopConfig
from backend.control.snapshot import LoopState
from drivers.base import Fault
from drivers.sim.driver import SimDriver
from model.control import ControlMode
from model.params import RobotParams


@pytest.fixture
def robot():
    driver = SimDriver.from_preset("prototype", seed=1)
    driver.connect(owner="test")
    loop = ControlLoop(driver, RobotParams(), LoopConfig(mode=ControlMode.DUAL))
    loop.activate()
    loop.run_for(1.5)                     # tension-up and settle
    yield driver, loop
    loop.stop()
    driver.close()


def record(loop, duration):
    out = []
    loop.run_for(duration, on_tick=out.append)
    return out


def target_deg(**joints):
    a = np.zeros((6, 2))
    for name, value in joints.items():
        kind, i = name.split("_")
        a[int(i) - 1, 0 if kind == "alpha" else 1] = np.radians(value)
    return a


def test_start_up_tensions_every_cable_and_holds_the_pose(robot):
    driver, loop = robot
    snap = loop.snapshot
    assert snap.state is LoopState.RUNNING and not loop.tensioning
    assert snap.measured_tensions.min() >= loop.config.supervisor.min_tension
    assert snap.mode == "dual"


def test_setpoint_move_is_smooth_and_arrives(robot):
    driver, loop = robot
    goal = target_deg(alpha_6=20, beta_4=-10)
    loop.set_joint_target(goal)
    snaps = record(loop, 4.0)
    desired = np.array([s.desired_angles for s in snaps])
    rates = np.abs(np.diff(desired, axis=0)) / loop.period
    assert rates.max() <= loop.config.max_joint_rate * 1.001          # limited
    steps = np.abs(np.diff([s.motor_command for s in snaps], axis=0)).max()
    assert steps < 2e-5                                                # no motor step above 20 um per tick
    assert snaps[-1].reference_done
    err = np.degrees(np.abs(driver.truth().angles - goal)).max()
    assert err < 0.1


def test_invalid_target_is_refused_naming_the_joint_and_nothing_moves(robot):
    driver, loop = robot
    before = loop.snapshot.desired_angles.copy()
    with pytest.raises(LoopCommandError, match=r"alpha_3 = 0.8 rad .* outside its limits"):
        loop.set_joint_target(target_deg() + np.array([[0, 0], [0, 0], [0.8, 0], [0, 0], [0, 0], [0, 0]]))
    with pytest.raises(LoopCommandError, match="table target"):
        loop.set_joint_target(target_deg(), table=5.0)
    with pytest.raises(LoopCommandError, match="unknown control mode"):
        loop.set_mode("triple")
    loop.run_for(0.2)
    np.testing.assert_allclose(loop.snapshot.desired_angles, before)


def test_estop_stops_within_a_period_and_latches_until_reset(robot):
    driver, loop = robot
    loop.set_joint_target(target_deg(alpha_6=25))
    loop.run_for(0.8)                                                  # mid-move
    loop.estop("test")
    assert not driver.read().drives_on                                 # drives off at once
    loop.tick()
    assert loop.snapshot.state is LoopState.ESTOP
    loop.set_joint_target(target_deg(alpha_6=-10))                     # accepted, but not acted on
    frozen = [s.motor_command for s in record(loop, 0.5)]
    assert np.ptp(frozen, axis=0).max() == 0.0                         # no command changes
    assert loop.snapshot.state is LoopState.ESTOP                      # latched
    loop.reset()
    snaps = record(loop, 0.2)
    assert snaps[-1].state is LoopState.RUNNING
    # the reference restarts from the measured state: no jump to the pre-stop goal
    first = snaps[0]
    assert np.abs(first.desired_angles - first.measured_angles).max() < np.radians(0.3)
    assert np.abs(first.motor_command - first.motor_positions).max() < 2e-5


def test_driver_fault_is_a_protective_stop_that_holds_and_recovers(robot):
    driver, loop = robot
    loop.set_joint_target(target_deg(beta_5=15))
    loop.run_for(0.7)
    driver.raise_fault(Fault(code="test.fault", message="injected", source="test", time=0.0, latched=True))
    loop.tick()
    snap = loop.snapshot
    assert snap.state is LoopState.PROTECTIVE_STOP
    assert any(t.code == "driver.test.fault" for t in snap.trips)
    loop.reset()
    loop.run_for(0.1)
    assert loop.snapshot.state is LoopState.RUNNING


def test_stale_sensor_trips_and_motors_hold(robot):
    driver, loop = robot
    driver.set_sensor_valid("joint_angles", (2, 1), False)
    snaps = record(loop, 0.05)
    stop = next(k for k, s in enumerate(snaps) if s.state is LoopState.PROTECTIVE_STOP)
    assert stop <= 2
    assert any("angle sensor of beta_3 is invalid" in t.message for t in snaps[-1].trips)
    held = np.array([s.motor_command for s in snaps[stop:]])
    assert np.ptp(held, axis=0).max() == 0.0
    loop.reset()
    loop.run_for(0.05)
    assert loop.snapshot.state is LoopState.PROTECTIVE_STOP             # cause still there
    driver.set_sensor_valid("joint_angles", (2, 1), True)
    loop.reset()
    loop.run_for(0.05)
    assert loop.snapshot.state is LoopState.RUNNING


def test_after_a_stop_a_trajectory_does_not_resume_where_it_would_have_been(robot):
    driver, loop = robot
    times = np.linspace(0, 3, 301)
    angles = np.zeros((301, 6, 2))
    angles[:, 5, 0] = np.radians(20) * np.sin(np.pi * times / 6) ** 2
    loop.run_trajectory(times, angles, np.zeros(301))
    loop.run_for(1.0)
    loop.estop()
    loop.run_for(0.5)
    loop.reset()
    snaps = record(loop, 0.5)
    desired = np.array([s.desired_angles for s in snaps])
    assert np.ptp(desired[:, 5, 0]) < np.radians(0.2)                  # holding, not tracking on
    assert all(s.reference_done for s in snaps)


@pytest.mark.parametrize("sequence", [("single", "open", "dual"), ("open", "dual", "single")])
def test_mode_switches_are_bumpless(robot, sequence):
    driver, loop = robot
    loop.set_joint_target(target_deg(alpha_5=10))
    loop.run_for(0.5)
    for mode in sequence:
        loop.set_mode(mode)
        snaps = record(loop, 0.3)
        assert snaps[-1].mode == mode
        steps = np.abs(np.diff([s.motor_command for s in snaps], axis=0)).max()
        assert steps < 2.5e-5, mode


def test_realtime_thread_runs_and_stops_cleanly():
    driver = SimDriver.from_preset("ideal", seed=0, realtime=True)
    driver.connect(owner="test")
    loop = ControlLoop(driver, RobotParams(), LoopConfig(rate_hz=200))
    loop.start()
    first = loop.wait_for_tick(0, timeout=5.0)
    later = loop.wait_for_tick(first.tick + 20, timeout=5.0)
    assert later.tick > first.tick + 20 and later.time > first.time
    loop.stop()
    assert loop.state is LoopState.STOPPED and loop._thread is None
    driver.close()
