"""Faults over the emulated CAN bus: each gives a driver fault and the loop's protective stop within
50 ms of simulated time, nothing else breaks, and a reset recovers once the cause is gone. And the
console's own stalls (a full garbage collection holding the GIL) are no fault of the nodes, while
a node that really falls silent is still lost within the heartbeat timeout."""

from __future__ import annotations

import queue
import sys
import time

import canopen
import numpy as np
import pytest

from backend.control.loop import ControlLoop, LoopConfig
from backend.control.snapshot import LoopState
from drivers.base import DriverError, DriverStateError
from drivers.can import make_driver
from drivers.can.recovery import HEARTBEAT_LOST
from drivers.can.sdo import stall_tolerant_sdo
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


# ---------------------------------------------------------------------------------- the console's own stalls
def hold_the_gil(seconds: float) -> float:
    """Stall this whole process as a full garbage collection does: one C call that holds the GIL
    (no other thread runs) for at least ``seconds``; returns how long it took."""
    n = int(seconds / (min(_timed_sum(1_000_000) for _ in range(3)) / 1_000_000))
    while (took := _timed_sum(n)) < seconds:        # (a shorter try is a stall too: harmless)
        n = int(n * 1.2 * seconds / took)
    return took


def _timed_sum(n: int) -> float:
    t0 = time.monotonic()
    sum(range(n))
    return time.monotonic() - t0


def stalled_between(drv, t0: float, t1: float) -> float:
    return sum(max(0.0, min(start + d, t1) - max(start, t0)) for start, d in drv.stalls())


