"""Recordings: every job gets a Foxglove-readable MCAP file, listed and downloadable."""

from __future__ import annotations

import io
import json
import time

from mcap.reader import make_reader

from serverproc import wait_job, wait_running


def test_a_job_recording_is_listed_downloadable_and_readable(server, op):
    with server.client() as c:
        wait_running(c, op)
        r = c.post("/api/jobs/move-to", headers=op, json={"angles_deg": [[3.0, 3.0]] * 6, "settle_s": 0.2})
        job = wait_job(c, r.json()["id"])
        assert job["state"] == "succeeded"
        listed = {rec["name"]: rec for rec in c.get("/api/recordings").json()["recordings"]}
        rec = listed[job["recording"]]
        assert rec["complete"] and not rec["active"] and rec["size"] > 0
        data = c.get(f"/api/recordings/{job['recording']}").content
        assert len(data) == rec["size"]
        assert c.get("/api/recordings/nope.mcap").status_code == 404
        assert c.get("/api/recordings/..%2Fjobs.sqlite").status_code in (404, 422)
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    schemas = {s.name: s for s in summary.schemas.values()}
    assert schemas["csr.Snapshot"].encoding == "jsonschema"
    assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
        "/csr/snapshot": "json", "/csr/events": "json"}
    snaps = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=["/csr/snapshot"])]
    assert len(snaps) > 20
    assert snaps[-1]["state"] == "running" and len(snaps[-1]["desired_angles"]) == 6
    events = [json.loads(m.data)["kind"] for _, ch, m in reader.iter_messages(topics=["/csr/events"])]
    assert events[0] == "job.start" and events[-1] == "job.end"
    assert any(md.name == "csr" for md in reader.iter_metadata())


def test_motion_outside_jobs_is_recorded_too(server, op):
    with server.client() as c:
        wait_running(c, op)
        before = {r["name"] for r in c.get("/api/recordings").json()["recordings"]}
        assert c.post("/api/commands/joint-target", headers=op, json={"angles_deg": [[2.0, -2.0]] * 6}).status_code == 200
        deadline = time.monotonic() + 15
        while True:
            recs = {r["name"]: r for r in c.get("/api/recordings").json()["recordings"]}
            new = [r for n, r in recs.items() if n not in before and n.startswith("motion-")]
            if new and new[0]["complete"]:                     # ends motion_idle_s after the motion
                break
            assert time.monotonic() < deadline, recs
            time.sleep(0.2)
        data = c.get(f"/api/recordings/{new[0]['name']}").content
    reader = make_reader(io.BytesIO(data))
    snaps = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/csr/snapshot"])]
    assert not snaps[0]["reference_done"] and snaps[-1]["reference_done"]
