"""Faults over the emulated CAN bus: each gives a driver fault and the loop's protective stop within
50 ms of simulated time, nothing else breaks, and a reset recovers once the cause is gone."""

from __future__ import annotations

import numpy as np
import pytest

from backend.control.loop import ControlLoop, LoopConfig
from backend.control.snapshot import LoopState
from drivers.base import DriverError, DriverStateError
from drivers.can import make_driver
from model.params import RobotParams

BUDGET = 0.050          # s of simulated time from the cause to the protective stop


@pytest.fixture
def running():
    """A CAN driver on the emulated bus with a dual-loop control loop running (lockstep)."""
    drv = make_driver(None, emulate=True, lockstep=True, seed=1)
    drv.connect("tests")
    loop = ControlLoop(drv, RobotParams(), LoopConfig(mode="dual"))
    loop.activate()
    snap = loop.run_for(0.1)
    assert snap.state is LoopState.RUNNING and not snap.trips, snap.trips
    yield drv, loop
    loop.stop()
    drv.close()


def stop_time(loop, since: float) -> float:
    snap = loop.run_until(lambda s: s.state is LoopState.PROTECTIVE_STOP, 0.2)
    assert snap.state is LoopState.PROTECTIVE_STOP, "no protective stop within 0.2 s"
    return snap.time - since


def codes(drv) -> set[str]:
    return {f.code for f in drv.faults()}


def assert_recovers(drv, loop, *, move: bool = True) -> None:
    """reset -> running again, and a small move is still followed."""
    loop.reset()
    snap = loop.run_for(0.02)
    assert snap.state is LoopState.RUNNING, (snap.trips, drv.faults())
    assert not drv.faults()
    if move:
        target = np.array(snap.measured_angles)
        target[4, 1] += np.radians(2.0)
        loop.set_joint_target(target)
        snap = loop.run_until(lambda s: s.reference_done, 3.0)
        snap = loop.run_for(0.5)
        assert snap.state is LoopState.RUNNING and not snap.trips, snap.trips
        assert abs(np.degrees(drv.emulator.truth().angles[4, 1] - target[4, 1])) < 0.2


def test_a_killed_node_stops_the_robot_in_time_and_comes_back(running):
    drv, loop = running
    t0 = loop.snapshot.time
    drv.emulator.kill(5)                                     # drive C5 loses power
    assert stop_time(loop, t0) <= BUDGET
    assert "can.pdo_stale" in codes(drv)
    loop.run_for(0.05)
    assert {"can.pdo_stale", "can.heartbeat_lost"} <= codes(drv)
    assert all("node 5 (drive C5)" == f.source for f in drv.faults())   # nothing else is blamed
    assert drv.read().motor_positions_valid.sum() == 17
    with pytest.raises(DriverStateError, match=r"node 5 \(drive C5\)"):
        drv.reset()                                          # still dead: the faults stay
    drv.emulator.revive(5)                                   # it powers up again
    loop.run_for(0.05)
    assert_recovers(drv, loop)


def test_a_killed_sensor_board_stops_the_robot(running):
    drv, loop = running
    t0 = loop.snapshot.time
    drv.emulator.kill(50)                                    # angle board of joints 3 and 4
    assert stop_time(loop, t0) <= BUDGET
    frame = drv.read()
    assert not frame.joint_angles_valid[2:4].any() and frame.joint_angles_valid[[0, 1, 4, 5]].all()
    drv.emulator.revive(50)
    loop.run_for(0.02)
    assert_recovers(drv, loop, move=False)


def test_garbage_frames_give_a_fault_and_the_stop_and_nothing_else_breaks(running):
    drv, loop = running
    t0 = loop.snapshot.time
    sent = drv.emulator.inject_garbage(60, seed=7)
    assert len(sent) == 60
    assert stop_time(loop, t0) <= BUDGET
    assert codes(drv) & {"can.pdo_malformed", "can.emcy", "can.nmt_state"}
    snap = loop.run_for(0.1)                                 # the loop keeps ticking, sensors keep coming
    assert snap.state is LoopState.PROTECTIVE_STOP
    assert drv.read().all_valid
    assert_recovers(drv, loop)