@pytest.fixture
def realtime():
    """The emulated bus in real time, connected, nothing enabled: the SYNC, the heartbeats and the
    monitor run by themselves. At 50 Hz, heartbeats and TPDOs timing out after 300 ms, the
    drives' consumer of the console's heartbeat after 600 ms (not 100 Hz and the floors, 100,
    50 and 250 ms; the stalls below are longer by as much): on a loaded 2-core machine the
    emulation, which needs most of a core at 100 Hz, starves one channel's thread for 150 ms
    now and then by itself. With the service's thread switch interval (0.5 ms, not Python's
    5 ms: a dozen threads take turns)."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    drv = make_driver(None, emulate=True, rate_hz=50.0, seed=1,
                      bus={"pdo_timeout_s": 0.3, "heartbeat_timeout_s": 0.3, "drive_heartbeat_consumer_s": 0.6})
    try:
        drv.connect("tests")
        time.sleep(0.2)
        assert not drv.faults(), drv.faults()
        yield drv
    finally:
        drv.close()
        sys.setswitchinterval(previous)


def heartbeat_lost_time(drv, source: str, timeout: float = 3.0) -> float:
    """Driver time at which ``source`` was reported lost (the fault's own time)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        lost = [f for f in drv.faults() if f.code == HEARTBEAT_LOST and f.source == source]
        if lost:
            return lost[0].time
        time.sleep(0.002)
    raise AssertionError(f"{source} was not reported lost within {timeout} s: {drv.faults()}")


def test_a_silent_node_is_lost_within_the_heartbeat_timeout(running):
    drv, loop = running
    bus = drv.config.bus
    t0 = drv.time
    drv.emulator.kill(5)
    loop.run_until(lambda s: any(f.code == HEARTBEAT_LOST for f in s.faults), 0.2)
    (lost,) = [f for f in drv.faults() if f.code == HEARTBEAT_LOST]
    assert lost.source == "node 5 (drive C5)"
    # silent since its last heartbeat, at most one period before the kill: lost after the timeout
    silent = lost.time - t0
    assert bus.heartbeat_timeout_s - bus.heartbeat_period_s <= silent <= bus.heartbeat_timeout_s + loop.period + 1e-9


def test_the_consoles_own_stall_is_not_a_lost_node(realtime):
    drv = realtime
    stall = hold_the_gil(1.0)
    assert stall > 3 * max(drv.config.bus.heartbeat_timeout_s, drv.config.bus.pdo_timeout)   # 3 timeouts silent
    time.sleep(0.5)
    assert not drv.faults(), f"the console's own {stall * 1e3:.0f} ms stall was blamed on the nodes: " \
                             f"{[f.message for f in drv.faults()][:4]}"
    assert drv.read().all_valid
    assert max(d for _, d in drv.stalls()) > 0.9 * stall               # seen by the monitor, and reported


def test_a_node_that_falls_silent_is_still_lost_in_time_with_or_without_a_stall(realtime):
    drv = realtime
    bus = drv.config.bus
    slack = 0.1                       # the monitor's period, a wake-up late by up to one, scheduling
    for node, stall_s in ((5, 0.0), (12, 0.8)):
        source = f"node {node} (drive C{node})"
        t_kill = drv.time
        drv.emulator.kill(node)
        if stall_s:
            time.sleep(0.03)
            assert hold_the_gil(stall_s) >= stall_s
        t_lost = heartbeat_lost_time(drv, source)
        assert t_lost - t_kill >= bus.heartbeat_timeout_s - 0.05           # not before it could be
        heard = t_lost - t_kill - stalled_between(drv, t_kill, t_lost)     # the console's running time
        assert heard <= bus.heartbeat_timeout_s + slack, (stall_s, heard, drv.stalls())
        blamed = [f.message for f in drv.faults() if f.source not in ("node 5 (drive C5)", "node 12 (drive C12)")]
        assert not blamed, (blamed[:4], drv.stalls())


class _LateQueue:
    """An SDO client's response queue whose first wait comes back ``stall`` s late (the waiting
    process was stalled), the answer arriving just after."""

    def __init__(self, stall: float, answer: bytes | None):
        self.stall, self.answer, self.calls = stall, answer, 0

    def get(self, block=True, timeout=None):
        self.calls += 1
        if self.calls == 1:
            time.sleep(timeout + self.stall)
            raise queue.Empty
        if self.answer is None:
            time.sleep(timeout)
            raise queue.Empty
        return self.answer


def test_an_sdo_wait_does_not_count_the_consoles_own_stall():
    sdo = canopen.sdo.SdoClient(0x601, 0x581, canopen.ObjectDictionary())
    sdo.RESPONSE_TIMEOUT = 0.1
    answer = bytes([0x4B, 0x41, 0x60, 0, 0x37, 0x02, 0, 0])              # upload 0x6041 = 0x0237
    sdo.responses = _LateQueue(0.3, answer)
    with pytest.raises(canopen.SdoCommunicationError):
        canopen.sdo.SdoClient.read_response(sdo)                         # canopen's: the stall was a timeout
    stall_tolerant_sdo(sdo)
    sdo.responses = _LateQueue(0.3, answer)
    assert sdo.read_response() == answer
    sdo.responses = _LateQueue(0.0, None)                                # a server that never answers
    t0 = time.monotonic()
    with pytest.raises(canopen.SdoCommunicationError, match="No SDO response"):
        sdo.read_response()
    assert 0.1 <= time.monotonic() - t0 < 0.15
    sdo.responses = _LateQueue(0.3, None)                                # ... even across a stall
    t0 = time.monotonic()
    with pytest.raises(canopen.SdoCommunicationError):
        sdo.read_response()
    assert 0.4 <= time.monotonic() - t0 < 0.45


def test_an_sdo_request_takes_its_own_answer_not_the_late_one_of_the_request_before():
    sdo = stall_tolerant_sdo(canopen.sdo.SdoClient(0x601, 0x581, canopen.ObjectDictionary()))
    sdo.RESPONSE_TIMEOUT = 0.1
    sdo.send_request = lambda request: None
    late = bytes([0x43, 0x64, 0x60, 0, 0x10, 0x27, 0, 0])               # upload 0x6064 (timed out before)
    mine = bytes([0x60, 0x7A, 0x60, 0, 0, 0, 0, 0])                      # download 0x607A done
    write = bytes([0x23, 0x7A, 0x60, 0, 0x10, 0x27, 0, 0])
    sdo.responses = queue.Queue()
    sdo.responses.put(late)
    sdo.responses.put(mine)
    sdo.responses.empty = lambda: True                                   # both arrive after the request
    assert sdo.request_response(write) == mine
    sdo.responses = queue.Queue()
    sdo.responses.put(bytes([0x80, 0x64, 0x60, 0, 0, 0, 0x02, 0x06]))    # an abort, for the earlier one
    sdo.responses.put(bytes([0x80, 0x7A, 0x60, 0, 0x30, 0, 0x09, 0x06]))  # this one's: value out of range
    sdo.responses.empty = lambda: True
    with pytest.raises(canopen.SdoAbortedError) as err:
        sdo.request_response(write)
    assert err.value.code == 0x06090030
