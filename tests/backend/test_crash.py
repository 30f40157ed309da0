"""A server killed with SIGKILL mid-recording leaves a readable MCAP file; restarted, it still
lists its jobs (the interrupted one failed) and repairs the recording.

Runs its own servers (before the shared one starts: two real-time servers on two cores would
compete for the CPU).
"""

from __future__ import annotations

import io
import json
import socket
import time

import httpx
from websockets.sync.client import connect

from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from serverproc import ServerProcess, free_port


def test_sigkill_during_a_recording_leaves_a_readable_file_and_restart_lists_jobs(tmp_path):
    data_dir = tmp_path / "var"
    srv = ServerProcess(data_dir)
    try:
        op = srv.operator()
        with srv.client() as c:
            # a job that holds the pose for 10 s: recorded all along, whatever the control does
            here = c.get("/api/state").json()["snapshot"]["desired_angles"]
            r = c.post("/api/jobs/move-to", headers=op, json={"angles": here, "settle_s": 10.0})
            job_id = r.json()["id"]
            time.sleep(2.0)                                   # well into the job
            job = c.get(f"/api/jobs/{job_id}").json()
            assert job["state"] == "running" and job["recording"], (job["error"], c.get("/api/state").json()["snapshot"]["trips"])
    finally:
        srv.kill()                                            # SIGKILL: no shutdown at all
    path = data_dir / "recordings" / job["recording"]
    topics = []
    with open(path, "rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                topics.append(channel.topic)
                json.loads(message.data)
        except EndOfFile:
            pass                                              # the summary is missing: expected
    n = topics.count("/csr/snapshot")
    assert n >= 100, n                                        # 100 Hz for ~2 s, minus at most ~0.5 s
    # a restarted server (this time with the 3D scene and Foxglove) lists the job as failed, and
    # has repaired the recording
    viser_port, foxglove_port = free_port(), free_port()
    srv = ServerProcess(data_dir, "--viser-port", str(viser_port), "--foxglove-port", str(foxglove_port))
    try:
        with srv.client() as c:
            job = c.get(f"/api/jobs/{job_id}").json()
            assert job["state"] == "failed" and "server restarted" in job["error"]
            rec = {r["name"]: r for r in c.get("/api/recordings").json()["recordings"]}[job["recording"]]
            assert rec["complete"]
            reader = make_reader(io.BytesIO(c.get(f"/api/recordings/{job['recording']}").content))
            assert sum(1 for _ in reader.iter_messages(topics=["/csr/snapshot"])) == n
            health = c.get("/api/health").json()
            assert health["viser_port"] == viser_port and health["foxglove_port"] == foxglove_port
            assert httpx.get(f"http://127.0.0.1:{viser_port}/", timeout=5).status_code == 200
            assert c.get("/").status_code == 200                           # the console page
        _check_foxglove(foxglove_port)
    finally:
        code = srv.stop()
    assert code in (0, -15) and "stopped cleanly" in srv.log(), srv.log()
    for port in (srv.port, viser_port, foxglove_port):                  # nothing listens any more
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)     # TIME_WAIT is fine; LISTEN is not
            s.bind(("127.0.0.1", port))


def _check_foxglove(port: int) -> None:
    """A Foxglove client sees the recording channels advertised, with their JSON schemas."""
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:
        topics = {}
        deadline = time.monotonic() + 5
        while "/csr/snapshot" not in topics and time.monotonic() < deadline:
            message = ws.recv(timeout=5)
            if isinstance(message, str):
                data = json.loads(message)
                if data.get("op") == "advertise":
                    topics.update({ch["topic"]: ch for ch in data["channels"]})
        assert topics["/csr/snapshot"]["schemaName"] == "csr.Snapshot"
        assert topics["/csr/snapshot"]["encoding"] == "json"
