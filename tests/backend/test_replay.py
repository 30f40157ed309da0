"""Replaying recordings: a file's index and its snapshots a window at a time, read by seeking the
chunk index (REST on a real ``csr serve``, the library on files McapFile writes, the CLI as a
subprocess); a torn file replays up to its last whole chunk."""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader, breakup_chunk

from backend.api.schemas import ReplayFrame
from backend.control.snapshot import LoopState, LoopStats, Snapshot, frozen
from backend.recording import EVENT_TOPIC, SNAPSHOT_TOPIC, McapFile, is_complete, read_messages, replay
from backend.recording.recorder import ROBOT_MODEL_METADATA
from backend.telemetry import snapshot_message, tension_classes
from backend.wire import Event
from model.kinematics import world_joint_centres
from model.params import ANGLE_NAMES, RobotParams
from serverproc import REPO, wait_job, wait_running
from tornwrite import caught_checkpoint, page_cuts

CSR = str(REPO / ".venv" / "bin" / "csr")
T0_NS = 1_700_000_000_000_000_000


# ----------------------------------------------------------------------------- recordings to replay
def _snapshot(k: int) -> Snapshot:
    """Snapshot k of a synthetic 100 Hz motion: every joint swinging, tensions 10-30 N, one
    missing tension reading (null on the wire) every 40th."""
    t = k * 0.01
    desired = 0.3 * np.sin(0.5 * t + np.arange(12).reshape(6, 2))
    measured = desired + 1e-3 * np.cos(7.0 * t + np.arange(12).reshape(6, 2))
    tensions = 20.0 + 10.0 * np.sin(0.3 * t + np.arange(18))
    if k % 40 == 0:
        tensions[3] = np.nan
    lengths = 1e-3 * np.sin(t + np.arange(18))
    return Snapshot(tick=5 * k, time=t, state=LoopState.RUNNING, mode="dual", desired_angles=frozen(desired),
                    measured_angles=frozen(measured), desired_tensions=frozen(tensions + 0.5),
                    measured_tensions=frozen(tensions), theory_lengths=frozen(lengths),
                    measured_distances=frozen(lengths), motor_command=frozen(lengths),
                    motor_positions=frozen(lengths), table_desired=0.002 * t, table_measured=0.002 * t + 1e-5,
                    reference_done=False, stats=LoopStats(0.002, ticks=5 * k))


def _event(kind: str, t_ns: int) -> bytes:
    return Event(kind=kind, message=kind, job="j1", wall_time=t_ns / 1e9).model_dump_json().encode()


def _write(path: Path, seconds: float, *, params: RobotParams | None = None, checkpoint_every: int = 50,
           events: bool = True) -> list[tuple[int, Snapshot]]:
    """A recording of ``seconds`` of 100 Hz snapshots, as the recorder writes them (a checkpoint, so
    a chunk, every 0.5 s), a job.start before the first and a job.end after the last; returns
    (log time ns, snapshot) of each snapshot."""
    rec = McapFile(path, {"kind": "job", "job": "j1"}, clock=lambda: 0.0)
    if params is not None:
        rec.add_metadata(ROBOT_MODEL_METADATA, {"model": params.describe(),
                                                "params": params.model_dump_json(exclude_none=True)})
    if events:
        rec.write(EVENT_TOPIC, T0_NS - 2_000_000, _event("job.start", T0_NS - 2_000_000))
    out = []
    for k in range(int(round(seconds * 100))):
        stamp = T0_NS + k * 10_000_000 + (k * 7919 % 300_000)      # 10 ms, jittered by up to 0.3 ms
        snap = _snapshot(k)
        rec.write(SNAPSHOT_TOPIC, stamp, json.dumps(snapshot_message(snap, stamp / 1e9)).encode())
        out.append((stamp, snap))
        if k % checkpoint_every == checkpoint_every - 1:
            rec.checkpoint()
    if events:
        rec.write(EVENT_TOPIC, out[-1][0] + 5_000_000, _event("job.end", out[-1][0] + 5_000_000))
    rec.close()
    return out


