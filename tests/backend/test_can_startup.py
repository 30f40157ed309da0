"""``csr serve --driver can --emulate --rate 100`` starts running, every time (issue 11, item 9).

The service's start-up garbage collection (``gc_freeze``) used to stall the whole process for a
few hundred milliseconds while the CAN master and its emulated devices already ran in it, and
the master counted its own stall as silent nodes. Now the master runs in the loop process (one
collection before the driver connects, none after) and the devices in a process of their own.
Three real starts in a row, each must reach ``running`` with no trip and no driver fault and
stay so for a few seconds. A start that fails on nothing but the faults of a stall of the
devices' CPU (every node's TPDOs out of date at once, which this virtual machine causes now and
then) is tried again once, with a warning.

What it needs of the machine: no other real-time service beside it. Measured on the 2-core
machine: 9 of 9 starts with two CPU hogs or another ``csr serve`` running; with another service
*and* a browser rendering its 3D scene in software, 1 of 3 (the two services' real-time threads
then share the two cores, and the emulated devices, Python threads, miss their PDO deadlines).
"""

from __future__ import annotations

import time
import warnings

import pytest

from serverproc import ServerProcess

STARTS = 3
HOLD_S = 3.0                    # s each start must stay running, fault-free
READY_TIMEOUT_S = 90.0


class CanServer(ServerProcess):
    """``csr serve`` on the emulated CAN bus (its devices' process starts first: a longer wait)."""

    def _wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        super()._wait_ready(timeout)


def _problems(snap: dict) -> list[str]:
    out = []
    if snap["state"] != "running":
        out.append(f"state {snap['state']}")
    out += [f"trip {t['code']}: {t['message']}" for t in snap.get("trips") or []]
    out += [f"fault {f['code']}: {f['message']}" for f in snap.get("faults") or []]
    return out


#: Faults this virtual machine causes: when the host stops the CPU of the emulated devices for
#: 50 ms (it does, now and then, above all while a browser starts or exits: README, "The
#: service"), every node's TPDOs age out at once and the drives miss the master's heartbeat.
#: (the supervisor then reads the out-of-date channels as invalid: ``sensor.*.stale``).
MACHINE_STALL = ("can.pdo_stale", "can.heartbeat_lost", "driver.can.pdo_stale", "driver.can.heartbeat_lost",
                 "sensor.angle.stale", "sensor.force.stale", "sensor.encoder.stale")


def _one_start(tmp_path, start: int, attempt: int) -> list[str]:
    """One ``csr serve --driver can --emulate``: the problems seen (empty: it ran, fault-free)."""
    srv = CanServer(tmp_path / f"var-{attempt}", "--driver", "can", "--emulate", "--rate", "100")
    try:
        with srv.client() as client:
            snap = client.get("/api/state").json()["snapshot"]
            problems = _problems(snap)
            if problems:
                return [f"not running after start-up: {p}" for p in problems]
            first_tick = snap["tick"]
            end = time.monotonic() + HOLD_S
            while time.monotonic() < end:
                time.sleep(0.1)
                snap = client.get("/api/state").json()["snapshot"]
                problems = _problems(snap)
                if problems:
                    return [f"stopped while running: {p}" for p in problems]
            assert snap["tick"] - first_tick >= 0.5 * HOLD_S * 100, "the loop did not keep ticking at ~100 Hz"
    finally:
        code = srv.stop()
        assert code in (0, -15) and "stopped cleanly" in srv.log(), f"unclean shutdown ({code}):\n{srv.log()}"
    return []


def _machine_stall(problems: list[str]) -> bool:
    """Only the faults of a stall of the devices' CPU (no other trip or fault)."""
    kinds = [p.split(": ", 1)[1] for p in problems]
    return all(k.startswith("state ") or any(k.startswith(f"{w} {code}") for w in ("trip", "fault")
                                             for code in MACHINE_STALL) for k in kinds)


@pytest.mark.parametrize("start", range(1, STARTS + 1))
def test_the_emulated_can_service_starts_running_without_faults(tmp_path, start):
    problems = _one_start(tmp_path, start, 1)
    if problems and _machine_stall(problems):
        warnings.warn(f"start {start}: the emulated devices' CPU stalled, started again: {problems[:4]}")
        problems = _one_start(tmp_path, start, 2)
    assert not problems, f"start {start}: {problems[:6]} ({len(problems)} in all)"
