"""The calibration job on the live (simulated) robot over the REST API of a real ``csr serve``:
it is refused unless the robot runs tensioned in dual loop, it holds its poses, identifies the
robot and writes a model that loads; its recording gives the same poses offline (``csr
calibrate --from-recording``); a cancelled calibration leaves the robot holding with its
recording closed."""

from __future__ import annotations

import re
import time

import numpy as np

from backend.cli import main
from backend.experiments.calibration import excitation_poses, read_recordings
from backend.recording.integrity import is_complete
from model.params import RobotParams
from serverproc import snapshot, wait_job, wait_running

#: a short calibration: 10 poses within +-10 deg, 0.5 s settled and 0.3 s averaged each
SHORT = {"poses": 10, "amplitude_deg": 10.0, "seed": 3, "settle_s": 0.5, "average_s": 0.3, "per_hole": False}


def dual_loop_at_rest(c, op) -> dict:
    """The robot running in dual loop (the test servers start in open loop), tensioned, at rest."""
    wait_running(c, op)
    assert c.post("/api/commands/mode", headers=op, json={"mode": "dual"}).status_code == 200
    deadline = time.monotonic() + 10.0
    while True:
        snap = snapshot(c)
        if snap["mode"] == "dual" and not snap["tensioning"] and snap["reference_done"]:
            return snap
        assert time.monotonic() < deadline, f"the robot did not settle in dual loop: {snap['mode']}"
        time.sleep(0.05)


def test_it_is_refused_unless_the_robot_runs_tensioned_in_dual_loop(server, op):
    with server.client() as c:
        wait_running(c, op)
        jobs_before = len(c.get("/api/jobs").json()["jobs"])
        assert c.post("/api/commands/mode", headers=op, json={"mode": "single"}).status_code == 200
        r = c.post("/api/jobs/calibrate", headers=op, json=SHORT)
        assert r.status_code == 409 and "single mode" in r.json()["detail"] and "dual" in r.json()["detail"]
        assert c.post("/api/commands/mode", headers=op, json={"mode": "dual"}).status_code == 200
        assert c.post("/api/commands/estop", headers=server.auth(), json={"reason": "test"}).status_code == 200
        r = c.post("/api/jobs/calibrate", headers=op, json=SHORT)
        assert r.status_code == 409 and "estop" in r.json()["detail"]
        assert c.post("/api/commands/reset", headers=op).status_code == 200
        deadline = time.monotonic() + 5.0
        while not snapshot(c)["tensioning"] and time.monotonic() < deadline:
            time.sleep(0.01)
        r = c.post("/api/jobs/calibrate", headers=op, json=SHORT)
        assert r.status_code == 409 and "tensioned up" in r.json()["detail"]
        bad = c.post("/api/jobs/calibrate", headers=op, json={**SHORT, "poses": 3})
        assert bad.status_code == 422 and "poses" in str(bad.json()["detail"])
        assert c.post("/api/jobs/calibrate", json=SHORT).status_code == 401           # no token, no lease
        assert len(c.get("/api/jobs").json()["jobs"]) == jobs_before                 # nothing was queued
        wait_running(c, op)


def test_a_calibration_of_the_live_robot_writes_a_model_its_recording_reproduces(server, op, tmp_path, capsys):
    with server.client() as c:
        start = dual_loop_at_rest(c, op)
        job = c.post("/api/jobs/calibrate", headers=op, json=SHORT)
        assert job.status_code == 202, job.text
        done = wait_job(c, job.json()["id"], timeout=120)
        assert done["state"] == "succeeded", done
        r = done["result"]
        end = snapshot(c)
    # the robot is back where it started, holding, and was never stopped
    assert end["state"] == "running" and end["reference_done"]
    np.testing.assert_allclose(end["desired_angles"], start["desired_angles"], atol=1e-9)
    # the model file loads, says where it came from and fits its data better than the nominal model
    calibrated = RobotParams.from_toml(r["robot_params_file"])
    record = calibrated.calibration_record
    assert calibrated.describe() == "as built (disc geometry, cables, sensors)"
    assert record.poses == 10 and done["id"] in record.source and done["recording"] in record.source
    assert record.residual_rms < 0.5 * record.residual_rms_nominal and len(record.cable_residual_rms) == 18
    assert r["residual_rms"] == record.residual_rms and "residual RMS" in r["report"]
    # its recording is closed and holds the same ten poses: the offline calibration finds them
    path = server.data_dir / "recordings" / done["recording"]
    assert is_complete(path)
    data = read_recordings([path], settle_s=SHORT["settle_s"], average_s=SHORT["average_s"])
    poses = excitation_poses(RobotParams(), SHORT["poses"], np.radians(SHORT["amplitude_deg"]), SHORT["seed"])
    np.testing.assert_allclose(data.angles[:10], poses, atol=np.radians(0.2))       # each held in dual loop
    # and, while the fit ran, the start pose it returned to (a hold like any other)
    assert len(data.motors) == 10 or (len(data.motors) == 11 and np.allclose(
        data.angles[10], start["desired_angles"], atol=np.radians(0.2)))
    out = tmp_path / "offline.toml"
    holds = ["--settle-s", str(SHORT["settle_s"]), "--average-s", str(SHORT["average_s"])]
    assert main(["calibrate", "--from-recording", str(path), "--output", str(out), "--no-per-hole", *holds]) == 0
    offline = RobotParams.from_toml(out).calibration_record
    assert offline.poses == len(data.motors) and done["recording"] in offline.source
    assert offline.residual_rms < 0.5 * offline.residual_rms_nominal
    # the same data, sampled at the recording's 100 Hz instead of the job's own samples: the same fit
    assert abs(offline.residual_rms_nominal - record.residual_rms_nominal) < 0.05 * record.residual_rms_nominal
    # with the default holds (2 s) this job's 0.8 s holds are too short (only the start pose held
    # while the fit ran can count): said plainly, nothing written
    capsys.readouterr()
    assert main(["calibrate", "--from-recording", str(path), "--output", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err
    assert re.search(r"[01] poses held in dual loop for 2 s found in the recording; at least 8 are needed", err), err
    assert not (tmp_path / "none.toml").exists()


def test_a_cancelled_calibration_leaves_the_robot_holding_and_its_recording_closed(server, op):
    with server.client() as c:
        dual_loop_at_rest(c, op)
        job = c.post("/api/jobs/calibrate", headers=op, json={**SHORT, "poses": 30}).json()
        deadline = time.monotonic() + 60
        while "pose 3 " not in (c.get(f"/api/jobs/{job['id']}").json()["message"] or ""):
            assert time.monotonic() < deadline, "the calibration did not reach its third pose"
            time.sleep(0.05)
        assert c.post(f"/api/jobs/{job['id']}/cancel", headers=op).status_code == 200
        done = wait_job(c, job["id"], timeout=20)
        assert done["state"] == "cancelled"
        time.sleep(0.5)
        first = snapshot(c)
        time.sleep(0.5)
        later = snapshot(c)
    assert later["state"] == "running" and later["reference_done"]
    assert first["desired_angles"] == later["desired_angles"]                  # holding: the reference stays
    assert is_complete(server.data_dir / "recordings" / done["recording"])