def _read_direct(path: Path, start_ns: int | None = None, end_ns: int | None = None) -> dict[int, dict]:
    """log time -> decoded /csr/snapshot message, as mcap's own seeking reader finds them."""
    with open(path, "rb") as f:
        return {m.log_time: json.loads(m.data) for _, _, m in make_reader(f).iter_messages(
            topics=[SNAPSHOT_TOPIC], starting_at=start_ns, ending_at=end_ns)}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("replay") / "synthetic.mcap"
    return path, _write(path, 12.0, params=RobotParams(max_tension=35.0))


@pytest.fixture(scope="module")
def job_recording(server):
    """A move-to job's recording on the server: (job, recording name, its bytes)."""
    with server.client() as c:
        op = server.operator()
        wait_running(c, op)
        r = c.post("/api/jobs/move-to", headers=op, json={"angles_deg": [[4.0, -3.0]] * 6, "settle_s": 1.0})
        job = wait_job(c, r.json()["id"])
        assert job["state"] == "succeeded", job
        data = c.get(f"/api/recordings/{job['recording']}").content
    return job, job["recording"], data


# ----------------------------------------------------------------------------- REST on a real server
def test_the_index_of_a_jobs_recording_spans_the_job_with_its_events(server, job_recording):
    job, name, data = job_recording
    with server.client() as c:                                    # reading needs no token
        r = c.get(f"/api/recordings/{name}/replay")
    assert r.status_code == 200, r.text
    idx = r.json()
    assert set(idx) == {"name", "start_time", "end_time", "duration_s", "snapshots", "rate_hz", "chunks", "events",
                        "topics", "complete", "truncated", "active"}
    assert idx["name"] == name and idx["complete"] and not idx["truncated"] and not idx["active"]
    reader = make_reader(io.BytesIO(data))
    snaps = [m.log_time for _, _, m in reader.iter_messages(topics=[SNAPSHOT_TOPIC])]
    assert idx["snapshots"] == len(snaps) > 100
    assert idx["start_time"] == snaps[0] / 1e9 and idx["end_time"] == snaps[-1] / 1e9
    assert idx["duration_s"] == pytest.approx((snaps[-1] - snaps[0]) / 1e9)
    assert idx["duration_s"] == pytest.approx(job["finished"] - job["started"], abs=0.3)
    assert idx["rate_hz"] == pytest.approx(100.0, rel=0.05)       # recording_rate_hz
    summary = reader.get_summary()
    counts = dict.fromkeys((ch.topic for ch in summary.channels.values()), 0)
    for cid, n in summary.statistics.channel_message_counts.items():
        counts[summary.channels[cid].topic] += n
    assert idx["topics"] == counts and counts[SNAPSHOT_TOPIC] == len(snaps) and counts[EVENT_TOPIC] >= 2
    assert len(idx["chunks"]) == len(summary.chunk_indexes) >= 3
    assert sum(ch["messages"] for ch in idx["chunks"]) == summary.statistics.message_count
    assert idx["chunks"][0]["start_s"] <= 0.0 and idx["chunks"][-1]["end_s"] >= idx["duration_s"]
    kinds = [e["kind"] for e in idx["events"]]
    assert kinds[0] == "job.start" and kinds[-1] == "job.end", kinds
    assert all(e["job"] == job["id"] for e in idx["events"] if e["kind"].startswith("job."))
    assert -0.1 < idx["events"][0]["t_s"] <= 0.05                   # the job starts, then it is recorded
    assert idx["events"][-1]["t_s"] == pytest.approx(idx["duration_s"], abs=0.1)
    assert [e["t_s"] for e in idx["events"]] == sorted(e["t_s"] for e in idx["events"])


