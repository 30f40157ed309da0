"""Live telemetry over WebSocket: rate, slow clients drop frames, foreign origins are refused."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus

from serverproc import receive_for, telemetry


def test_stream_at_the_telemetry_rate_and_a_slower_one(server):
    with telemetry(server) as ws:
        frames = receive_for(ws, 2.0)
    assert 80 <= len(frames) <= 110, len(frames)                  # 50 Hz default
    ticks = [f["tick"] for f in frames]
    assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
    f = frames[-1]
    assert len(f["measured_angles"]) == 6 and len(f["motor_positions"]) == 18 and "stats" in f
    assert time.time() - f["wall_time"] < 1.0
    assert all(g["wall_time"] <= g["sent_time"] <= g["wall_time"] + 1.0 for g in frames)   # encoded after the tick
    # the joint centres come with the frame (the console has no kinematics of its own)
    from model.kinematics import pose_from_angles
    from model.params import RobotParams
    for pose, table, key in (("desired_angles", "table_desired", "joint_centres_desired"),
                             ("measured_angles", "table_measured", "joint_centres_measured")):
        expected = pose_from_angles(np.array(f[pose]), RobotParams()).joint_centers + [f[table], 0.0, 0.0]
        assert np.allclose(f[key], expected, atol=1e-12), key
    # and each cable's tension class, by the rule the scene's colours use
    from backend.telemetry import tension_classes
    config = server.client().get("/api/console/config").json()
    assert f["tension_classes"] == tension_classes(f["measured_tensions"], config["min_tension"], config["max_tension"])
    assert set(f["tension_classes"]) <= {"slack", "nominal", "high", "overload"}
    with telemetry(server, "?rate=10") as ws:
        slow = receive_for(ws, 2.0)
    assert 15 <= len(slow) <= 25, len(slow)


def test_a_stalled_client_does_not_slow_the_others(server):
    stalled = telemetry(server, close_timeout=0.2)          # never reads: its socket buffers fill, then it only skips frames
    try:
        time.sleep(1.0)
        with telemetry(server) as ws:
            frames = receive_for(ws, 2.0)
        assert len(frames) >= 80, len(frames)
        timing = server.client().get("/api/state/timing", params={"seconds": 2}).json()
        assert timing["error_p50"] < 0.5e-3, timing
    finally:
        stalled.close()


def test_foreign_origins_are_refused(server):
    with pytest.raises(InvalidStatus) as info:
        with telemetry(server, origin="http://evil.example.com"):
            pass
    assert info.value.response.status_code == 403
    with telemetry(server, origin=server.url) as ws:                  # the console's own origin
        assert json.loads(ws.recv(timeout=2))["tick"] > 0
    with pytest.raises(InvalidStatus):
        with telemetry(server, "?rate=-1"):
            pass
