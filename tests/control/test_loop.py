"""The control loop on the simulated robot: smooth references, stops, e-stop, bumpless switching."""

from contextlib import contextmanager

import numpy as np
import pytest

from backend.control.loop import MAX_REFERENCE_STEP, ControlLoop, LoopCommandError, LoopConfig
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


@contextmanager
def ideal_robot(mode: ControlMode):
    """The ``ideal`` simulated robot (seed 2) under a loop in ``mode``, tensioned and settled."""
    driver = SimDriver.from_preset("ideal", seed=2)
    driver.connect(owner="test")
    loop = ControlLoop(driver, RobotParams(), LoopConfig(mode=mode))
    try:
        loop.activate()
        loop.run_for(1.5)
        yield driver, loop
    finally:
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
    # a trajectory whose table leaves the travel anywhere, not only at its ends, is refused
    times = np.linspace(0.0, 1.0, 11)
    table = np.zeros(11)
    table[5] = 0.9
    with pytest.raises(LoopCommandError, match=r"trajectory table 0.9 m is outside the table travel"):
        loop.run_trajectory(times, np.zeros((11, 6, 2)), table)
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


class StalledFrames:
    """A driver whose sensor frames stop coming for a while, as a device or a bus that stalls: while
    ``stalled``, ``read()`` returns the last frame again, its ages grown by the time since (as the
    device driver reports a frame not renewed). Writes and the plant's time go on underneath."""

    def __init__(self, driver):
        self._driver = driver
        self._held = None
        self.stalled = False

    def __getattr__(self, name):
        return getattr(self._driver, name)

    def read(self):
        from dataclasses import replace

        if not self.stalled:
            self._held = None
            return self._driver.read()
        if self._held is None:
            self._held = self._driver.read()
        f, lag = self._held, self._driver.truth().time - self._held.time
        return replace(f, joint_angles_age=f.joint_angles_age + lag, cable_forces_age=f.cable_forces_age + lag,
                       motor_positions_age=f.motor_positions_age + lag)


def test_a_sensor_stall_shorter_than_the_trip_age_is_ridden_through_holding_the_command(robot):
    """30 ms without a fresh frame mid-move (this virtual machine stalls a CPU that long now and
    then): once the frame is older than ``hold_sensor_age`` the loop acts on nothing it says (the
    command, the references and the integrators held) and goes on when frames come again, no
    motor stepping; no trip."""
    driver, loop = robot
    stalling = StalledFrames(driver)
    loop.driver = stalling
    limits = loop.config.supervisor
    assert limits.hold_sensor_age < 0.03 < limits.max_sensor_age
    loop.set_joint_target(target_deg(alpha_2=15, beta_2=-10))
    loop.run_for(0.3)
    holds = loop.snapshot.stats.sensor_holds
    stalling.stalled = True
    during = record(loop, 0.03)
    stalling.stalled = False
    after = record(loop, 3.0)
    snaps = during + after
    assert all(s.state is LoopState.RUNNING for s in snaps), [s.trips for s in snaps if s.trips][:1]
    # from the tick the frame grew older than hold_sensor_age on, nothing acted on: the command and
    # the move held (the move was still under way before)
    commands = np.array([s.motor_command for s in during])
    first = next(k for k in range(len(during)) if np.ptp(commands[k:], axis=0).max() == 0.0)
    assert first <= np.ceil(limits.hold_sensor_age / loop.period) + 1, first
    assert np.ptp(commands[:first + 1], axis=0).max() > 0.0
    assert np.ptp([s.desired_angles for s in during[first:]], axis=0).max() == 0.0
    assert after[-1].stats.sensor_holds - holds == len(during) - first - 1         # counted
    # then on, from where it was: no motor step beyond the slew limit, and the arm arrives
    steps = np.abs(np.diff([s.motor_command for s in snaps], axis=0)).max()
    assert steps <= loop.config.max_cable_speed * MAX_REFERENCE_STEP * loop.period * 1.5 + 1e-12
    assert np.degrees(np.abs(after[-1].measured_angles - target_deg(alpha_2=15, beta_2=-10))).max() < 0.5