def test_frames_of_a_window_are_the_recorded_snapshots_as_telemetry_frames(server, job_recording, tmp_path):
    job, name, data = job_recording
    copy = tmp_path / name
    copy.write_bytes(data)
    stats = make_reader(io.BytesIO(data)).get_summary().statistics
    with server.client() as c:
        idx = c.get(f"/api/recordings/{name}/replay").json()
        start, end = 0.4, min(idx["duration_s"], 2.4)
        r = c.get(f"/api/recordings/{name}/replay/frames", params={"start_s": start, "end_s": end, "rate_hz": 100})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["start_s"] == start and body["end_s"] == end
    first = int(round(idx["start_time"] * 1e9))
    direct = _read_direct(copy, first + int(start * 1e9), first + int(end * 1e9))
    frames = body["frames"]
    assert len(frames) >= 0.9 * len(direct) and len(frames) <= (end - start) * 100 + 1
    params = RobotParams()                                        # the recording's (the server's): nominal
    for frame in frames:
        ReplayFrame.model_validate(frame)                         # the live frame's schema, plus t_s
        log_time = first + round(frame["t_s"] * 1e9)
        stamp = min(direct, key=lambda t: abs(t - log_time))
        assert abs(stamp - log_time) < 1000, frame["t_s"]         # ns: the message recorded at that time
        recorded = direct[stamp]
        for key in ("measured_angles", "desired_angles", "measured_tensions", "desired_tensions", "table_measured",
                    "tick", "state", "wall_time"):
            assert frame[key] == recorded[key], key
        assert start <= frame["t_s"] <= end
        centres = world_joint_centres(np.array(recorded["measured_angles"]), recorded["table_measured"], params)
        np.testing.assert_allclose(frame["joint_centres_measured"], centres, rtol=0, atol=1e-12)
        centres = world_joint_centres(np.array(recorded["desired_angles"]), recorded["table_desired"], params)
        np.testing.assert_allclose(frame["joint_centres_desired"], centres, rtol=0, atol=1e-12)
        assert frame["tension_classes"] == tension_classes(
            np.array(recorded["measured_tensions"], dtype=float), 0.5, params.max_tension)
    assert stats.message_count > len(frames)
    with server.client() as c:                                    # decimated: at most rate_hz a second
        for rate in (10.0, 25.0):
            got = c.get(f"/api/recordings/{name}/replay/frames",
                        params={"start_s": start, "end_s": end, "rate_hz": rate}).json()["frames"]
            assert (end - start) * rate - 1 <= len(got) <= (end - start) * rate + 1, (rate, len(got))
            assert np.median(np.diff([f["t_s"] for f in got])) == pytest.approx(1.0 / rate, abs=0.003)
        past = c.get(f"/api/recordings/{name}/replay/frames",
                     params={"start_s": idx["duration_s"] + 5, "end_s": idx["duration_s"] + 10})
        assert past.status_code == 200 and past.json()["frames"] == []
        tail = c.get(f"/api/recordings/{name}/replay/frames",
                     params={"start_s": idx["duration_s"] - 0.2, "end_s": idx["duration_s"] + 10, "rate_hz": 100})
        assert tail.json()["frames"][-1]["t_s"] == pytest.approx(idx["duration_s"])


def test_a_recording_being_written_is_replayable_and_says_it_is_active(server, op):
    with server.client() as c:
        wait_running(c, op)
        r = c.post("/api/jobs/move-to", headers=op, json={"angles_deg": [[-2.0, 2.0]] * 6, "settle_s": 4.0})
        job_id = r.json()["id"]
        deadline = time.monotonic() + 20
        seen = []
        while time.monotonic() < deadline:
            job = c.get(f"/api/jobs/{job_id}").json()
            if job["state"] != "running" or not job["recording"]:
                time.sleep(0.1)
                continue
            r = c.get(f"/api/recordings/{job['recording']}/replay")
            if r.status_code == 200 and r.json()["active"]:
                seen.append(r.json())
                if len(seen) >= 2 and seen[-1]["snapshots"] > seen[0]["snapshots"]:
                    break
            time.sleep(0.3)
        assert len(seen) >= 2 and seen[-1]["snapshots"] > seen[0]["snapshots"], seen
        assert seen[-1]["complete"] and not seen[-1]["truncated"]            # whole as of its last checkpoint
        frames = c.get(f"/api/recordings/{job['recording']}/replay/frames",
                       params={"start_s": 0, "end_s": 30, "rate_hz": 100}).json()["frames"]
        assert len(frames) >= seen[-1]["snapshots"] * 0.9
        done = wait_job(c, job_id)
        assert done["state"] == "succeeded", (done["error"], done["message"])
        final = c.get(f"/api/recordings/{job['recording']}/replay").json()
        assert not final["active"] and final["snapshots"] > seen[-1]["snapshots"]
        assert final["events"][-1]["kind"] == "job.end"


