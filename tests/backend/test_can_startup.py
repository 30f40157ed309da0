"""``csr serve --driver can --emulate --rate 100`` starts running, every time (issue 11, item 9).

The service's start-up garbage collection (``gc_freeze``) used to stall the whole process for a
few hundred milliseconds while the CAN master and its emulated devices already ran in it, and
the master counted its own stall as silent nodes. Now the master runs in the loop process (one
collection before the driver connects, none after) and the devices in a process of their own.
Three real starts in a row, each must reach ``running`` with no trip and no driver fault and
stay so for a few seconds.

What it needs of the machine: no other real-time service beside it. Measured on the 2-core
machine: 9 of 9 starts with two CPU hogs or another ``csr serve`` running; with another service
*and* a browser rendering its 3D scene in software, 1 of 3 (the two services' real-time threads
then share the two cores, and the emulated devices, Python threads, miss their PDO deadlines).
"""

from __future__ import annotations

import time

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


@pytest.mark.parametrize("start", range(1, STARTS + 1))
def test_the_emulated_can_service_starts_running_without_faults(tmp_path, start):
    srv = CanServer(tmp_path / "var", "--driver", "can", "--emulate", "--rate", "100")
    try:
        with srv.client() as client:
            snap = client.get("/api/state").json()["snapshot"]
            problems = _problems(snap)
            assert not problems, f"start {start}: not running after start-up: {problems[:6]} " \
                                 f"({len(problems)} in all)"
            first_tick = snap["tick"]
            end = time.monotonic() + HOLD_S
            while time.monotonic() < end:
                time.sleep(0.1)
                snap = client.get("/api/state").json()["snapshot"]
                problems = _problems(snap)
                assert not problems, f"start {start}: stopped while running: {problems[:6]} " \
                                     f"({len(problems)} in all)"
            assert snap["tick"] - first_tick >= 0.5 * HOLD_S * 100, "the loop did not keep ticking at ~100 Hz"
    finally:
        code = srv.stop()
    assert code in (0, -15) and "stopped cleanly" in srv.log(), f"unclean shutdown ({code}):\n{srv.log()}"
