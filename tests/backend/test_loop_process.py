"""The control loop in a process of its own (issue 12): each side survives the other's death, and a
reader that falls behind never blocks the loop.

Real ``csr serve`` processes (the simulated robot in its device process, the loop in its loop
process), killed with SIGKILL as a crash or an operator would.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

import httpx
import numpy as np
import pytest

from backend.loophost.ring import SnapshotRing, Truth, snapshot_of
from backend.control.snapshot import LoopState, LoopStats, Snapshot, frozen
from drivers.shm import SharedRecords
from serverproc import ServerProcess, snapshot, wait_running

ALPHA3 = (2, 0)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _health(srv) -> dict:
    return httpx.get(srv.url + "/api/health", timeout=5).json()


def _move_alpha3(c, op, degrees: float) -> None:
    angles = [[0.0, 0.0] for _ in range(6)]
    angles[ALPHA3[0]][ALPHA3[1]] = degrees
    r = c.post("/api/jobs/move-to", headers=op, json={"angles_deg": angles, "settle_s": 0.2})
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    deadline = time.monotonic() + 30
    while c.get(f"/api/jobs/{job}").json()["state"] in ("queued", "running"):
        assert time.monotonic() < deadline, "the move did not end"
        time.sleep(0.1)
    assert c.get(f"/api/jobs/{job}").json()["state"] == "succeeded"


def _wait_loop_process_gone(srv, failure: str, timeout: float = 5.0) -> None:
    """Until the server's health says its loop process is not alive (``failure`` after ``timeout`` s)."""
    deadline = time.monotonic() + timeout
    while _health(srv)["loop_process"]["alive"]:
        assert time.monotonic() < deadline, failure
        time.sleep(0.01)


def test_a_killed_loop_process_is_reported_commands_wait_and_a_reset_restarts_where_the_robot_is(tmp_path):
    srv = ServerProcess(tmp_path / "var")
    try:
        op = srv.operator()
        with srv.client() as c:
            wait_running(c, op)
            _move_alpha3(c, op, 12.0)
            before = snapshot(c)
            assert before["measured_angles"][ALPHA3[0]][ALPHA3[1]] == pytest.approx(np.radians(12.0), abs=2e-3)
            health = _health(srv)
            pid = health["loop_process"]["pid"]
            assert health["loop_process"]["alive"] and pid != srv.proc.pid
            killed_at = time.monotonic()
            os.kill(pid, signal.SIGKILL)
            # noticed without a request asking: the server's own record of when
            _wait_loop_process_gone(srv, "the server did not notice the loop process died")
            status = _health(srv)["loop_process"]
            assert "died (killed by signal 9)" in status["lost"], status
            assert status["noticed_after_s"] is not None
            assert status["lost_at"] - killed_at < 0.1, f"noticed {status['lost_at'] - killed_at:.3f} s after the kill"
            s = snapshot(c)
            assert s["state"] == "stopped" and s["trips"][-1]["code"] == "loop.lost", s["trips"]
            for path, body in (("/api/commands/joint-target", {"angles": [[0, 0]] * 6}), ("/api/commands/hold", None),
                               ("/api/jobs/move-to", {"angles": [[0, 0]] * 6})):
                r = c.post(path, headers=op, json=body)
                assert r.status_code == 409 and "died" in r.json()["detail"], (path, r.status_code, r.text)
            # the drives braked on their own: the robot stays where it was
            r = c.post("/api/commands/reset", headers=op)
            assert r.status_code == 200, r.text
            wait_running(c, op, timeout=30)
            health = _health(srv)["loop_process"]
            assert health["alive"] and health["pid"] != pid and health["restarts"] == 1
            after = snapshot(c)
            assert after["tick"] > before["tick"]                    # the numbering goes on
            for key in ("measured_angles", "desired_angles"):
                a = np.asarray(after[key], dtype=float)
                assert np.abs(a - np.asarray(before["measured_angles"])).max() < 2e-3, (key, a[ALPHA3[0]])
            _move_alpha3(c, op, 0.0)                                   # and it moves again
    finally:
        srv.stop()


