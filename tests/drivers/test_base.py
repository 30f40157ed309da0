"""The driver interface's shared behaviour: lifecycle table, ownership, validation, faults.

Runs on a tiny in-memory driver (a real subclass, as python-can's virtual bus is a real bus),
so these tests exercise ``RobotDriver`` itself; the simulator is tested in test_sim_*.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import (ESTOP, TRANSITIONS, CommandError, DriverBusyError, DriverError, DriverState,
                          DriverStateError, Fault, MotorCommand, RobotDriver, SensorFrame, validate_command)

TRAVEL = np.repeat(np.array([[-0.05, 0.04]]), 18, axis=0)
TABLE = (0.0, 0.6)


class MemoryDriver(RobotDriver):
    """Motors that reach their setpoints at once; records the hook calls."""

    def __init__(self):
        super().__init__()
        self.powered = False
        self.opened = False
        self.setpoints = np.zeros(18)
        self.table = 0.0
        self.calls: list[str] = []
        self.cause_present = False

    def _open(self):
        self.opened = True
        self.calls.append("open")

    def _close(self):
        self.opened = False
        self.calls.append("close")

    def _drives_on(self):
        self.powered = True
        self.calls.append("on")

    def _drives_off(self):
        self.powered = False
        self.calls.append("off")

    def _read(self):
        ok = np.ones(18, bool)
        return SensorFrame(0.0, np.zeros((6, 2)), np.ones((6, 2), bool), np.zeros((6, 2)), np.zeros(18), ok,
                           np.zeros(18), self.setpoints.copy(), ok, np.zeros(18), self.table, True, 0.0)

    def _write(self, cmd):
        self.setpoints = cmd.motor_displacements.copy()
        self.table = cmd.table_target

    def _fault_active(self, fault):
        return self.cause_present

    motor_travel = property(lambda self: TRAVEL)
    table_travel = property(lambda self: TABLE)
    is_simulated = property(lambda self: True)


def in_state(state: DriverState) -> MemoryDriver:
    drv = MemoryDriver()
    if state in (DriverState.INACTIVE, DriverState.ACTIVE):
        drv.connect("a")
    if state is DriverState.ACTIVE:
        drv.enable()
    if state is DriverState.CLOSED:
        drv.close()
    assert drv.state is state
    return drv


METHODS = ("connect", "enable", "disable", "disconnect", "close")


@pytest.mark.parametrize("state", list(DriverState))
@pytest.mark.parametrize("method", METHODS)
def test_transition_table_is_exhaustive(state, method):
    drv = in_state(state)
    call = (lambda: drv.connect("a")) if method == "connect" else getattr(drv, method)
    nxt = TRANSITIONS.get((method, state))
    if method == "connect" and state in (DriverState.INACTIVE, DriverState.ACTIVE):
        nxt = state                                     # same owner again: no-op
    if nxt is None:
        with pytest.raises(DriverStateError, match=f"{method}\\(\\) is not allowed while the driver is {state.value}"):
            call()
        assert drv.state is state
    else:
        call()
        assert drv.state is nxt
    assert drv.powered == (drv.state is DriverState.ACTIVE)


def test_one_owner_at_a_time():
    drv = in_state(DriverState.INACTIVE)
    assert drv.owner == "a"
    with pytest.raises(DriverBusyError, match="owned by 'a'"):
        drv.connect("b")
    drv.connect("a")                                    # idempotent for the owner
    drv.disconnect()
    assert drv.owner is None and not drv.opened
    drv.connect("b")
    assert drv.owner == "b" and drv.state is DriverState.INACTIVE
    with pytest.raises(DriverError, match="non-empty owner"):
        MemoryDriver().connect("")


def test_read_needs_a_connection_and_reports_state_flags():
    drv = MemoryDriver()
    with pytest.raises(DriverStateError, match="read\\(\\) needs a connected driver"):
        drv.read()
    drv.connect("a")
    assert drv.read().drives_on is False
    drv.enable()
    assert drv.read().drives_on is True and drv.read().faulted is False
    drv.close()
    with pytest.raises(DriverStateError):
        drv.read()


def test_write_refused_unless_active_and_nothing_changes():
    drv = in_state(DriverState.INACTIVE)
    cmd = MotorCommand(np.full(18, 0.001), 0.2)
    with pytest.raises(DriverStateError, match="write\\(\\) refused: the driver is inactive; enable\\(\\) it first"):
        drv.write(cmd)
    assert not drv.setpoints.any() and drv.table == 0.0
    drv.enable()
    drv.write(cmd)
    np.testing.assert_array_equal(drv.setpoints, cmd.motor_displacements)
    assert drv.table == 0.2


@pytest.mark.parametrize("values, message", [
    (np.zeros(17), r"shape \(18,\) in m; got shape \(17,\)"),
    (np.zeros((18, 1)), r"got shape \(18, 1\)"),
    (np.r_[np.zeros(4), np.nan, np.zeros(13)], r"motor_displacements\[4\] \(cable C5\) is nan"),
    (np.r_[np.zeros(17), np.inf], r"\[17\] \(cable C18\) is inf"),
    (np.r_[0.041, np.zeros(17)], r"\[0\] \(cable C1\) = 0.041 m is beyond the motor travel \[-0.05, 0.04\] m"),
    (np.r_[np.zeros(9), -0.06, np.zeros(8)], r"\(cable C10\) = -0.06 m is beyond the motor travel"),
])
def test_bad_motor_values_are_refused_naming_channel_and_limit(values, message):
    drv = in_state(DriverState.ACTIVE)
    drv.write(MotorCommand(np.full(18, 0.002), 0.1))
    with pytest.raises(CommandError, match=message):
        drv.write(MotorCommand(values, 0.3))
    np.testing.assert_array_equal(drv.setpoints, np.full(18, 0.002))   # kept
    assert drv.table == 0.1


@pytest.mark.parametrize("table, message", [
    (float("nan"), "table_target is nan"), (0.61, r"table_target = 0.61 m is beyond the table travel \[0, 0.6\] m"),
    (-1e-3, "beyond the table travel"), ("far", "table_target must be a number"),
])
def test_bad_table_target_is_refused(table, message):
    with pytest.raises(CommandError, match=message):
        validate_command(MotorCommand(np.zeros(18), table), TRAVEL, TABLE)


def test_write_takes_only_motor_commands():
    drv = in_state(DriverState.ACTIVE)
    with pytest.raises(CommandError, match="takes a MotorCommand; got dict"):
        drv.write({"motor_displacements": np.zeros(18), "table_target": 0.0})


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.05, 0.04), min_size=18, max_size=18), st.floats(0.0, 0.6),
       st.integers(0, 17), st.sampled_from([-0.0500001, 0.0400001, 1.0, -1.0]))
def test_validation_accepts_in_range_and_names_the_first_bad_cable(values, table, bad, wrong):
    x = np.array(values)
    validate_command(MotorCommand(x, table), TRAVEL, TABLE)           # in range: accepted
    x[bad] = wrong
    with pytest.raises(CommandError, match=rf"\(cable C{bad + 1}\)"):
        validate_command(MotorCommand(x, table), TRAVEL, TABLE)


def test_command_copies_its_values():
    x = np.zeros(18)
    cmd = MotorCommand(x, 0.0)
    x[0] = 1.0
    assert cmd.motor_displacements[0] == 0.0


def test_estop_latches_until_reset_once_the_cause_is_gone():
    drv = in_state(DriverState.ACTIVE)
    drv.estop()
    assert drv.state is DriverState.INACTIVE and not drv.powered and drv.faulted
    assert [f.code for f in drv.faults()] == [ESTOP]
    with pytest.raises(DriverStateError, match=r"latched fault: ESTOP \(estop\)"):
        drv.write(MotorCommand(np.zeros(18), 0.0))
    with pytest.raises(DriverStateError, match="enable\\(\\) refused: latched fault"):
        drv.enable()
    drv.cause_present = True
    with pytest.raises(DriverStateError, match="still present"):
        drv.reset()
    assert drv.faulted
    drv.cause_present = False
    drv.reset()
    assert not drv.faults() and drv.state is DriverState.INACTIVE    # reset does not re-enable
    drv.enable()
    assert drv.powered


def test_estop_works_in_any_open_state_and_not_after_close():
    for state in (DriverState.DISCONNECTED, DriverState.INACTIVE):
        drv = in_state(state)
        drv.estop()
        assert drv.faulted and drv.state is state
    drv = in_state(DriverState.CLOSED)
    with pytest.raises(DriverStateError):
        drv.estop()


def test_a_latched_fault_from_the_hardware_deactivates():
    drv = in_state(DriverState.ACTIVE)
    drv.raise_fault(Fault("MOTOR_STALL", "stalled", "motor C3", 1.0))
    assert drv.state is DriverState.INACTIVE and not drv.powered
    drv.raise_fault(Fault("SENSOR", "just a note", "sensor", 1.0, latched=False))
    assert [f.source for f in drv.faults()] == ["motor C3"]


def test_close_turns_the_drives_off_first_and_is_idempotent():
    drv = in_state(DriverState.ACTIVE)
    drv.calls.clear()
    with drv:
        pass
    assert drv.calls == ["off", "close"] and drv.state is DriverState.CLOSED
    drv.close()
    assert drv.calls == ["off", "close"]
