"""Recordings: every job gets a Foxglove-readable MCAP file, listed and downloadable; the file is a
complete MCAP file at every moment (what a killed server leaves), owner-readable only."""

from __future__ import annotations

import io
import json
import os
import random
import shutil
import stat
import time
from collections import Counter
from pathlib import Path

import jsonschema_rs
import pytest
from mcap.reader import SeekingReader, make_reader

import backend.recording as recording
from backend.recording import (EVENT_TOPIC, SNAPSHOT_TOPIC, CheckpointWriter, McapFile, is_complete, read_messages,
                               repair)
from serverproc import wait_job, wait_running
from tornwrite import caught_checkpoint, page_cuts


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
        "/csr/snapshot": "json", "/csr/events": "json", "/robot_description": "json", "/tf": "protobuf",
        "/csr/cables": "protobuf", "/csr/scene": "protobuf", "/csr/angles": "json", "/csr/tensions": "json"}
    snaps = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=["/csr/snapshot"])]
    assert len(snaps) > 20
    assert snaps[-1]["state"] == "running" and len(snaps[-1]["desired_angles"]) == 6
    events = [json.loads(m.data)["kind"] for _, ch, m in reader.iter_messages(topics=["/csr/events"])]
    assert events[0] == "job.start" and events[-1] == "job.end"
    # every JSON message fits the JSON Schema its channel declares in the file (backend/wire.py's and
    # backend/recording/foxglove_messages.py's; the protobuf ones: tests/backend/test_foxglove_channels.py)
    validators = {s.id: jsonschema_rs.validator_for(json.loads(s.data)) for s in summary.schemas.values()
                  if s.encoding == "jsonschema"}
    assert len(validators) == 5            # snapshot, event, URDF string, angles, tensions
    for schema, channel, message in reader.iter_messages():
        if schema.id not in validators:
            continue
        errors = [e.message for e in validators[schema.id].iter_errors(json.loads(message.data))]
        assert not errors, (channel.topic, errors[:3])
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


