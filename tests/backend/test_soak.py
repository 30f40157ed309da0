"""A minute of the service under load with work cycling on the robot (the soak of issue 12, short).

``benchmarks/soak_service.py`` for 60 s: the prototype robot in dual loop, 20 WebSocket
telemetry clients and 30 REST reads/s, while joint moves, tip paths, a teleoperation stream and
joint targets follow each other. Nothing may stop the robot, no tick may overrun into a trip and
the recorder may not lose a record.

This virtual machine stops both its CPUs for up to ~30 ms every two minutes, whatever runs
(``benchmarks/bare_stalls.py``: a bare thread at the highest priority sees it too). The loop
rides such a stall out (an old sensor frame must stay old for 3 ticks to trip); should a minute
still see a stop, it is reported as a warning and a second minute is run, which must be clean:
two stopped minutes in a row fail. The 10-minute soak in the README counts every stop.
"""

from __future__ import annotations

import warnings

from benchmarks.soak_service import run


def _problems(r: dict) -> list[str]:
    out = []
    if r["protective_stops"] or r["overrun_trips"]:
        out.append(f"stops: {r['stops']}")
    if r["recorder_dropped"]:
        out.append(f"recorder dropped {r['recorder_dropped']} records")
    if r["failures"]:
        out.append(f"failures: {r['failures']}")
    return out


def test_a_minute_of_load_and_work_stops_nothing_and_loses_nothing():
    lines: list[str] = []
    r = run(60.0, report=lines.append)
    first = _problems(r)
    if first:
        warnings.warn(f"the first minute of the soak stopped the robot; a second minute follows: {first}")
        r = run(60.0, report=lines.append)
    assert r["protective_stops"] == 0, r["stops"]
    assert r["overrun_trips"] == 0, r["stops"]
    assert r["recorder_dropped"] == 0 and r["recorded"] > 0, r
    done = r["cycle"]
    assert done["joint move"] >= 1 and done["tip path"] >= 1 and done["teleop stream"] >= 1, (done, r["failures"])
    assert not r["failures"], r["failures"]
    assert not r["rest_errors"], r["rest_errors"][:5]