def test_a_loop_process_told_to_stop_stops_the_robot_and_the_server_says_why(tmp_path):
    """SIGTERM to the loop process alone (a service manager stopping every process of the
    service at once does so): it stops the robot, turns the drives off and exits; the server
    reports that, not a death, and a reset brings a new loop back."""
    srv = ServerProcess(tmp_path / "var")
    try:
        op = srv.operator()
        with srv.client() as c:
            wait_running(c, op)
            pid = _health(srv)["loop_process"]["pid"]
            os.kill(pid, signal.SIGTERM)
            _wait_loop_process_gone(srv, "the loop process told to stop did not end")
            status = _health(srv)["loop_process"]
            assert "ended (told to stop (SIGTERM))" in status["lost"] and "drives off" in status["lost"], status
            report = json.loads((tmp_path / "var" / "loop-exit.json").read_text())
            assert report["pid"] == pid and report["exit"] == "told to stop (SIGTERM)", report
            assert report["state"] == "protective_stop" and "server.lost" in report["trips"], report
            assert report["server_lost"]["drives_off_after_s"] < 0.1, report     # drives off, answered
            r = c.post("/api/commands/hold", headers=op)
            assert r.status_code == 409 and "told to stop" in r.json()["detail"], r.text
            assert c.post("/api/commands/reset", headers=op).status_code == 200
            wait_running(c, op, timeout=30)
            assert _health(srv)["loop_process"]["pid"] != pid
    finally:
        srv.stop()


def test_a_killed_server_leaves_the_robot_stopped_and_nothing_running(tmp_path):
    srv = ServerProcess(tmp_path / "var", env={"CSR_IDLE_POLLERS": "true"})    # its helpers must go too
    try:
        op = srv.operator()
        health = _health(srv)
        loop_pid = health["loop_process"]["pid"]
        device_pid = health["sim_device"]["pid"]
        with srv.client() as c:
            wait_running(c, op)
            from serverproc import processes
            helpers = [pid for pid, (ppid, _, _) in processes().items() if ppid == loop_pid]   # idle pollers
            assert _health(srv)["loop_process"]["realtime"]["idle_pollers"] == sorted(os.sched_getaffinity(0))
            assert len(helpers) == len(os.sched_getaffinity(0)), helpers
            angles = [[0.0, 0.0] for _ in range(6)]
            angles[ALPHA3[0]][ALPHA3[1]] = 15.0
            assert c.post("/api/commands/joint-target", headers=op, json={"angles_deg": angles}).status_code == 200
            time.sleep(0.3)                                        # moving
        srv.kill()                                                 # SIGKILL the server only
        deadline = time.monotonic() + 10
        while _alive(loop_pid) or _alive(device_pid) or any(_alive(pid) for pid in helpers):
            assert time.monotonic() < deadline, "the loop process, the device process or an idle poller still runs"
            time.sleep(0.05)
    finally:
        srv.kill()
    loop = json.loads((tmp_path / "var" / "loop-exit.json").read_text())
    assert loop["exit"] == "the server died", loop
    assert loop["state"] == "protective_stop" and "server.lost" in loop["trips"], loop
    lost = loop["server_lost"]
    # from the notice (the killed server's pipe closing, or its death signal) to the drives-off
    # command: the protective stop, 20 ms of hold, drives off; the device, which sees the server
    # gone too, has braked by itself meanwhile (its report below). The server's last heartbeat is
    # older by the kernel's teardown of the killed process (10-90 ms on this machine).
    assert lost["drives_off_requested_after_s"] < 0.05, lost
    assert lost["last_heartbeat_age_s"] < 0.5, lost
    device = json.loads((tmp_path / "var" / "sim-device.json").read_text())
    assert device["drives_on"] is False, device
    assert device["exit"] == "the service that started it is gone", device


