"""A minute of the service under load with work cycling on the robot (the soak of issue 12, short).

``benchmarks/soak_service.py`` for 60 s: the prototype robot in dual loop, 20 WebSocket
telemetry clients and 30 REST reads/s, while joint moves, tip paths, a teleoperation stream and
joint targets follow each other. Nothing may stop the robot, no tick may overrun into a trip and
the recorder may not lose a record.
"""

from __future__ import annotations

from benchmarks.soak_service import run


def test_a_minute_of_load_and_work_stops_nothing_and_loses_nothing():
    lines: list[str] = []
    r = run(60.0, report=lines.append)
    assert r["protective_stops"] == 0, r["stops"]
    assert r["overrun_trips"] == 0, r["stops"]
    assert r["recorder_dropped"] == 0 and r["recorded"] > 0, r
    done = r["cycle"]
    assert done["joint move"] >= 1 and done["tip path"] >= 1 and done["teleop stream"] >= 1, (done, r["failures"])
    assert not r["failures"], r["failures"]
    assert not r["rest_errors"], r["rest_errors"][:5]