def test_bad_windows_unknown_files_and_files_without_snapshots_are_refused_saying_why(server, job_recording):
    _, name, _ = job_recording
    url = f"/api/recordings/{name}/replay/frames"
    with server.client() as c:
        def refused(params, field, *words):
            r = c.get(url, params=params)
            assert r.status_code == 422, (params, r.text)
            detail = r.json()["detail"]
            assert detail[0]["loc"] == ["query", field], (params, detail)
            for word in words:
                assert word in detail[0]["msg"], (params, detail)

        refused({"start_s": -1, "end_s": 1}, "start_s", "greater than or equal to 0")
        refused({"start_s": 2, "end_s": 2}, "end_s", "above start_s")
        refused({"start_s": 3, "end_s": 1}, "end_s", "above start_s")
        refused({"start_s": 0, "end_s": 30.5}, "end_s", "30.5 s", "at most 30 s")
        refused({"start_s": 0, "end_s": 1, "rate_hz": 0}, "rate_hz", "greater than 0")
        refused({"start_s": 0, "end_s": 1, "rate_hz": 101}, "rate_hz", "less than or equal to 100")
        refused({"start_s": 0, "end_s": "nan"}, "end_s", "finite")
        refused({"start_s": "soon", "end_s": 1}, "start_s", "number")
        refused({"start_s": 0}, "end_s", "required")
        assert c.get(url, params={"start_s": 0, "end_s": 30}).status_code == 200        # the limit itself
        for path in ("/api/recordings/nope.mcap/replay", "/api/recordings/nope.mcap/replay/frames?start_s=0&end_s=1"):
            r = c.get(path)
            assert r.status_code == 404 and r.json()["detail"] == "no recording nope.mcap", r.text
        directory = server.data_dir / "recordings"
        rec = McapFile(directory / "events-only.mcap", {"kind": "test"})
        rec.write(EVENT_TOPIC, T0_NS, _event("state", T0_NS))
        rec.close()
        (directory / "garbage.mcap").write_bytes(b"this is not MCAP" * 100)
        for path in ("/api/recordings/events-only.mcap/replay",
                     "/api/recordings/events-only.mcap/replay/frames?start_s=0&end_s=1"):
            r = c.get(path)
            assert r.status_code == 409, r.text
            assert r.json()["detail"] == ("events-only.mcap: no /csr/snapshot messages to replay "
                                          "(1 on /csr/events)"), r.text
        r = c.get("/api/recordings/garbage.mcap/replay")
        assert r.status_code == 409 and r.json()["detail"].startswith("garbage.mcap: not an MCAP file"), r.text
        assert c.get("/api/recordings").status_code == 200                # the listing still lists them
    assert "Traceback" not in server.log()