def test_over_emulated_can_a_killed_loop_process_makes_every_drive_quick_stop_on_its_heartbeat_consumer(tmp_path):
    """The emulated CAN devices run in a process of their own (as hardware outlives its master):
    with the loop process gone, no master heartbeat comes; every drive's heartbeat consumer
    (0x1016, set by the master at start-up) times out and the drive faults (EMCY 0x8130), drives
    off. A reset starts a new loop process that brings them back."""
    srv = ServerProcess(tmp_path / "var", "--driver", "can", "--emulate", "--rate", "100")
    try:
        op = srv.operator()
        with srv.client() as c:
            wait_running(c, op, timeout=60)
            health = _health(srv)
            devices = health["can_emulator"]["devices"]
            assert health["can_emulator"]["alive"] and health["can_emulator"]["pid"] != health["loop_process"]["pid"]
            assert {d["state"] for d in devices["drives"].values()} == {"OPERATION ENABLED"}, devices
            assert devices["plant_drives_on"]
            os.kill(health["loop_process"]["pid"], signal.SIGKILL)
            killed_at = time.monotonic()
            deadline = killed_at + 5
            while True:
                devices = _health(srv)["can_emulator"]["devices"]
                states = {d["state"] for d in devices["drives"].values()}
                if states == {"FAULT"}:
                    break
                assert time.monotonic() < deadline, devices
                time.sleep(0.02)
            faulted_after = time.monotonic() - killed_at
            assert {d["error_code"] for d in devices["drives"].values()} == {0x8130}, devices
            assert not devices["plant_drives_on"]
            # the consumer time (0.25 s on the emulated bus) and this test's polling
            assert faulted_after < 1.0, faulted_after
            assert c.post("/api/commands/reset", headers=op).status_code == 200
            wait_running(c, op, timeout=60)
            devices = _health(srv)["can_emulator"]["devices"]
            assert {d["state"] for d in devices["drives"].values()} == {"OPERATION ENABLED"}, devices
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- readers that stall
def _snap(tick: int) -> Snapshot:
    z, c = frozen(np.zeros((6, 2))), frozen(np.zeros(18))
    return Snapshot(tick=tick, time=tick * 0.002, state=LoopState.RUNNING, mode="dual", desired_angles=z,
                    measured_angles=z, desired_tensions=c, measured_tensions=c, theory_lengths=c,
                    measured_distances=c, motor_command=c, motor_positions=c, table_desired=0.0,
                    table_measured=0.0, reference_done=True, stats=LoopStats(0.002))


def test_the_recorder_wakes_for_a_batch_of_the_rings_records_and_records_every_one(tmp_path):
    """From the loop process's ring the recorder wakes every RING_WAKE_S (not for each snapshot at
    its 100 Hz) and records every 5th tick of the 500 Hz loop since, in order, none lost."""
    import threading
    from types import SimpleNamespace

    from mcap.reader import make_reader

    from backend.recording.recorder import RING_WAKE_S, Recorder

    ring = SnapshotRing.create(4096)
    reads = []

    def read_since(cursor, limit=None):
        reads.append(time.monotonic())
        return ring.read_since(cursor, limit)

    loop = SimpleNamespace(read_since=read_since, ring=ring, config=SimpleNamespace(rate_hz=500.0), snapshot=None)
    recorder = Recorder(loop, tmp_path, rate_hz=100.0, record_motion=False)
    stop = threading.Event()

    def loop_thread():                                   # 500 Hz, as the loop process publishes
        tick, t0 = 0, time.monotonic()
        while not stop.is_set():
            tick += 1
            ring.write(_snap(tick), time.time())
            time.sleep(max(t0 + tick * 0.002 - time.monotonic(), 0.0))

    writer = threading.Thread(target=loop_thread)
    try:
        recorder.start()
        name = recorder.begin("job-1", {"kind": "test"})
        writer.start()
        time.sleep(1.5)
        stop.set()
        writer.join()
        time.sleep(2 * RING_WAKE_S)                      # its last wake-up takes what came before the stop
        recorder.end("job-1", "done")
    finally:
        stop.set()
        recorder.stop()
        ring.close()
        ring.unlink()
    with open(tmp_path / name, "rb") as f:
        ticks = [json.loads(m.data)["tick"] for _, ch, m in make_reader(f).iter_messages()
                 if ch.topic == "/csr/snapshot"]
    assert len(ticks) >= 100 and recorder.dropped == 0
    assert all(b - a == 5 for a, b in zip(ticks, ticks[1:])), ticks       # every 5th tick, none missing
    wakes = np.diff(reads)
    # a batch of snapshots per wake-up (RING_WAKE_S), not one wake-up per snapshot (every 10 ms)
    assert np.median(wakes) > 2.5 / 100.0 and np.median(wakes) > 0.8 * RING_WAKE_S, np.median(wakes)


