"""The service through a real server: scripted jobs, validation, access control, e-stop."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from serverproc import processes, snapshot, wait_job, wait_running


def test_scripted_move_to_arrives(server, op):
    with server.client() as c:
        wait_running(c, op)
        target = np.full((6, 2), 0.06)
        target[:, 1] = -0.04
        r = c.post("/api/jobs/move-to", headers=op, json={"angles": target.tolist(), "settle_s": 0.5})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["state"] == "queued" and job["kind"] == "move_to"
        done = wait_job(c, job["id"], timeout=30)
        assert done["state"] == "succeeded", done
        assert done["progress"] == 1.0
        assert done["recording"] and done["recording"].startswith(f"job-{job['id']}")
        snap = snapshot(c)
        assert snap["state"] == "running" and snap["reference_done"]
        np.testing.assert_allclose(snap["desired_angles"], target, atol=1e-9)
        assert np.abs(np.array(snap["measured_angles"]) - target).max() < np.radians(0.5)
        assert done["result"]["max_angle_error"] < np.radians(0.5)
        # the job is listed, newest first
        listed = c.get("/api/jobs", params={"kind": "move_to"}).json()["jobs"]
        assert listed[0]["id"] == job["id"]


def test_a_move_answers_with_its_reference_and_a_script_waits_on_it(server, op):
    """A move's and a hold's answer carry the reference they started, and the snapshots show it:
    a script waits for that id with reference_done, not for reference_done alone (a snapshot read
    just after the command may be from before it, the robot at rest where it was)."""
    with server.client() as c:
        wait_running(c, op)
        before = snapshot(c)["reference_id"]
        target = np.full((6, 2), 0.03)
        r = c.post("/api/commands/joint-target", headers=op, json={"angles": target.tolist()})
        assert r.status_code == 200, r.text
        move = r.json()["reference_id"]
        assert move > before
        r = c.post("/api/commands/hold", headers=op)
        assert r.status_code == 200, r.text
        held = r.json()["reference_id"]
        assert held > move
        deadline = time.monotonic() + 10
        while not ((snap := snapshot(c))["reference_id"] >= held and snap["reference_done"]):
            assert time.monotonic() < deadline, snap["reference_id"]
            time.sleep(0.05)
        assert snap["reference_id"] == held


def test_invalid_target_is_a_422_naming_the_joint_and_nothing_moves(server, op):
    with server.client() as c:
        before = snapshot(c)
        bad = np.zeros((6, 2))
        bad[2, 0] = 0.9                                  # alpha_3 beyond its 0.6 rad limit
        n_jobs = len(c.get("/api/jobs").json()["jobs"])
        for path in ("/api/jobs/move-to", "/api/commands/joint-target"):
            r = c.post(path, headers=op, json={"angles": bad.tolist()})
            assert r.status_code == 422, r.text
            msg = r.json()["detail"][0]["msg"]
            assert "alpha_3" in msg and "limits [-0.6, 0.6] rad" in msg
        r = c.post("/api/commands/joint-target", headers=op, json={"angles": [[0.0, 0.0]] * 5})
        assert r.status_code == 422 and "angles" in str(r.json()["detail"][0]["loc"])
        r = c.post("/api/commands/joint-target", headers=op, json={"angles": np.zeros((6, 2)).tolist(), "table": 5.0})
        assert r.status_code == 422 and "table travel" in r.json()["detail"][0]["msg"]
        assert len(c.get("/api/jobs").json()["jobs"]) == n_jobs
        time.sleep(0.2)
        after = snapshot(c)
        np.testing.assert_array_equal(after["desired_angles"], before["desired_angles"])
        assert after["reference_done"]


def test_commands_need_the_token_and_the_lease(server):
    with server.client() as c:
        body = {"angles": np.zeros((6, 2)).tolist()}
        assert c.get("/api/state").status_code == 200            # reading is open
        assert c.get("/api/jobs").status_code == 200
        r = c.post("/api/commands/joint-target", json=body)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        r = c.post("/api/commands/joint-target", json=body, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401
        assert c.post("/api/commands/estop").status_code == 401
        assert c.post("/api/auth/lease", json={"operator": "eve"}).status_code == 401
        # with the token, a lease is needed
        ana = server.operator("ana")
        r = c.post("/api/jobs/move-to", json=body, headers=server.auth())
        assert r.status_code == 403 and "ana" in r.json()["detail"]
        # another operator sees who holds it and must take it over explicitly
        r = c.post("/api/auth/lease", json={"operator": "ben"}, headers=server.auth())
        assert r.status_code == 409 and "'ana'" in r.json()["detail"]
        assert c.get("/api/auth/lease").json()["holder"]["operator"] == "ana"
        assert c.get("/api/state").json()["lease"]["operator"] == "ana"
        ben = server.operator("ben", takeover=True)
        assert c.get("/api/auth/lease").json()["holder"]["operator"] == "ben"
        r = c.post("/api/commands/hold", headers=ana)
        assert r.status_code == 403 and "'ben'" in r.json()["detail"]
        assert c.post("/api/commands/hold", headers=ben).status_code == 200
        who = c.get("/api/auth/whoami", headers=ben).json()
        assert who["authenticated"] and who["holds_lease"]
        assert c.delete("/api/auth/lease", headers=ben).json()["held"] is False


def test_gains_read_write_validated(server, op):
    with server.client() as c:
        g = c.get("/api/gains").json()
        assert set(g["presets"]) >= {"paper", "tuned"}
        r = c.put("/api/gains", headers=op, json={"gains": {"k_pp": 0.05}})
        assert r.status_code == 200 and r.json()["gains"]["k_pp"] == 0.05
        r = c.put("/api/gains", headers=op, json={"gains": {"k_pa": [1.0] * 3}})
        assert r.status_code == 422 and "k_pa" in str(r.json()["detail"])
        r = c.put("/api/gains", headers=op, json={"preset": "nope"})
        assert r.status_code == 422 and "unknown gain preset" in str(r.json()["detail"])
        assert c.put("/api/gains", headers=op, json={"preset": "tuned"}).status_code == 200
        assert c.get("/api/gains").json()["gains"]["k_pp"] == g["presets"]["tuned"]["k_pp"]


def _wait_tick(c, after: int) -> dict:
    while True:
        snap = snapshot(c)
        if snap["tick"] >= after:
            return snap
        time.sleep(0.001)


def test_estop_stops_motion_within_a_period_and_stays_latched(server, op):
    with server.client() as c:
        wait_running(c, op)
        far = np.full((6, 2), -0.2)                      # a move of about 1 s
        r = c.post("/api/jobs/move-to", headers=op, json={"angles": far.tolist()})
        assert r.status_code == 202
        job_id = r.json()["id"]
        deadline = time.monotonic() + 10
        while c.get(f"/api/jobs/{job_id}").json()["state"] != "running":
            assert time.monotonic() < deadline
            time.sleep(0.02)
        time.sleep(0.3)
        a = snapshot(c)
        time.sleep(0.1)
        b = snapshot(c)
        assert np.abs(np.subtract(b["motor_positions"], a["motor_positions"])).max() > 1e-6, "not moving"
        r = c.post("/api/commands/estop", headers=server.auth(), json={"reason": "test"})  # token, no lease needed
        assert r.status_code == 200
        t0 = r.json()["tick"]
        first = _wait_tick(c, t0 + 2)                    # two loop periods after the e-stop returned
        assert first["state"] == "estop"
        time.sleep(0.3)
        later = snapshot(c)
        assert later["tick"] > first["tick"] + 50
        np.testing.assert_array_equal(later["motor_positions"], first["motor_positions"])
        assert later["state"] == "estop" and any(t["code"] == "estop" for t in later["trips"])
        job = wait_job(c, job_id, timeout=5)
        assert job["state"] == "failed" and "e-stop" in job["error"]
        # commands are refused until reset
        r = c.post("/api/commands/joint-target", headers=op, json={"angles": np.zeros((6, 2)).tolist()})
        assert r.status_code == 409 and "estop" in r.json()["detail"]
        assert c.post("/api/jobs/move-to", headers=op, json={"angles": np.zeros((6, 2)).tolist()}).status_code == 409
        time.sleep(0.2)
        assert snapshot(c)["state"] == "estop"
        assert c.post("/api/commands/reset", headers=op).status_code == 200
        snap = wait_running(c, op)
        assert snap["trips"] == []
        # and it moves again
        r = c.post("/api/jobs/move-to", headers=op, json={"angles": np.zeros((6, 2)).tolist()})
        assert wait_job(c, r.json()["id"], timeout=30)["state"] == "succeeded"


def test_queued_jobs_run_in_order_and_cancel(server, op):
    with server.client() as c:
        wait_running(c, op)
        a = c.post("/api/jobs/move-to", headers=op, json={"angles_deg": [[8.0, 0.0]] * 6}).json()
        b = c.post("/api/jobs/move-to", headers=op, json={"angles_deg": [[0.0, 0.0]] * 6}).json()
        assert c.get(f"/api/jobs/{b['id']}").json()["state"] == "queued"
        cancelled = c.post(f"/api/jobs/{b['id']}/cancel", headers=op).json()
        assert cancelled["state"] == "cancelled"
        done = wait_job(c, a["id"])
        assert done["state"] == "succeeded", done
        assert c.get(f"/api/jobs/{b['id']}").json()["state"] == "cancelled"
        # a running job cancelled: the robot holds where the reference is
        d = c.post("/api/jobs/move-to", headers=op, json={"angles_deg": [[-8.0, 4.0]] * 6}).json()
        while c.get(f"/api/jobs/{d['id']}").json()["state"] != "running":
            time.sleep(0.02)
        time.sleep(0.3)
        c.post(f"/api/jobs/{d['id']}/cancel", headers=op)
        assert wait_job(c, d["id"], timeout=5)["state"] == "cancelled"
        time.sleep(0.2)
        snap = snapshot(c)
        assert snap["reference_done"]
        assert np.abs(np.array(snap["desired_angles"]) - np.radians([[-8.0, 4.0]] * 6)).max() > 0.01
        assert c.get("/api/jobs/000000000000").status_code == 404
        assert c.get("/api/jobs/not-an-id").status_code == 422


def test_tip_path_plan_is_a_job_that_does_not_move(server, op):
    with server.client() as c:
        wait_running(c, op)
        r = c.post("/api/jobs/move-to", headers=op, json={"angles": np.zeros((6, 2)).tolist(), "settle_s": 0.2})
        assert wait_job(c, r.json()["id"])["state"] == "succeeded"
        before = snapshot(c)
        tip = sum(c.get("/api/robot").json()["link_lengths"]) + before["table_desired"]
        body = {"action": "preview", "waypoints": [[tip + 0.01, 0.0, 0.0], [tip + 0.02, 0.0, 0.0]],
                "preview_samples": 20}
        r = c.post("/api/jobs/tip-path", headers=op, json=body)
        assert r.status_code == 202
        job = wait_job(c, r.json()["id"], timeout=120)
        assert job["state"] == "succeeded", job
        res = job["result"]
        assert res["duration"] > 0 and "report" in res and len(res["preview"]["times"]) <= 20
        assert res["report"]["feasible"], res["report"]["summary"]
        after = snapshot(c)
        np.testing.assert_array_equal(after["desired_angles"], before["desired_angles"])
        # execute it: the table feeds the straight arm along X
        r = c.post("/api/jobs/tip-path", headers=op, json={**body, "action": "execute"})
        job = wait_job(c, r.json()["id"], timeout=120)
        assert job["state"] == "succeeded", job
        snap = snapshot(c)
        assert snap["table_desired"] == pytest.approx(res["end_table"], abs=1e-9), (job, res)


def test_experiment_job_runs_in_a_subprocess_and_cancels(server, op):
    with server.client() as c:
        r = c.post("/api/jobs/experiment", headers=op, json={"protocol": "single-joint", "mode": "open"})
        assert r.status_code == 202
        job_id = r.json()["id"]
        deadline = time.monotonic() + 60
        while True:
            job = c.get(f"/api/jobs/{job_id}").json()
            if job["state"] == "running" and job["message"]:
                break
            assert job["state"] in ("queued", "running"), job
            assert time.monotonic() < deadline, job
            time.sleep(0.2)
        assert "single-joint" in job["message"]
        assert snapshot(c)["state"] == "running"          # the live robot is not involved
        # the computing process yields the CPUs to the web side (nice job_nice); the web side is at
        # web_nice where permitted, or says why not
        (pid,) = [p for p, (ppid, _, cmd) in processes().items() if ppid == server.proc.pid and b"experiment" in cmd]
        assert os.getpriority(os.PRIO_PROCESS, pid) == 10
        web = c.get("/api/health").json()["web_priority"]
        assert web == ({"nice": -5, "refused": None} if os.geteuid() == 0 else
                       {"nice": 0, "refused": web["refused"]}), web
        assert os.getpriority(os.PRIO_PROCESS, server.proc.pid) == web["nice"]
        c.post(f"/api/jobs/{job_id}/cancel", headers=op)
        assert wait_job(c, job_id, timeout=15)["state"] == "cancelled"
        r = c.post("/api/jobs/experiment", headers=op, json={"protocol": "table-9"})
        assert r.status_code == 422