def test_a_sensor_stall_longer_than_the_trip_age_is_a_protective_stop(robot):
    driver, loop = robot
    stalling = StalledFrames(driver)
    loop.driver = stalling
    stalling.stalled = True
    snaps = record(loop, 0.1)
    stop = next(k for k, s in enumerate(snaps) if s.state is LoopState.PROTECTIVE_STOP)
    max_age = loop.config.supervisor.max_sensor_age
    assert max_age < (stop + 1) * loop.period <= max_age + (loop.config.supervisor.debounce_ticks + 1) * loop.period
    assert {t.code for t in snaps[-1].trips} >= {"sensor.angle.stale", "sensor.force.stale"}, snaps[-1].trips
    hold_from = int(np.ceil(loop.config.supervisor.hold_sensor_age / loop.period)) + 1
    assert np.ptp([s.motor_command for s in snaps[hold_from:stop]], axis=0).max() == 0.0   # held, then
    assert np.ptp([s.motor_command for s in snaps[stop:]], axis=0).max() == 0.0            # the stop's hold
    stalling.stalled = False
    loop.reset()
    loop.run_for(1.5)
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


@pytest.mark.parametrize("mode", [ControlMode.OPEN, ControlMode.DUAL])
def test_reset_after_a_slack_trip_retensions_the_cable_and_the_arm_goes_home(mode):
    """A cable paid out behind the loop's back goes slack: protective stop, motors held where
    they are. A reset re-tensions as at start-up (slack check unarmed until every cable reads
    T_min), the configured mode returns and the arm moves home without tripping again."""
    from drivers.base import MotorCommand

    with ideal_robot(mode) as (driver, loop):
        loop.set_joint_target(target_deg(alpha_1=20, beta_1=-20))
        loop.run_for(3.0)
        slack = np.array(loop.snapshot.motor_command)
        slack[12] += 0.004                                             # C13 paid out 4 mm
        driver.write(MotorCommand(slack, loop.snapshot.table_desired))
        driver.advance(0.1)
        loop.run_for(0.05)
        assert loop.snapshot.state is LoopState.PROTECTIVE_STOP
        assert any(t.code == "cable.slack" for t in loop.snapshot.trips)
        loop.reset()
        loop.tick()
        assert loop.snapshot.state is LoopState.RUNNING and loop.tensioning
        loop.set_joint_target(target_deg())
        snaps = record(loop, 6.0)
        assert all(s.state is LoopState.RUNNING for s in snaps), snaps[-1].trips
        assert not loop.tensioning and snaps[-1].mode == mode.value
        assert snaps[-1].measured_tensions.min() >= loop.config.supervisor.min_tension
        assert np.degrees(np.abs(driver.truth().angles).max()) < 0.5


@pytest.mark.parametrize("mode", [ControlMode.SINGLE, ControlMode.DUAL])
def test_closed_loops_are_stable_on_the_least_damped_plant(mode):
    """The ideal plant has no capstan friction, so its whole-arm mode near 9 Hz is damped by
    the cables' material damping alone. The pose integrator's crossover must stay well below
    it: after a move home the tensions settle (no growing 9 Hz oscillation, no slack trip)."""
    with ideal_robot(mode) as (driver, loop):
        loop.set_joint_target(target_deg(alpha_1=20, beta_1=-20))
        loop.run_for(3.0)
        loop.set_joint_target(target_deg())
        snaps = record(loop, 5.0)
        assert all(s.state is LoopState.RUNNING for s in snaps), snaps[-1].trips
        last = np.array([s.measured_tensions for s in snaps[-500:]])       # the last second
        assert np.ptp(last, axis=0).max() < 0.2, f"tensions still swing by {np.ptp(last, axis=0).max():.2f} N"