def test_a_reader_that_falls_behind_loses_records_counted_and_the_writer_never_waits():
    ring = SnapshotRing.create(64)
    reader = SnapshotRing.attach(ring.name)
    try:
        for tick in range(1, 41):
            ring.write(_snap(tick), 1.0, Truth(np.zeros((6, 2)), 0.0))
        records, cursor, lost = reader.read_since(0)
        assert [int(r["tick"]) for r in records] == list(range(1, 41)) and lost == 0 and cursor == 40
        for tick in range(41, 241):                        # the reader stalls for 200 records, the ring holds 64
            ring.write(_snap(tick), 1.0)
        records, cursor, lost = reader.read_since(cursor)
        ticks = [int(r["tick"]) for r in records]
        assert cursor == 240 and ticks == list(range(240 - len(ticks) + 1, 241)) and len(ticks) >= 60
        assert lost == 200 - len(ticks)                    # every record it did not get is counted
        snap, wall, truth = snapshot_of(records[-1])
        assert snap.tick == 240 and truth is None
    finally:
        reader.close()
        ring.close()
        ring.unlink()


def test_a_latest_value_cell_is_never_torn_while_its_writer_is_preempted():
    cell = SharedRecords.create(np.dtype([("a", "<f8", 64), ("b", "<f8", 64)]), 4)
    try:
        r = np.zeros((), cell.payload)
        for n in range(1, 6):
            r["a"], r["b"] = n, n
            cell.write(r)
        # the writer stops half-way through record 6: seq_begin written, payload half-copied
        k = 5 % cell.size
        cell.slots["seq_begin"][k] = 6
        cell.slots["payload"]["a"][k] = 6
        n, payload = cell.latest()
        assert n == 5 and (payload["a"] == 5).all() and (payload["b"] == 5).all()
    finally:
        cell.close()
        cell.unlink()


def test_a_stalled_server_does_not_stall_the_loop(tmp_path):
    """The whole server process stopped for 2 s (SIGSTOP): no telemetry, no REST, no recorder;
    the loop process goes on ticking on time, and the recorder, back, has lost nothing."""
    srv = ServerProcess(tmp_path / "var")
    try:
        op = srv.operator()
        with srv.client() as c:
            wait_running(c, op)
            assert c.post("/api/commands/joint-target", headers=op,
                          json={"angles_deg": [[0, 0], [0, 0], [8, 0], [0, 0], [0, 0], [0, 0]]}).status_code == 200
            before = _health(srv)
            # the real-time report names the kernel's preemption model; a non-preemptible kernel
            # under a real-time loop is a start warning
            from drivers.realtime import kernel_preemption
            model, sentence = kernel_preemption()
            realtime = before["loop_process"]["realtime"]
            assert (realtime["kernel_model"], realtime["kernel"]) == (model, sentence)
            if realtime["policy"] != "other" and model in ("none", "voluntary"):
                assert any(sentence in w for w in before["warnings"]), before["warnings"]
            # idle CPUs are kept from halting while the loop runs (PM QoS), or the health says why
            # not: refused (not root), or of no effect (no cpuidle driver); idle pollers only when asked
            from drivers.realtime import CPU_LATENCY_QOS, cpuidle_driver
            assert realtime["idle_pollers"] == [], realtime
            if os.access(CPU_LATENCY_QOS, os.W_OK):
                assert realtime["cpu_wake_latency_us"] == 0, realtime
                with open(CPU_LATENCY_QOS, "rb") as qos:
                    assert int.from_bytes(qos.read(4), sys.byteorder, signed=True) == 0
                no_effect = [r for r in realtime["refused"] if "no cpuidle driver" in r]
                assert len(no_effect) == (cpuidle_driver() == "none"), realtime["refused"]
            else:
                assert realtime["cpu_wake_latency_us"] is None
                assert any("CPU wake-up latency limit refused" in r for r in realtime["refused"])
            os.kill(srv.proc.pid, signal.SIGSTOP)
            time.sleep(2.0)
            os.kill(srv.proc.pid, signal.SIGCONT)
            time.sleep(1.0)
            timing = c.get("/api/state/timing", params={"seconds": 3.0}).json()
            after = _health(srv)
            s = snapshot(c)
        assert after["loop_process"]["pid"] == before["loop_process"]["pid"] and after["loop_process"]["alive"]
        assert s["state"] == "running", s["trips"]
        assert timing["ticks"] > 0.9 * 3.0 / timing["period"], timing          # no gap in the ticks
        assert timing["error_max"] < 0.05, timing
        assert after["recorder"]["dropped"] == 0 and after["recorder"]["recorded"] > before["recorder"]["recorded"]
    finally:
        srv.stop()