def test_a_torn_copy_of_a_recording_replays_up_to_its_last_whole_chunk(server, job_recording):
    """The SIGKILL-inside-a-checkpoint case: the copy is cut half-way through its last chunk, so
    its tail (summary, footer) is gone too."""
    _, name, data = job_recording
    summary = make_reader(io.BytesIO(data)).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
    last = chunks[-1]
    torn_name = "torn-" + name
    path = server.data_dir / "recordings" / torn_name
    path.write_bytes(data[:last.chunk_start_offset + last.chunk_length // 2])
    assert not is_complete(path, verify=True)
    kept = [(t, m) for topic, t, m in read_messages(path) if topic == SNAPSHOT_TOPIC]    # integrity's reading
    snapshot_id = next(ch.id for ch in summary.channels.values() if ch.topic == SNAPSHOT_TOPIC)
    raw = data[last.chunk_start_offset:last.chunk_start_offset + last.chunk_length]
    chunk = next(StreamReader(io.BytesIO(raw), skip_magic=True, emit_chunks=True).records)
    in_last = sum(1 for r in breakup_chunk(chunk) if isinstance(r, Message) and r.channel_id == snapshot_id)
    with server.client() as c:
        idx = c.get(f"/api/recordings/{torn_name}/replay").json()
        assert idx["truncated"] and not idx["complete"]
        assert idx["snapshots"] == len(kept) == summary.statistics.channel_message_counts[snapshot_id] - in_last
        assert len(idx["chunks"]) == len(chunks) - 1
        assert idx["end_time"] == kept[-1][0] / 1e9
        frames = c.get(f"/api/recordings/{torn_name}/replay/frames",
                       params={"start_s": max(0.0, idx["duration_s"] - 1.0), "end_s": idx["duration_s"] + 5,
                               "rate_hz": 100}).json()["frames"]
    assert frames[-1]["t_s"] == pytest.approx(idx["duration_s"])
    assert frames[-1]["measured_angles"] == kept[-1][1]["measured_angles"]


# ----------------------------------------------------------------------------- the library on files it is given
def test_frames_are_the_snapshots_mcaps_reader_finds_with_the_recordings_robot_model(synthetic):
    path, written = synthetic
    idx = replay.index(path)
    assert idx.snapshots == len(written) == 1200 and idx.snapshot_times.tolist() == [t for t, _ in written]
    assert idx.rate_hz == pytest.approx(100.0, rel=0.01) and len(idx.chunks) == 25
    end_s = round((written[-1][0] + 5_000_000 - T0_NS) / 1e9, 3)
    assert [(e.kind, round(e.t_s, 3)) for e in idx.events] == [("job.start", -0.002), ("job.end", end_s)]
    params = RobotParams(max_tension=35.0)                        # the recording's, not the nominal one
    assert idx.params == params
    got = replay.frames(path, 3.0, 5.0, None, params=RobotParams())
    direct = _read_direct(path, T0_NS + 3_000_000_000, T0_NS + 5_000_000_000)
    assert [f["t_s"] for f in got] == [(t - T0_NS) / 1e9 for t in direct] and len(got) == 200
    by_time = dict(written)
    for frame, (stamp, message) in zip(got, direct.items()):
        snap = by_time[stamp]
        live = snapshot_message(snap, stamp / 1e9, params, (0.5, 35.0))   # the live frame of that snapshot
        assert frame == {**json.loads(json.dumps(live)), "t_s": (stamp - T0_NS) / 1e9}
        assert frame["measured_angles"] == message["measured_angles"] == snap.measured_angles.tolist()
    assert any(f["measured_tensions"][3] is None and f["tension_classes"][3] == "slack" for f in got)
    assert any("high" in f["tension_classes"] for f in got)     # from 0.8 T_max = 28 N: the recording's T_max


def test_decimation_keeps_at_most_rate_hz_frames_a_second_on_one_grid(synthetic):
    path, written = synthetic
    for rate in (1.0, 7.0, 25.0, 50.0, 100.0):
        for start, end in ((0.0, 2.0), (3.33, 9.0), (10.5, 11.99)):
            t = np.array([f["t_s"] for f in replay.frames(path, start, end, rate)])
            span = end - start
            assert len(t) <= math.floor(span * rate) + 1, (rate, start, end, len(t))
            assert len(t) >= math.floor(span * rate) - 1, (rate, start, end, len(t))   # none lost needlessly
            assert np.all((t >= start) & (t <= end)) and np.all(np.diff(t) > 0)
            # the one nearest each grid point: within half a 10 ms period (and the jitter) of it, a
            # whole one at the window's ends (the grid point's nearest may lie outside)
            assert np.all(np.abs(np.diff(t) - 1.0 / rate) <= 0.0157), (rate, start, end, np.diff(t))
            assert np.all(np.abs(np.diff(t[1:-1]) - 1.0 / rate) <= 0.0106), (rate, start, end, np.diff(t))
    # one grid from the first snapshot: consecutive windows pick what one long window picks
    whole = [f["t_s"] for f in replay.frames(path, 0.0, 6.0, 25.0)]
    parts = [f["t_s"] for f in replay.frames(path, 0.0, 2.999, 25.0) + replay.frames(path, 3.0, 6.0, 25.0)]
    assert parts == whole
    assert len(replay.frames(path, 4.0, 4.004, 25.0)) == 1           # between two grid points: one frame
    assert replay.frames(path, 40.0, 50.0, 25.0) == []                # past the end: none


class _ReadLog:
    """A file object that notes where each read starts and how many bytes it returned."""

    def __init__(self, f, log: list):
        self._f, self._log = f, log

    def read(self, n=-1):
        at = self._f.tell()
        data = self._f.read(n)
        self._log.append((at, len(data)))
        return data

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def test_only_the_chunks_overlapping_the_window_are_read(synthetic, monkeypatch):
    path, _ = synthetic
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = {ci.chunk_start_offset: ci for ci in summary.chunk_indexes}
    opened = []
    real = replay._read_chunk
    monkeypatch.setattr(replay, "_read_chunk", lambda f, chunk: (opened.append(chunk.offset), real(f, chunk))[1])
    replay._cache.clear()
    idx = replay.index(path)                       # cold: only the chunks holding events are opened
    event_ids = {cid for cid, ch in summary.channels.items() if ch.topic == EVENT_TOPIC}
    assert sorted(opened) == sorted(o for o, ci in chunks.items() if event_ids & ci.message_index_offsets.keys())
    assert len(opened) == 2
    reads = []
    monkeypatch.setattr(replay, "open", lambda p, mode="r": _ReadLog(open(p, mode), reads), raising=False)
    snapshot_ids = {cid for cid, ch in summary.channels.items() if ch.topic == SNAPSHOT_TOPIC}
    for start, end in ((0.0, 0.3), (2.2, 4.2), (7.77, 9.01), (11.5, 30.0)):
        reads.clear()
        got = replay.frames(path, start, end, None)
        lo, hi = idx.start_ns + int(start * 1e9), idx.start_ns + int(end * 1e9)
        # the chunks whose snapshots overlap the window (the last one holds the job's end only)
        overlapping = sorted(o for o, ci in chunks.items() if ci.message_start_time <= hi
                             and ci.message_end_time >= lo and snapshot_ids & ci.message_index_offsets.keys())
        assert [at for at, _ in reads] == overlapping, (start, end)          # one read per chunk, nothing else
        assert [n for _, n in reads] == [chunks[o].chunk_length for o in overlapping]
        assert len(reads) < len(chunks) / 2
        assert len(got) == len(_read_direct(path, lo, hi))


def test_a_torn_file_is_read_in_order_once_and_then_seeked(tmp_path, monkeypatch):
    path = tmp_path / "whole.mcap"
    written = _write(path, 6.0, events=False)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda ci: ci.chunk_start_offset)
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    last = chunks[-1]
    torn.write_bytes(data[:last.chunk_start_offset + last.chunk_length // 2])
    idx = replay.index(torn)
    assert idx.truncated and not idx.complete and len(idx.chunks) == len(chunks) - 1
    assert [c.offset for c in idx.chunks] == [ci.chunk_start_offset for ci in chunks[:-1]]
    kept = [t for topic, t, _ in read_messages(torn) if topic == SNAPSHOT_TOPIC]
    assert idx.snapshots == len(kept) == len(written) - 50 and idx.end_ns == kept[-1]
    assert replay.index(torn) is idx                                  # cached: (path, size, mtime)
    reads = []
    real = replay._read_chunk
    monkeypatch.setattr(replay, "_read_chunk", lambda f, chunk: (reads.append(chunk.offset), real(f, chunk))[1])
    got = replay.frames(torn, 4.0, 5.0, None)
    assert len(reads) == 2 and [f["tick"] for f in got] == [s.tick for t, s in written
                                                           if T0_NS + 4e9 <= t <= T0_NS + 5e9]
    assert replay.frames(torn, 5.4, 7.0, None)[-1]["t_s"] == (kept[-1] - kept[0]) / 1e9
    shutil.copyfile(path, torn)                                       # replaced by the whole file: a new index
    again = replay.index(torn)
    assert again is not idx and not again.truncated and again.snapshots == len(written)


def test_every_torn_checkpoint_write_is_seen_and_replayed_up_to_its_last_whole_chunk(tmp_path):
    """A kill inside a checkpoint's write stops it at a page boundary (mcap_file's docstring): at
    every such cut the index agrees with ``is_complete(verify=True)`` and with integrity's reading."""
    path = tmp_path / "r.mcap"
    rec = McapFile(path, {"kind": "test"}, clock=lambda: 0.0)
    for k in range(120):
        stamp = T0_NS + k * 10_000_000
        message = snapshot_message(_snapshot(k), stamp / 1e9)
        message["motor_command"] = np.random.default_rng(k).normal(size=18).tolist()   # compresses little
        rec.write(SNAPSHOT_TOPIC, stamp, (json.dumps(message) + " " * 1500).encode())
        if k == 59:
            rec.checkpoint()
    before = path.read_bytes()
    data, offset = caught_checkpoint(rec)
    cuts = page_cuts(data, offset)
    assert len(cuts) >= 5
    for n, cut in enumerate(cuts):
        torn = bytearray(before)
        torn[offset:cut] = data[:cut - offset]
        copy = tmp_path / f"torn-{n}.mcap"
        copy.write_bytes(bytes(torn))
        idx = replay.index(copy)
        kept = [m["tick"] for topic, _, m in read_messages(copy) if topic == SNAPSHOT_TOPIC]
        assert idx.complete == is_complete(copy, verify=True) is False and idx.truncated, cut
        assert idx.snapshots == len(kept) in (60, 120), cut
        assert [f["tick"] for f in replay.frames(copy, 0.0, 2.0, None)] == kept


def test_the_index_of_a_recording_being_written_follows_it_reading_only_new_chunks(tmp_path, monkeypatch):
    path = tmp_path / "growing.mcap"
    rec = McapFile(path, {"kind": "motion"}, clock=lambda: 0.0)
    reads = []
    real = replay._read_chunk
    monkeypatch.setattr(replay, "_read_chunk", lambda f, chunk: (reads.append(chunk.offset), real(f, chunk))[1])
    rec.write(EVENT_TOPIC, T0_NS, _event("state", T0_NS))
    try:
        for k in range(300):
            snap = _snapshot(k)
            stamp = T0_NS + 1_000_000 + k * 10_000_000
            rec.write(SNAPSHOT_TOPIC, stamp, json.dumps(snapshot_message(snap, stamp / 1e9)).encode())
            if k % 50 == 49:
                rec.checkpoint()
                reads.clear()
                idx = replay.index(path)
                assert idx.complete and not idx.truncated and idx.snapshots == rec.durable_messages - 1 == k + 1
                # the one chunk with an event, again, and the last one (its CRC): nothing in between
                assert sorted(reads) == sorted({idx.chunks[0].offset, idx.chunks[-1].offset})
                assert replay.frames(path, 0, 30, None)[-1]["tick"] == snap.tick
    finally:
        rec.close()


# ----------------------------------------------------------------------------- the command line
def _csr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CSR, "recording", *args], capture_output=True, text=True, timeout=120, cwd=REPO)


def test_csr_recording_info_and_export(job_recording, tmp_path):
    job, name, data = job_recording
    path = tmp_path / name
    path.write_bytes(data)
    reader = make_reader(io.BytesIO(data))
    snaps = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[SNAPSHOT_TOPIC])]
    events = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[EVENT_TOPIC])]
    r = _csr("info", str(path))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    topics = {line.split()[0]: (int(line.split()[1]), line.split()[-1]) for line in out.splitlines()
              if line.startswith("    /") and " messages  schema " in line}
    counts = dict.fromkeys((ch.topic for ch in reader.get_summary().channels.values()), 0)
    for cid, n in reader.get_summary().statistics.channel_message_counts.items():
        counts[reader.get_summary().channels[cid].topic] += n
    assert {t: n for t, (n, _) in topics.items()} == counts, out
    assert topics[SNAPSHOT_TOPIC] == (len(snaps), "csr.Snapshot") and topics[EVENT_TOPIC] == (len(events), "csr.Event")
    duration = snaps[-1]["wall_time"] - snaps[0]["wall_time"]
    assert f"duration   {duration:.3f} s" in out and "not truncated" in out and "file       complete" in out
    assert f"events     {len(events)}" in out and " Hz (median)" in out and "job.start" in out

    r = _csr("export", str(path), "--csv", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "out" / "angles.csv") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[:2] == ["t_s", "wall_time_s"] and header[-2:] == ["table_measured_mm", "table_desired_mm"]
    assert header[2:14] == [f"{n}_measured_deg" for n in ANGLE_NAMES] and header[2] == "alpha_1_measured_deg"
    assert header[14:26] == [f"{n}_desired_deg" for n in ANGLE_NAMES] and header[25] == "beta_6_desired_deg"
    assert len(rows) == len(snaps) + 1
    k = len(snaps) // 2                                               # a row mid-move
    row = dict(zip(header, rows[k + 1]))
    assert float(row["t_s"]) == pytest.approx(snaps[k]["wall_time"] - snaps[0]["wall_time"], abs=1e-5)
    assert float(row["beta_3_measured_deg"]) == pytest.approx(math.degrees(snaps[k]["measured_angles"][2][1]), abs=1e-5)
    assert float(row["alpha_6_desired_deg"]) == pytest.approx(math.degrees(snaps[k]["desired_angles"][5][0]), abs=1e-5)
    assert float(row["table_measured_mm"]) == pytest.approx(snaps[k]["table_measured"] * 1e3, abs=1e-3)
    assert abs(float(dict(zip(header, rows[-1]))["alpha_1_desired_deg"]) - 4.0) < 0.01     # the job's target
    with open(tmp_path / "out" / "tensions.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t_s", *(f"C{j}_measured_N" for j in range(1, 19)), *(f"C{j}_desired_N" for j in range(1, 19))]
    row = dict(zip(rows[0], rows[k + 1]))
    assert float(row["C7_measured_N"]) == pytest.approx(snaps[k]["measured_tensions"][6], abs=1e-4)
    assert float(row["C18_desired_N"]) == pytest.approx(snaps[k]["desired_tensions"][17], abs=1e-4)
    with open(tmp_path / "out" / "events.csv") as f:
        rows = list(csv.DictReader(f))
    assert [e["kind"] for e in rows] == [e["kind"] for e in events] and rows[0]["job"] == job["id"]