def test_wrong_length_pdo_is_malformed(running):
    drv, loop = running
    t0 = loop.snapshot.time
    drv.emulator._send("can1", 0x1A2, b"\x01\x02\x03")       # force board C7-C12, TPDO1 has 8 bytes
    assert stop_time(loop, t0) <= loop.period * 2 + 1e-9
    (fault,) = drv.faults()
    assert fault.code == "can.pdo_malformed" and "3 bytes, the mapping has 8" in fault.message
    loop.run_for(0.05)
    assert_recovers(drv, loop, move=False)


def test_an_emcy_stops_the_robot_until_its_cause_is_gone(running):
    drv, loop = running
    t0 = loop.snapshot.time
    drv.emulator.raise_emcy(34, 0x5000, 0x01)                # force board C7-C12: hardware error
    assert stop_time(loop, t0) <= BUDGET
    (fault,) = drv.faults()
    assert fault.code == "can.emcy" and "0x5000" in fault.message and "force board C7-C12" in fault.source
    with pytest.raises(DriverStateError, match="can.emcy"):
        drv.reset()                                          # the board's error register is still set
    drv.emulator.clear_emcy(34)
    loop.run_for(0.02)
    assert_recovers(drv, loop, move=False)


def test_a_drive_fault_is_reset(running):
    drv, loop = running
    t0 = loop.snapshot.time
    drv.emulator.raise_emcy(12, 0x2310, 0x03)                # drive C12: over-current, goes to FAULT
    assert stop_time(loop, t0) <= BUDGET
    assert "can.emcy" in codes(drv)
    loop.run_for(0.02)
    assert_recovers(drv, loop, move=False)                   # reset does the 402 fault reset


def test_a_drive_refusing_to_enable(running):
    drv, loop = running
    loop.estop("test")
    loop.run_for(0.01)
    drv.emulator.refuse_enable(7)
    loop.reset()
    snap = loop.run_for(0.01)                 # the refused reset leaves the robot stopped, and says why
    assert snap.state is LoopState.ESTOP
    assert any(t.code == "reset.refused" and "enable refused by node 7 (drive C7) (SWITCHED ON)" in t.message
               for t in snap.trips)
    assert codes(drv) == {"can.enable_refused"}
    assert {d.state for d in drv.emulator.drives} <= {"READY TO SWITCH ON"}   # the others off again
    drv.emulator.refuse_enable(7, False)
    drv.reset()
    loop.activate()
    assert loop.run_for(0.05).state is LoopState.RUNNING


def test_bus_off_stops_the_robot_and_recovers(running):
    drv, loop = running
    t0 = loop.snapshot.time
    drv.emulator.bus_off("can2")
    assert stop_time(loop, t0) <= loop.period * 2 + 1e-9
    assert "can.bus_off" in codes(drv)
    loop.run_for(0.05)
    with pytest.raises(DriverStateError, match="can.bus_off"):
        drv.reset()
    drv.emulator.bus_recover("can2")
    loop.run_for(0.02)
    assert_recovers(drv, loop, move=False)


def test_the_drives_fault_when_the_console_falls_silent(running):
    drv, loop = running
    emu = drv.emulator
    for _ in range(60):                                      # the plant runs on, the console sends nothing
        emu._on_sync("can0")
        emu.step(0.002)
    states = {d.state for d in emu.drives}
    assert states == {"FAULT"} and emu.sim.state.value == "inactive"
    loop.run_for(0.01)
    assert "can.emcy" in codes(drv)
    assert "0x8130" in next(f.message for f in drv.faults() if f.code == "can.emcy")


def test_lost_sdo_requests_are_retried_at_configuration_and_too_many_name_the_node():
    """Configuration is by SDO: a request lost on the bus is sent again (``sdo_retries``); more
    losses than that refuse the connection, naming the node, and leave nothing enabled."""
    drv = make_driver(None, emulate=True, lockstep=True, seed=1)
    retries = drv.config.bus.sdo_retries
    drv.emulator.lose_sdo_requests(16, retries)          # every request but the last try is lost
    try:
        drv.connect("tests")
        assert drv.emulator.device(16).sdo_losses == 0
        assert not drv.faults()
    finally:
        drv.close()
    drv = make_driver(None, emulate=True, lockstep=True, seed=1)
    drv.emulator.lose_sdo_requests(16, retries + 1)
    try:
        with pytest.raises(DriverError, match=r"node 16 \(drive C16\)"):
            drv.connect("tests")
    finally:
        drv.close()