def test_the_loop_rings_the_followers_doorbell_on_due_ticks_and_state_changes_and_never_waits():
    """The loop thread tells the server's follower that a tick it wants is in the ring (every
    ``doorbell_every``-th tick, and any change of state at once) by a byte down a pipe; a follower
    that does not read fills the pipe and the rings are dropped, never waited for; a closed
    follower end is no error of the loop's."""
    from backend.loophost.child import Doorbell, drain

    r, w = os.pipe()
    try:
        bell = Doorbell(w, every=5)
        states = ["running"] * 12 + ["estop"] * 3
        for tick, state in enumerate(states, start=1):
            bell.after_publish(tick, state)
        assert bell.rung == 5                          # tick 1 (a first state), 5, 10, 13 (e-stop), 15
        assert os.read(r, 100) == b"\0" * 5
        capacity = 1 << 20                             # more rings than any pipe holds
        for tick in range(20, 20 + 5 * capacity, 5):
            bell.after_publish(tick, "estop")
        assert bell.dropped > 0 and bell.rung + bell.dropped == 5 + capacity
        os.set_blocking(r, False)
        assert drain(r) is True                        # emptied, all at once
        with pytest.raises(BlockingIOError):
            os.read(r, 1)
        os.close(w)
        w = None
        assert drain(r) is False                       # the loop process's end closed
    finally:
        os.close(r)
        if w is not None:
            os.close(w)
    r2, w2 = os.pipe()
    os.close(r2)
    try:
        Doorbell(w2, every=1).after_publish(1, "running")   # nobody listening: no error for the loop
    finally:
        os.close(w2)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs")
def test_a_pinned_loop_process_has_its_device_process_on_its_cpus(tmp_path):
    """``loop_cpu``: the simulated robot's process runs on the loop's CPUs, so that a virtual
    machine's CPU the host stops stops both together (never the device alone while the loop ticks
    on another CPU: its frames would age out)."""
    from serverproc import processes

    cpu = max(os.sched_getaffinity(0))
    srv = ServerProcess(tmp_path / "var", env={"CSR_LOOP_CPU": f"[{cpu}]"})
    try:
        with srv.client() as c:
            wait_running(c, srv.operator())
            assert _health(srv)["loop_process"]["realtime"]["cpus"] == [cpu]
        spawned = [pid for pid, (ppid, _, cmd) in processes().items()
                   if ppid == srv.proc.pid and b"spawn_main" in cmd]
        assert len(spawned) == 2, spawned                              # the device process and the loop process
        assert all(os.sched_getaffinity(pid) == {cpu} for pid in spawned), \
            {pid: os.sched_getaffinity(pid) for pid in spawned}
    finally:
        srv.stop()