# ----------------------------------------------------------------------------- crash safety (in process)
def _written(path: Path) -> dict:
    """What a seeking reader (mcap's, on a real file) finds in ``path``."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        summary = reader.get_summary()
        assert summary is not None
        messages = [(ch.topic, m.log_time, json.loads(m.data)["i"]) for _, ch, m in reader.iter_messages()]
        metadata = [(md.name, md.metadata) for md in reader.iter_metadata()]
        attachments = [(a.name, a.data) for a in reader.iter_attachments()]
    stats = summary.statistics
    topics = {ch.id: ch.topic for ch in summary.channels.values()}
    assert stats.message_count == len(messages)
    assert {topics[cid]: n for cid, n in stats.channel_message_counts.items()} == dict(
        Counter(topic for topic, _, _ in messages))
    if messages:
        assert (stats.message_start_time, stats.message_end_time) == (messages[0][1], messages[-1][1])
    assert stats.chunk_count == len(summary.chunk_indexes)
    assert {s.name for s in summary.schemas.values()} == {"csr.Snapshot", "csr.Event"}
    return {"messages": messages, "metadata": metadata, "attachments": attachments}


def test_a_recording_copied_at_any_moment_reads_up_to_its_last_checkpoint(tmp_path):
    """The file is a complete MCAP file at every moment: a copy taken between two checkpoints (the
    file a SIGKILL would leave) reads with mcap's seeking reader, summary and all, and holds exactly
    the messages up to the last checkpoint."""
    path = tmp_path / "r.mcap"
    rec = McapFile(path, {"kind": "test", "job": "j1"})
    written, sizes = [], []
    for i in range(260):                                  # 2.6 s at 100 Hz
        topic = EVENT_TOPIC if i % 10 == 0 else SNAPSHOT_TOPIC
        stamp = 1_700_000_000_000_000_000 + i * 10_000_000
        rec.write(topic, stamp, json.dumps({"i": i, "pad": "x" * 900}).encode())
        written.append((topic, stamp, i))
        if len(written) % 50 == 0:
            rec.flush_if_due(0.0)                         # the recorder's checkpoint every 0.5 s
        if i % 9 == 4 or i in (49, 50, 259):              # moments between (and right at) checkpoints
            copy = tmp_path / f"copy-{i}.mcap"
            shutil.copyfile(path, copy)                   # what a SIGKILL now would leave
            sizes.append(copy.stat().st_size)
            durable = 50 * (len(written) // 50)
            got = _written(copy)
            assert got["messages"] == written[:durable], (i, durable, len(got["messages"]))
            assert got["metadata"] == [("csr", {"kind": "test", "job": "j1"})]
            assert is_complete(copy, verify=True)         # nothing for repair to do
            assert [m[2]["i"] for m in read_messages(copy)] == list(range(durable))
    assert sizes == sorted(sizes)                         # the file only grows
    rec.close()
    assert _written(path)["messages"] == written and is_complete(path, verify=True)


@pytest.mark.parametrize("by", ["time", "chunk size"])
def test_checkpoints_come_every_flush_s_and_when_a_chunk_fills(tmp_path, by):
    """Whatever triggers the checkpoints, what is on disk is what :attr:`durable_messages` says, at
    most 0.5 s (at 100 Hz) or one chunk behind; metadata and attachments added mid-recording are
    on disk from the next checkpoint."""
    clock = [0.0]
    path = tmp_path / "r.mcap"
    kw = {"flush_s": 0.5} if by == "time" else {"flush_s": 1e9, "chunk_size": 16 * 1024}
    rec = McapFile(path, {"kind": "test"}, clock=lambda: clock[0], **kw)
    written, durable = [], 0
    for i in range(200):
        stamp = 1_700_000_000_000_000_000 + i * 10_000_000
        rec.write(SNAPSHOT_TOPIC, stamp, json.dumps({"i": i, "pad": "x" * 900}).encode())
        written.append((SNAPSHOT_TOPIC, stamp, i))
        clock[0] = (i + 1) / 100
        rec.flush_if_due()
        if i == 120:
            rec.add_metadata("csr.note", {"at": 121})
            rec.add_attachment("robot.urdf", "application/xml", b"<robot name='csr'/>", stamp)
        assert rec.durable_messages >= durable
        durable = rec.durable_messages
        if by == "time":
            assert durable == 50 * (len(written) // 50)     # a checkpoint every 0.5 s
        else:
            assert 0 <= len(written) - durable < 20         # a 16 kB chunk holds 17 of these messages
        if i % 7 == 3 or i in (120, 121):
            copy = tmp_path / f"copy-{i}.mcap"
            shutil.copyfile(path, copy)
            got = _written(copy)
            assert got["messages"] == written[:durable]
            late = durable > 121                          # checkpointed since the metadata was added
            assert got["metadata"] == [("csr", {"kind": "test"})] + late * [("csr.note", {"at": "121"})]
            assert got["attachments"] == late * [("robot.urdf", b"<robot name='csr'/>")]
    rec.close()
    final = _written(path)
    assert final["messages"] == written and len(final["metadata"]) == 2 and len(final["attachments"]) == 1


class _MemoryFile:
    """A file in memory for :class:`CheckpointWriter`."""

    def __init__(self):
        self.data = bytearray()

    def write_at(self, buffers, offset):
        data = b"".join(buffers)
        assert offset + len(data) >= len(self.data)      # never shorter than before
        self.data[offset:] = data


def test_a_channel_added_mid_recording_is_in_the_summary(tmp_path):
    file = _MemoryFile()
    writer = CheckpointWriter(file, chunk_size=4096)
    first = writer.register_channel("/a", "json", writer.register_schema("A", "jsonschema", b"{}"))
    for i in range(100):                                  # a few chunks before
        writer.add_message(first, i, json.dumps({"i": i, "pad": "z" * 100}).encode())
    writer.checkpoint()
    second = writer.register_channel("/b", "json", writer.register_schema("B", "jsonschema", b"{}"),
                                     {"frame": "base"})
    for k in range(2):
        for i in range(100 + 200 * k, 300 + 200 * k):
            writer.add_message(first if i % 2 else second, i, json.dumps({"i": i, "pad": "z" * 100}).encode())
        writer.checkpoint()
        path = tmp_path / f"r{k}.mcap"
        path.write_bytes(bytes(file.data))
        assert is_complete(path, verify=True)             # the summary CRC holds
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            got = [(ch.topic, json.loads(m.data)["i"]) for _, ch, m in reader.iter_messages()]
        assert [i for _, i in got] == list(range(300 + 200 * k))
        assert {ch.topic: ch.metadata for ch in summary.channels.values()} == {"/a": {}, "/b": {"frame": "base"}}
        assert summary.statistics.channel_message_counts == {first: 200 + 100 * k, second: 100 + 100 * k}
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 5 + 5 * k


def test_a_kill_inside_a_checkpoint_write_leaves_a_torn_file_that_repair_fixes(tmp_path):
    """Linux may stop a multi-page write at a page boundary when SIGKILL arrives during it: every
    such torn file is seen as incomplete, and the repair keeps every whole chunk."""
    path = tmp_path / "r.mcap"
    rec = McapFile(path, {"kind": "test"})
    for i in range(120):
        noise = random.Random(i).randbytes(1500).hex()   # compresses little: the chunk spans pages
        rec.write(SNAPSHOT_TOPIC, 1000 + i, json.dumps({"i": i, "pad": noise}).encode())
        if i == 59:
            rec.flush_if_due(0.0)
    before = path.read_bytes()
    data, offset = caught_checkpoint(rec)
    assert offset < len(before) < offset + len(data)      # over the old tail, and beyond it
    cuts = page_cuts(data, offset)
    assert len(cuts) >= 10
    for n, cut in enumerate(cuts):
        torn = bytearray(before)
        torn[offset:cut] = data[:cut - offset]
        copy = tmp_path / f"torn-{n}.mcap"
        copy.write_bytes(bytes(torn))
        assert not is_complete(copy, verify=True), cut
        if n % 4 == 0 or n == len(cuts) - 1:
            kept = repair(copy)
            assert kept in (60, 120) and is_complete(copy, verify=True)
            got = _written(copy)
            assert [m[2] for m in got["messages"]] == list(range(kept))
            assert got["metadata"][0] == ("csr", {"kind": "test"})
            assert got["metadata"][-1][0] == "csr.repair"


def test_recordings_are_readable_by_their_owner_only(tmp_path):
    old_umask = os.umask(0)                               # even with a permissive umask
    try:
        fresh = tmp_path / "fresh.mcap"
        McapFile(fresh, {"kind": "test"}).close()
        existing = tmp_path / "existing.mcap"             # and over a file that was world-readable
        existing.write_bytes(b"old")
        existing.chmod(0o644)
        rec = McapFile(existing, {"kind": "test"})
        rec.write(EVENT_TOPIC, 1, json.dumps({"i": 0}).encode())
        rec.close()
        repair(existing)                                  # the repaired file replaces it
    finally:
        os.umask(old_umask)
    for path in (fresh, existing):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert [m[2] for m in read_messages(existing)] == [{"i": 0}]


def test_a_recording_is_current_before_its_file_exists(tmp_path, monkeypatch):
    """A recording's file is a complete MCAP file from its first write on: only ``current`` tells
    the listing it is still being written, so it must be set before the file is created."""
    seen = []

    class Spy(recording.McapFile):
        def __init__(self, path, *args, **kwargs):
            seen.append((recorder.current, path.exists()))
            super().__init__(path, *args, **kwargs)

    monkeypatch.setattr(recording.recorder, "McapFile", Spy)
    recorder = recording.Recorder(None, tmp_path)          # begin and end do not use the loop
    name = recorder.begin("j1", {"kind": "move_to"})
    assert seen == [(name, False)] and recorder.current == name
    recorder.end("j1", "done")
    assert recorder.current is None and is_complete(tmp_path / name, verify=True)
    assert [m[2]["kind"] for m in read_messages(tmp_path / name)] == ["job.start", "job.end"]
