"""A server killed with SIGKILL mid-recording leaves a complete MCAP file (summary, statistics,
metadata and every message but the last half second), which mcap's seeking reader reads as it is;
restarted, the server still lists its jobs (the interrupted one failed) and leaves the file alone.

Runs its own servers (before the shared one starts: two real-time servers on two cores would
compete for the CPU).
"""

from __future__ import annotations

import io
import json
import socket
import stat
import time
from collections import Counter

import httpx
from websockets.sync.client import connect

from mcap.reader import SeekingReader, make_reader

from model.params import RobotParams
from serverproc import ServerProcess, free_port, wait_running


def test_sigkill_during_a_recording_leaves_a_readable_file_and_restart_lists_jobs(tmp_path):
    data_dir = tmp_path / "var"
    srv = ServerProcess(data_dir)
    try:
        op = srv.operator()
        with srv.client() as c:
            # a job that holds the pose for 10 s: recorded all along, whatever the control does
            here = wait_running(c, op)["desired_angles"]
            r = c.post("/api/jobs/move-to", headers=op, json={"angles": here, "settle_s": 10.0})
            assert r.status_code == 202, r.text
            job_id = r.json()["id"]
            time.sleep(3.0)                                   # well into the job
            job = c.get(f"/api/jobs/{job_id}").json()
            assert job["state"] == "running" and job["recording"], (job["error"], c.get("/api/state").json()["snapshot"]["trips"])
            killed_at = time.time()
    finally:
        srv.kill()                                            # SIGKILL: no shutdown at all
    path = data_dir / "recordings" / job["recording"]
    # the file as the kill left it (no restart, no repair) reads with mcap's seeking reader
    # (summary, then chunks by their indexes), as a user copying it off the controller would read it
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        summary = reader.get_summary()
        messages = [(channel.topic, message) for _, channel, message in reader.iter_messages()]
        metadata = {md.name: md.metadata for md in reader.iter_metadata()}
    snapshots = [json.loads(m.data) for topic, m in messages if topic == "/csr/snapshot"]
    events = [json.loads(m.data)["kind"] for topic, m in messages if topic == "/csr/events"]
    n = len(snapshots)
    duration = killed_at - job["started"]                     # recorded from the job's start to the kill
    assert n >= (duration - 0.6) * 100, (n, duration)         # 100 Hz, minus at most the last ~0.5 s
    assert events[0] == "job.start" and "job.end" not in events
    assert metadata["csr"]["job"] == job_id and metadata["csr"]["kind"] == job["kind"]
    stats = summary.statistics                                # the summary agrees with what was read
    topics = {ch.id: ch.topic for ch in summary.channels.values()}
    assert stats.message_count == len(messages)
    assert {topics[cid]: k for cid, k in stats.channel_message_counts.items()} == dict(Counter(t for t, _ in messages))
    log_times = [m.log_time for _, m in messages]
    assert (stats.message_start_time, stats.message_end_time) == (min(log_times), max(log_times))
    assert stats.chunk_count == len(summary.chunk_indexes) >= 2 * duration - 2
    assert stats.metadata_count == len(metadata) == 2                       # csr, and the robot model
    assert metadata["robot_model"]["model"] == "nominal"
    assert RobotParams.model_validate_json(metadata["robot_model"]["params"]) == RobotParams()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600         # the owner's only
    as_killed = path.read_bytes()
    # a restarted server (this time with the 3D scene and Foxglove) lists the job as failed, and
    # leaves the recording as it was: complete
    viser_port, foxglove_port = free_port(), free_port()
    srv = ServerProcess(data_dir, "--viser-port", str(viser_port), "--foxglove-port", str(foxglove_port))
    try:
        with srv.client() as c:
            job = c.get(f"/api/jobs/{job_id}").json()
            assert job["state"] == "failed" and "server restarted" in job["error"]
            rec = {r["name"]: r for r in c.get("/api/recordings").json()["recordings"]}[job["recording"]]
            assert rec["complete"]
            downloaded = c.get(f"/api/recordings/{job['recording']}").content
            assert downloaded == as_killed == path.read_bytes()          # no repair was needed
            reader = make_reader(io.BytesIO(downloaded))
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
