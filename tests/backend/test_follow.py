"""Follow-the-leader teleoperation on the simulated robot, over the REST API of a real ``csr serve``:
feed and steer, the body on the path, the deadman, the table's travel, retract to the start."""

from __future__ import annotations

import time

import numpy as np
import pytest

from model.kinematics import world_joint_centres
from model.params import RobotParams
from model.planning import pursuit_rates
from serverproc import wait_job, wait_running

P = RobotParams()
SEND = 0.1                    # s between commands (the console sends at 10 Hz)


def _drive(c, op, seconds: float, **command) -> dict:
    """Send ``command`` every SEND s for ``seconds``; the last status."""
    end = time.monotonic() + seconds
    status = None
    while time.monotonic() < end:
        r = c.post("/api/console/follow", headers=op, json=command)
        assert r.status_code == 200, r.text
        status = r.json()
        time.sleep(SEND)
    return status


def _snap(c) -> dict:
    return c.get("/api/state").json()["snapshot"]


def _at_rest(c, timeout: float = 3.0, reference: int = 0) -> dict:
    """The first snapshot at rest whose reference is ``reference`` or a later one."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        snap = _snap(c)
        if snap["reference_id"] >= reference and snap["reference_done"]:
            return snap
        time.sleep(0.05)
    raise AssertionError(f"the robot did not come to rest (reference {reference})")


STRAIGHT = [[0.0, 0.0]] * 6


def _move(c, op, table: float, angles=STRAIGHT, timeout: float = 15.0) -> dict:
    """Move to ``angles`` (rad) with the table at ``table`` (m); the snapshot at rest there (the
    first one of the move's reference that is done: one read just after the command may be from
    before it, the robot at rest where it was)."""
    r = c.post("/api/commands/joint-target", headers=op, json={"angles": angles, "table": table})
    assert r.status_code == 200, r.text
    return _at_rest(c, timeout, r.json()["reference_id"])


def _tip(snap, key="desired") -> np.ndarray:
    table = snap["table_desired"] if key == "desired" else snap["table_measured"]
    return world_joint_centres(np.array(snap[f"{key}_angles"]), table, P)[-1]


def test_feed_steer_and_retract_to_the_start(server, op):
    with server.client() as c:
        wait_running(c, op)
        start = _move(c, op, 0.05, timeout=10.0)
        start_tip = _tip(start)
        # straight in: a pure table feed
        st = _drive(c, op, 1.0, feed=0.02)
        assert st["active"] and st["stopped_by"] is None
        snap = _snap(c)
        assert snap["table_desired"] > 0.05 + 0.012
        assert np.abs(np.array(snap["desired_angles"])).max() < 1e-9
        # steering: the arm bends left and up as it feeds; every joint centre on the recorded path
        st = _drive(c, op, 2.5, feed=0.02, yaw_rate=0.06, pitch_rate=0.03)
        assert st["deviation_measured"] < 0.001 and st["deviation_true"] < 0.001, st   # the live view
        snap = _snap(c)
        bent = np.array(snap["desired_angles"])
        assert np.abs(bent).max() > np.radians(1.0) and snap["state"] == "running", snap["trips"]
        # let go: the deadman brings the robot to rest on the path by itself
        let_go = time.monotonic()
        rest = _at_rest(c)
        assert time.monotonic() - let_go < 1.5
        status = c.get("/api/console/follow").json()
        assert not status["active"] and "deadman" in status["last_end"]["reason"]
        tip = _tip(rest)
        assert tip[1] > 0.001 and tip[2] > 0.0005               # it went left (+y) and up (+z)
        # the measured body is on the commanded path (the dual loop holds it there)
        measured = world_joint_centres(np.array(rest["measured_angles"]), rest["table_measured"], P)
        desired = world_joint_centres(np.array(rest["desired_angles"]), rest["table_desired"], P)
        assert np.linalg.norm(measured - desired, axis=1).max() < 0.001
        # retract: back along the same path, and it stops at the start by itself
        st = _drive(c, op, 5.0, feed=-0.02)
        assert "start of the path" in (st["stopped_by"] or ""), st
        back = _at_rest(c)
        assert abs(back["table_desired"] - 0.05) < 1e-9
        assert np.linalg.norm(_tip(back) - start_tip) < 0.5e-3
        assert np.abs(np.array(back["desired_angles"])).max() < 1e-9
        assert back["state"] == "running" and not back["trips"]
        c.delete("/api/console/follow", headers=op)


def test_retract_job_runs_back_along_the_last_follow_path(server, op):
    with server.client() as c:
        wait_running(c, op)
        start = _move(c, op, 0.1)
        _drive(c, op, 2.0, feed=0.02, yaw_rate=-0.08)
        c.delete("/api/console/follow", headers=op)
        bent = _at_rest(c)
        assert np.abs(np.array(bent["desired_angles"])).max() > np.radians(1.0)
        job = wait_job(c, c.post("/api/jobs/retract", headers=op, json={}).json()["id"], timeout=60)
        assert job["state"] == "succeeded", job
        assert job["result"]["route"] == "teleoperation path"
        back = _at_rest(c)
        assert np.linalg.norm(_tip(back) - _tip(start)) < 0.5e-3
        # nothing left to retract along: the job says so
        job = wait_job(c, c.post("/api/jobs/retract", headers=op, json={}).json()["id"], timeout=30)
        assert job["state"] == "failed" and "nothing to retract" in job["error"], job


def test_retract_job_runs_back_along_the_last_tip_path(server, op):
    with server.client() as c:
        wait_running(c, op)
        start = _move(c, op, 0.1)
        tip = _tip(start)
        body = {"action": "execute", "waypoints": [[tip[0] + 0.03, 0.01, 0.0], [tip[0] + 0.06, 0.025, 0.005]]}
        job = wait_job(c, c.post("/api/jobs/tip-path", headers=op, json=body).json()["id"], timeout=120)
        assert job["state"] == "succeeded", job
        there = _at_rest(c)
        assert np.linalg.norm(_tip(there) - tip) > 0.05
        job = wait_job(c, c.post("/api/jobs/retract", headers=op, json={}).json()["id"], timeout=120)
        assert job["state"] == "succeeded" and job["result"]["route"] == "tip path", job
        back = _at_rest(c)
        assert np.linalg.norm(_tip(back) - tip) < 1e-6 and abs(back["table_desired"] - 0.1) < 1e-9


def test_the_feed_stops_at_a_joint_limit_naming_it(server, op):
    """From a sharply bent tip (beta_6 0.5 rad) the bend travels down the chain as it feeds in:
    beta_5 reaches its limit after ~30 mm, and the feed stops short of it, naming the joint."""
    with server.client() as c:
        wait_running(c, op)
        bent = [[0.0, 0.0]] * 4 + [[0.0, 0.4], [0.0, 0.5]]
        _move(c, op, 0.1, bent)
        st = _drive(c, op, 3.0, feed=0.02)
        assert st["stopped_by"] and "beta_5" in st["stopped_by"] and "limits" in st["stopped_by"], st
        stopped = _at_rest(c)
        assert stopped["state"] == "running" and not stopped["trips"]
        assert 0.55 < np.abs(np.array(stopped["desired_angles"])).max() <= 0.6
        assert 0.1 + 0.02 < stopped["table_desired"] < 0.1 + 0.04
        st = _drive(c, op, 0.5, feed=-0.02)                   # retracting is always allowed
        assert st["stopped_by"] is None, st
        c.delete("/api/console/follow", headers=op)
        _at_rest(c)


def _clearance(snap, obstacles) -> float:
    """Least clearance (m) of the measured link tubes from the obstacles (spheres)."""
    from model.obstacles import Sphere, backbone_clearance

    centres = world_joint_centres(np.array(snap["measured_angles"]), snap["table_measured"], P)
    base = np.array([snap["table_measured"], 0.0, 0.0])
    return min(float(backbone_clearance(Sphere(o["center"], o["radius"]), centres, base, P.disc_radius).min())
               for o in obstacles)


def test_the_straight_course_is_entered_without_touching_and_an_obstacle_stops_the_feed(server, op):
    with server.client() as c:
        wait_running(c, op)
        _move(c, op, 0.05)
        courses = {k["name"]: k for k in c.get("/api/console/courses").json()}
        assert courses["rings-straight"]["obstacles"] == 36
        r = c.put("/api/console/course", headers=op, json={"name": "rings-straight"})
        assert r.status_code == 200, r.text
        obstacles = r.json()["obstacles"]
        assert len(obstacles) == 36
        least, end = np.inf, time.monotonic() + 11.0        # 220 mm: the tip through all three rings
        while time.monotonic() < end:
            st = c.post("/api/console/follow", headers=op, json={"feed": 0.02}).json()
            assert st["stopped_by"] is None, st
            assert st["clearance"] > 0.015, st
            least = min(least, _clearance(_snap(c), obstacles))
            time.sleep(SEND)
        c.delete("/api/console/follow", headers=op)
        through = _at_rest(c)
        assert _tip(through)[0] > 0.95 and through["state"] == "running" and not through["trips"]
        assert least > 0.015                                # the rings' 19 mm, less the sag
        # a sphere on the axis ahead: the feed slows and stops short of it, naming it
        tip = _tip(through)
        block = {"center": [tip[0] + 0.05, 0.0, 0.0], "radius": 0.01, "name": "blocker"}   # 15 mm clear
        assert c.put("/api/console/obstacles", headers=op, json={"obstacles": [block]}).status_code == 200
        st = _drive(c, op, 2.5, feed=0.02)
        assert st["stopped_by"] and "blocker" in st["stopped_by"], st
        stopped = _at_rest(c)
        assert 0.0 < _clearance(stopped, [block]) < 0.006
        # retracting is always allowed
        st = _drive(c, op, 0.5, feed=-0.02)
        assert st["stopped_by"] is None
        c.delete("/api/console/follow", headers=op)
        assert c.put("/api/console/obstacles", headers=op, json={"obstacles": []}).status_code == 200
        bad = c.put("/api/console/course", headers=op, json={"name": "nope"})
        assert bad.status_code == 422 and "no course" in bad.text


def test_the_bent_course_is_steered_through_and_left_by_retracting(server, op):
    """Steered by pursuit of the gates from the status alone (as a script would), the tip goes
    through the four rings of a left-hand arc, the body following; retracting brings the arm back
    out along the same path to its start. No contact, no slack trip, the true body on the path."""
    with server.client() as c:
        wait_running(c, op)
        start = _move(c, op, 0.05)
        course = {k["name"]: k for k in c.get("/api/console/courses").json()}["rings-bent"]
        gates = np.array(course["gates"])
        assert gates.shape == (4, 3)
        obstacles = c.put("/api/console/course", headers=op, json={"name": "rings-bent"}).json()["obstacles"]
        assert len(obstacles) == course["obstacles"] == 48
        yaw = pitch = 0.0
        least, worst_true, fed_through = np.inf, 0.0, False
        end = time.monotonic() + 20.0
        while time.monotonic() < end and not fed_through:
            r = c.post("/api/console/follow", headers=op, json={"feed": 0.02, "yaw_rate": yaw, "pitch_rate": pitch})
            assert r.status_code == 200, r.text
            st = r.json()
            assert st["stopped_by"] is None, st
            tip, frame = np.array(st["tip"]), np.array(st["heading"]).T
            yaw, pitch = pursuit_rates(tip, frame, gates, 0.02)
            least = min(least, _clearance(_snap(c), obstacles))
            worst_true = max(worst_true, st["deviation_true"])
            fed_through = (tip - gates[-1]) @ frame[:, 0] > 0.03
            time.sleep(SEND)
        assert fed_through, f"the tip did not get past the last ring in 20 s: {st}"
        assert 0 < st["plan_time"]["median"] <= st["plan_time"]["max"] and st["plan_time"]["period"] == 0.04
        assert abs(np.array(st["curvature"])).max() < 1.0 / st["min_bend_radius"] + 1e-9
        c.delete("/api/console/follow", headers=op)
        through = _at_rest(c)
        assert through["state"] == "running" and not through["trips"]
        bent = np.abs(np.array(through["desired_angles"]))
        assert bent[:, 0].max() > 0.05 and bent[:, 1].max() > 0.01          # turned left and up, radians
        assert least > 0.005, least
        assert worst_true < 1e-3, worst_true
        # out again along the same path, down to the start
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            st = c.post("/api/console/follow", headers=op, json={"feed": -0.02}).json()
            least = min(least, _clearance(_snap(c), obstacles))
            if st["stopped_by"] and "start" in st["stopped_by"] and _snap(c)["reference_done"]:
                break
            time.sleep(SEND)
        assert st["stopped_by"] and "start" in st["stopped_by"], st
        c.delete("/api/console/follow", headers=op)
        back = _at_rest(c)
        assert back["state"] == "running" and not back["trips"] and least > 0.005
        assert abs(back["table_desired"] - start["table_desired"]) < 1e-6
        assert np.linalg.norm(_tip(back) - _tip(start)) < 1e-6
        assert np.linalg.norm(_tip(back, "measured") - _tip(start, "measured")) < 5e-4
        assert c.put("/api/console/obstacles", headers=op, json={"obstacles": []}).status_code == 200


def test_the_feed_stops_at_the_end_of_the_table_s_travel(server, op):
    with server.client() as c:
        wait_running(c, op)
        hi = P.table_travel[1]
        _move(c, op, hi - 0.01, timeout=40.0)               # (0.5 m at the table's top speed: ~20 s)
        st = _drive(c, op, 1.5, feed=0.02)
        assert st["stopped_by"] and "travel" in st["stopped_by"], st
        snap = _at_rest(c)
        assert hi - 0.002 <= snap["table_desired"] <= hi and snap["state"] == "running"
        c.delete("/api/console/follow", headers=op)


@pytest.mark.parametrize("body, field", [({"feed": 0.5}, "feed"), ({"feed": 0.01, "yaw_rate": 3.0}, "yaw_rate"),
                                         ({"feed": "0.01"}, "feed"), ({}, "feed")])
def test_bad_commands_are_refused_naming_the_field(server, op, body, field):
    with server.client() as c:
        r = c.post("/api/console/follow", headers=op, json=body)
    assert r.status_code == 422 and field in r.text, r.text