def test_a_stalled_loop_catches_up_along_the_pose_path_without_slackening_a_cable():
    """A stall (the process descheduled for 0.3 s mid-move, the motors holding their last set
    point): the move resumes where it was, 0.3 s late, instead of jumping to where it would be
    by then. No motor steps, no cable slackens, and the arm still arrives."""
    with ideal_robot(ControlMode.OPEN) as (driver, loop):
        goal = target_deg(alpha_1=30, beta_1=-30)
        loop.set_joint_target(goal)
        loop.run_for(0.8)
        driver.advance(0.3)                                            # no tick for 0.3 s
        snaps = record(loop, 4.0)
        assert all(s.state is LoopState.RUNNING for s in snaps), snaps[-1].trips
        steps = np.abs(np.diff([s.motor_command for s in snaps], axis=0)).max()
        assert steps <= loop.config.max_cable_speed * MAX_REFERENCE_STEP * loop.period * 1.5 + 1e-12
        assert min(s.measured_tensions.min() for s in snaps) > loop.config.supervisor.min_tension
        assert np.degrees(np.abs(driver.truth().angles - goal)).max() < 0.1
        # delayed, not stepped: the first tick after the stall advanced the move by MAX_REFERENCE_STEP periods
        late = 0.3 + loop.period - MAX_REFERENCE_STEP * loop.period
        assert snaps[-1].stats.reference_delay == pytest.approx(late, abs=1e-6)


def test_a_continuation_is_refused_once_another_command_issued_a_reference(robot):
    """A stream of re-planned segments (teleoperation) passes the id of its own last segment:
    if a move was issued in between, even one not applied yet, the continuation is refused
    instead of silently overriding it."""
    from backend.control.loop import ReferenceSuperseded

    driver, loop = robot
    times = np.linspace(0.0, 0.5, 26)
    angles = np.zeros((26, 6, 2))
    angles[:, 5, 0] = np.linspace(0.0, 0.05, 26)
    table = np.full(26, loop.snapshot.table_desired)
    own = loop.run_trajectory(times, angles, table)
    again = loop.run_trajectory(times, angles, table, supersedes=own)    # nobody in between: accepted
    assert again == own + 1 == loop.last_reference_id
    move = loop.set_joint_target(target_deg())                          # someone else, still queued
    with pytest.raises(ReferenceSuperseded, match=f"superseded by reference {move}"):
        loop.run_trajectory(times, angles, table, supersedes=again)
    loop.run_for(0.1)
    assert loop.snapshot.reference_id == move == loop.last_reference_id  # the move is what runs


def test_gains_read_right_after_a_command_are_the_ones_it_set(robot):
    """Gains cross to the loop thread and are taken up at its next tick; a read in between (a
    GET /api/gains right after a PUT) returns the gains set, never those they replace."""
    driver, loop = robot
    before = loop.gains
    first = before.model_copy(update={"k_pp": before.k_pp * 2})
    second = before.model_copy(update={"k_pp": before.k_pp * 3})
    loop.set_gains(first)
    assert loop.gains == first and loop.controller.gains == before      # queued, read as set
    loop.set_gains(second)
    assert loop.gains == second
    loop.run_for(loop.period)
    assert loop.controller.gains == second == loop.gains                # both applied, in order


def test_an_old_frame_trips_only_when_it_stays_old():
    """One old frame (the loop woke before the device after a stall of both) does not stop the
    robot; a frame that stays old for debounce_ticks ticks does, and names the channel."""
    from types import SimpleNamespace

    from backend.control.supervisor import Supervisor, SupervisorLimits
    from model.params import RobotParams

    sup = Supervisor(RobotParams(), SupervisorLimits(slack_trip=False), period=0.002)

    def frame(age):
        return SimpleNamespace(joint_angles=np.zeros((6, 2)), joint_angles_valid=np.ones((6, 2), bool),
                               joint_angles_age=np.full((6, 2), age), cable_forces=np.full(18, 10.0),
                               cable_forces_valid=np.ones(18, bool), cable_forces_age=np.full(18, 0.001),
                               motor_positions=np.zeros(18), motor_positions_valid=np.ones(18, bool),
                               motor_positions_age=np.full(18, 0.001))

    assert sup.check(frame(0.055), 0.0, 0, []) == []                  # one late frame
    assert sup.check(frame(0.002), 0.002, 0, []) == []                # then fresh again
    assert sup.check(frame(0.055), 0.004, 0, []) == []
    assert sup.check(frame(0.057), 0.006, 0, []) == []
    trips = sup.check(frame(0.059), 0.008, 0, [])                     # the third old one in a row
    assert [t.code for t in trips] == ["sensor.angle.stale"]
    assert "alpha_1 is 59.0 ms old (limit 50 ms)" in trips[0].message
    # the loop holds on a frame older than hold_sensor_age (8 ms), acts on a younger one
    assert sup.too_old_to_act_on(frame(0.009)) and not sup.too_old_to_act_on(frame(0.007))