def test_csr_recording_refuses_bad_input_in_one_line(tmp_path, synthetic):
    path, _ = synthetic
    (tmp_path / "notes.mcap").write_text("not a recording\n")
    (tmp_path / "afile").write_text("x")
    for args, words in ((("info", str(tmp_path / "missing.mcap")), "missing.mcap: no such file"),
                        (("info", str(tmp_path / "notes.mcap")), "notes.mcap: not an MCAP file"),
                        (("info", str(tmp_path)), "is a folder, not an MCAP file"),
                        (("export", str(path), "--csv", str(tmp_path / "afile")), "afile is a file, not a folder")):
        r = _csr(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("csr recording: error: ") and words in lines[0], r.stderr


def test_an_index_read_while_a_checkpoint_is_written_is_never_taken_for_a_torn_file(tmp_path):
    """The recorder writes over the file's tail at every checkpoint: an index read meanwhile waits
    for the next whole state instead of reading the file in order as a torn one. (Checkpoints
    here every 20 ms, 25 times the recorder's rate, each ~0.5 MB: the reads meet many writes.)"""
    path = tmp_path / "busy.mcap"
    rec = McapFile(path, {"kind": "motion"}, clock=lambda: 0.0)
    stop = threading.Event()
    noise = np.random.default_rng(0)

    def record():
        k = 0
        while not stop.is_set():
            for _ in range(10):
                stamp = T0_NS + k * 10_000_000
                message = snapshot_message(_snapshot(k), stamp / 1e9)
                message["motor_positions"] = noise.normal(size=18).tolist()    # compresses little
                rec.write(SNAPSHOT_TOPIC, stamp, json.dumps(message).encode() + b" " * 40_000)
                k += 1
            rec.checkpoint()
            stop.wait(0.02)

    writer = threading.Thread(target=record)
    writer.start()
    seen = []
    try:
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline and len(seen) < 300:
            replay._cache.clear()
            idx = replay.index(path)
            seen.append((idx.truncated, idx.complete, idx.snapshots))
    finally:
        stop.set()
        writer.join()
        rec.close()
    assert len(seen) > 50
    assert [s for s in seen if s[0] or not s[1]] == [], seen
    counts = [n for _, _, n in seen]
    assert counts == sorted(counts) and counts[-1] > counts[0] and all(n % 10 == 0 for n in counts)
