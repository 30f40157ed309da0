"""Recordings replayed: a file's :class:`ReplayIndex` (:func:`index`) and its snapshots over a
window (:func:`frames`, :func:`iter_snapshots`), read by seeking chunks, never the file whole.

**The index** comes from the file's summary (chunk indexes, statistics, metadata) and the
message indexes that follow each chunk: every snapshot's log time and the chunk it is in, with
no chunk opened but those holding events (and the last, whose CRC is checked). The summary is
taken from one read of the file's tail and checked as ``is_complete(path, verify=True)`` checks
it, so a file being recorded, whose tail every checkpoint writes over, is read as of one
checkpoint. A file whose summary does not verify (the torn tail a kill inside a checkpoint's
write or a power loss leaves, see :mod:`backend.recording.mcap_file`) is read in order instead,
as :mod:`backend.recording.integrity` reads it, up to its last chunk that reads whole with its
CRC (``truncated``); the chunk offsets found on the way serve the seeks after it. Indexes are
cached by (path, size, mtime); a file being recorded is indexed again when it has changed,
reusing what it knew of the chunks already on disk (they are never written over).

**Frames** are the ``/csr/snapshot`` messages of a window, decimated to at most ``rate_hz`` a
second of recording time (the one nearest each point of a ``1 / rate_hz`` grid that starts at
the first snapshot, so consecutive windows decimate alike). Only the chunks holding them are
read; in each, the records are framed (MCAP's opcode + length) and only the chosen snapshot
messages decoded, as every channel's messages share the chunks. Each is the console's live
telemetry frame (:class:`backend.wire.Snapshot`, as :func:`backend.telemetry.snapshot_message`
makes it): the joint centres of both poses (the recording's robot model, metadata
``robot_model``, else the one given) and the cables' tension classes, plus ``t_s``.

Times: the time base is the first snapshot's log time (wall clock, ns); ``t_s`` and the chunks'
``start_s``/``end_s`` are s from it (an event logged before the first snapshot, e.g. a job's
start, has a negative ``t_s``). Messages outside chunks (no file of this console has any) are
not replayed.
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import threading
import time
import zlib
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Metadata, MetadataIndex, Schema,
                          Statistics)
from mcap.stream_reader import StreamReader, get_chunk_data_stream

from backend.control.supervisor import SupervisorLimits
from backend.recording.channels import EVENT_TOPIC, SNAPSHOT_TOPIC
from backend.recording.integrity import data_records
from backend.recording.mcap_file import _DATA_END, _FOOTER_SIZE, MAGIC
from backend.recording.recorder import ROBOT_MODEL_METADATA
from backend.telemetry import tension_classes
from model.kinematics import world_joint_centres
from model.params import N_CABLES, N_JOINTS, RobotParams

MAX_WINDOW_S = 30.0          # s of recording one REST request for frames may span
MAX_RATE_HZ = 100.0          # frames per second of recording time at most
CACHE_SIZE = 16              # indexes kept (by path, size, mtime)


class ReplayError(ValueError):
    """A file that cannot be replayed: not an MCAP file, or without snapshots. ``str()``: the
    file's name, then ``reason``: why."""

    def __init__(self, name: str, reason: str):
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


@dataclass(frozen=True)
class ChunkEntry:
    """One chunk of a recording: where its record is (``offset``, ``length`` bytes, from its
    opcode), its messages' log times (ns since the epoch) and how many it holds."""

    offset: int
    length: int
    start_ns: int
    end_ns: int
    messages: int


@dataclass(frozen=True)
class ReplayEvent:
    """A ``/csr/events`` message: ``t_s`` from the first snapshot, s; ``wall_time`` s since the epoch."""

    t_s: float
    kind: str
    message: str
    job: str | None
    wall_time: float | None


@dataclass(frozen=True, eq=False)
class ReplayIndex:
    """What a recording holds, for replay.

    ``start_ns``/``end_ns``: log times of the first and last snapshot (None without any);
    ``topics``: messages per topic (every channel's); ``schemas``: each topic's schema name;
    ``complete``: the file verifies whole (the checks of ``is_complete(path, verify=True)``);
    ``truncated``: the summary could not be used and the file was read in order up to its last
    whole chunk; ``params``: the recording's robot model (None
    if it names none or it does not load). ``snapshot_times`` (n,) int64 ns, sorted, with
    ``snapshot_chunk`` (n,) the index in ``chunks`` and ``snapshot_slot`` (n,) the position
    among that chunk's snapshot messages, in file order.
    """

    path: Path
    size: int
    mtime_ns: int
    start_ns: int | None
    end_ns: int | None
    snapshots: int
    rate_hz: float | None
    chunks: tuple[ChunkEntry, ...]
    events: tuple[ReplayEvent, ...]
    topics: dict[str, int]
    schemas: dict[str, str]
    complete: bool
    truncated: bool
    params: RobotParams | None
    robot_model: str | None
    snapshot_times: np.ndarray = field(repr=False)
    snapshot_chunk: np.ndarray = field(repr=False)
    snapshot_slot: np.ndarray = field(repr=False)
    snapshot_channels: frozenset[int] = field(repr=False)
    inode: int = field(default=0, repr=False)
    #: chunks known from their message indexes alone, by (offset, length, start_ns, end_ns): their
    #: entry and snapshot times, reused when the file has grown (a recording being written)
    reusable: dict = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def start_time(self) -> float | None:
        """The first snapshot's log time, s since the epoch."""
        return None if self.start_ns is None else self.start_ns / 1e9

    @property
    def end_time(self) -> float | None:
        """The last snapshot's log time, s since the epoch."""
        return None if self.end_ns is None else self.end_ns / 1e9

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None else (self.end_ns - self.start_ns) / 1e9

    def relative_s(self, log_time_ns: int) -> float:
        """s from the first snapshot (from the first message of any kind without snapshots)."""
        base = self.start_ns if self.start_ns is not None else min((c.start_ns for c in self.chunks), default=0)
        return (log_time_ns - base) / 1e9

    def to_json(self) -> dict:
        """The REST answer's fields (``GET /api/recordings/{name}/replay`` adds ``active``)."""
        return {"name": self.name, "start_time": self.start_time, "end_time": self.end_time,
                "duration_s": self.duration_s, "snapshots": self.snapshots, "rate_hz": self.rate_hz,
                "chunks": [{"start_s": self.relative_s(c.start_ns), "end_s": self.relative_s(c.end_ns),
                            "messages": c.messages} for c in self.chunks],
                "events": [{"t_s": e.t_s, "kind": e.kind, "message": e.message, "job": e.job} for e in self.events],
                "topics": dict(self.topics), "complete": self.complete, "truncated": self.truncated}


# ============================================================================ reading chunks
def _records(raw: bytes) -> Iterator:
    """The records serialised back to back in ``raw`` (no magic)."""
    stream = io.BytesIO(raw)
    records = StreamReader(stream, skip_magic=True, emit_chunks=True, record_size_limit=max(len(raw), 1)).records
    while stream.tell() < len(raw):
        yield next(records)


def _chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed, its CRC checked (mcap's own decompression)."""
    stream, length = get_chunk_data_stream(chunk, validate_crc=True)
    return stream.read(length)


def _read_chunk(f, chunk: ChunkEntry) -> bytes:
    """The records of the chunk ``chunk`` of the open file ``f``, decompressed, its CRC checked:
    one seek and one read. Raises on a chunk that does not read whole."""
    f.seek(chunk.offset)
    raw = f.read(chunk.length)
    if len(raw) != chunk.length:
        raise EOFError(f"the chunk at {chunk.offset} ends past the end of the file")
    record = next(_records(raw))
    if not isinstance(record, Chunk):
        raise ValueError(f"no chunk at {chunk.offset}")
    return _chunk_data(record)


_RECORD_HEADER = struct.Struct("<BQ")        # opcode, length (MCAP record framing)
_MESSAGE_HEADER = struct.Struct("<HIQQ")     # channel id, sequence, log time, publish time: 22 bytes
_INDEX_HEADER = struct.Struct("<HI")         # a message index: channel id, bytes of its (time, offset) entries


def _walk(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, start, end) of each record in a chunk's records, ``data[start:end]`` its body.
    Messages are only framed here, not copied: a chunk holds every channel's messages and a
    replay wants one channel's."""
    pos, n = 0, len(data)
    while pos + 9 <= n:
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        start = pos + 9
        pos = start + length
        if pos > n:
            raise ValueError("a record runs past the end of its chunk")
        yield opcode, start, pos


def _messages(data: bytes) -> Iterator[tuple[int, int, int, int]]:
    """(channel id, log time ns, data start, data end) of each message in a chunk's records."""
    for opcode, start, end in _walk(data):
        if opcode == Opcode.MESSAGE and end - start >= _MESSAGE_HEADER.size:
            channel_id, _, log_time, _ = _MESSAGE_HEADER.unpack_from(data, start)
            yield channel_id, log_time, start + _MESSAGE_HEADER.size, end


def _chunk_record_length(chunk: Chunk) -> int:
    """Bytes of a chunk record as serialised: opcode, length, then its fields (MCAP spec)."""
    return 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(chunk.compression.encode()) + 8 + len(chunk.data)


def _decode(data: bytes):
    """Decoded JSON, None if not JSON. (A non-finite number, which this console never writes,
    decodes as a float: :func:`finite` replaces it.)"""
    try:
        return json.loads(data)
    except (ValueError, RecursionError):
        return None


def finite(value):
    """``value`` (decoded JSON) with non-finite floats as None, as the wire carries them."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite(v) for v in value]
    return value


class _Builder:
    """The index's parts, gathered chunk by chunk."""

    def __init__(self):
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[Metadata] = []
        self.chunks: list[ChunkEntry] = []
        self.topics: Counter = Counter()
        self.times: list[np.ndarray] = []          # per chunk: its snapshots' log times in file order
        self.events: list[tuple[int, dict]] = []
        self.reusable: dict[tuple[int, int, int, int], tuple[ChunkEntry, np.ndarray]] = {}

    def channel_topic(self, channel_id: int) -> str | None:
        channel = self.channels.get(channel_id)
        return None if channel is None else channel.topic

    def add_opened_chunk(self, entry: ChunkEntry, data: bytes) -> None:
        """A chunk read whole (its records ``data``): its messages counted, its snapshots' times,
        its events."""
        times = []
        count = 0
        per_channel: Counter = Counter()
        for opcode, start, end in _walk(data):
            if opcode == Opcode.MESSAGE and end - start >= _MESSAGE_HEADER.size:
                channel_id, _, log_time, _ = _MESSAGE_HEADER.unpack_from(data, start)
                count += 1
                per_channel[channel_id] += 1
                topic = self.channel_topic(channel_id)
                if topic == SNAPSHOT_TOPIC:
                    times.append(log_time)
                elif topic == EVENT_TOPIC:
                    event = _decode(data[start + _MESSAGE_HEADER.size:end])
                    if isinstance(event, dict):
                        self.events.append((log_time, event))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):       # inside chunks in other writers' files
                stream = ReadDataStream(io.BytesIO(data[start:end]))
                if opcode == Opcode.SCHEMA:
                    schema = Schema.read(stream)
                    self.schemas.setdefault(schema.id, schema)
                else:
                    channel = Channel.read(stream)
                    self.channels.setdefault(channel.id, channel)
        for channel_id, n in per_channel.items():
            self.topics[self.channel_topic(channel_id) or "?"] += n
        self.chunks.append(ChunkEntry(entry.offset, entry.length, entry.start_ns, entry.end_ns, count))
        self.times.append(np.asarray(times, dtype=np.int64))

    def add_indexed_chunk(self, entry: ChunkEntry, indexes: bytes) -> None:
        """A chunk known from its message index records ``indexes`` alone (no events in it): the
        messages each counts, the snapshot channel's (log time, offset) entries read as an array."""
        count = 0
        entries = []
        for opcode, start, end in _walk(indexes):
            if opcode != Opcode.MESSAGE_INDEX or end - start < _INDEX_HEADER.size:
                continue
            channel_id, length = _INDEX_HEADER.unpack_from(indexes, start)
            n = min(length, end - start - _INDEX_HEADER.size) // 16
            count += n
            if n and self.channel_topic(channel_id) == SNAPSHOT_TOPIC:
                entries.append(np.frombuffer(indexes, dtype="<u8", count=2 * n,
                                             offset=start + _INDEX_HEADER.size).reshape(n, 2))
        pairs = np.concatenate(entries) if entries else np.zeros((0, 2), dtype="<u8")
        times = pairs[np.argsort(pairs[:, 1], kind="stable"), 0].astype(np.int64)   # file order: by offset
        self.add_known_chunk(ChunkEntry(entry.offset, entry.length, entry.start_ns, entry.end_ns, count), times)

    def add_known_chunk(self, entry: ChunkEntry, times: np.ndarray) -> None:
        self.chunks.append(entry)
        self.times.append(times)
        self.reusable[_chunk_key(entry)] = (entry, times)

    def finish(self, path: Path, st: os.stat_result, *, complete: bool, truncated: bool,
               topics: dict[str, int] | None) -> ReplayIndex:
        counts = [len(t) for t in self.times]
        times = np.concatenate(self.times) if self.times else np.zeros(0, np.int64)
        chunk_of = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
        slot = (np.arange(len(times), dtype=np.int64) - np.repeat(np.cumsum([0] + counts[:-1]), counts)).astype(
            np.int32) if counts else np.zeros(0, np.int32)
        order = np.argsort(times, kind="stable")
        times, chunk_of, slot = times[order], chunk_of[order], slot[order]
        start_ns = int(times[0]) if len(times) else None
        end_ns = int(times[-1]) if len(times) else None
        rate = None
        if len(times) > 1:
            steps = np.diff(times)
            steps = steps[steps > 0]
            if len(steps):
                rate = 1e9 / float(np.median(steps))
        params, described = None, None
        for meta in self.metadata:
            if meta.name == ROBOT_MODEL_METADATA:
                described = meta.metadata.get("model", described)
                try:
                    params = RobotParams.model_validate_json(meta.metadata["params"])
                except (KeyError, ValueError):
                    params = None
        base = start_ns if start_ns is not None else min((c.start_ns for c in self.chunks), default=0)
        events = []
        for log_time, e in sorted(self.events, key=lambda x: x[0]):
            job = e.get("job")
            wall = e.get("wall_time")
            events.append(ReplayEvent(t_s=(log_time - base) / 1e9, kind=str(e.get("kind", "")),
                                      message=str(e.get("message", "")), job=None if job is None else str(job),
                                      wall_time=float(wall) if isinstance(wall, (int, float)) else None))
        snapshot_ids = frozenset(cid for cid, ch in self.channels.items() if ch.topic == SNAPSHOT_TOPIC)
        schemas = {ch.topic: self.schemas[ch.schema_id].name if ch.schema_id in self.schemas else ""
                   for ch in self.channels.values()}
        counts = dict(self.topics) if topics is None else dict(topics)
        for channel in self.channels.values():          # every channel, also those without messages
            counts.setdefault(channel.topic, 0)
        return ReplayIndex(
            path=path, size=st.st_size, mtime_ns=st.st_mtime_ns, start_ns=start_ns, end_ns=end_ns,
            snapshots=len(times), rate_hz=rate, chunks=tuple(self.chunks), events=tuple(events),
            topics=counts, schemas=schemas, complete=complete,
            truncated=truncated, params=params, robot_model=described, snapshot_times=times,
            snapshot_chunk=chunk_of, snapshot_slot=slot, snapshot_channels=snapshot_ids, inode=st.st_ino,
            reusable=self.reusable)


def _chunk_key(entry: ChunkEntry) -> tuple[int, int, int, int]:
    return entry.offset, entry.length, entry.start_ns, entry.end_ns


def _summary(f) -> list | None:
    """The summary's records as of one read of the file's tail (DataEnd, summary, summary offsets,
    footer, magic), checked as ``is_complete(path, verify=True)`` checks them: the magic, the
    DataEnd before the summary, the summary's CRC. One read, so that a checkpoint being written
    meanwhile (it writes over the tail) gives a tail that fails the checks, never a mix that
    passes. None for a file without a summary; ValueError for a tail that does not verify."""
    size = os.fstat(f.fileno()).st_size
    footer_at = size - _FOOTER_SIZE - len(MAGIC)
    if footer_at < 2 * len(MAGIC):
        raise ValueError("too short for an MCAP file's footer")
    f.seek(footer_at)
    end = f.read(_FOOTER_SIZE + len(MAGIC))
    if end[-len(MAGIC):] != MAGIC:
        raise ValueError("no magic at the end")
    footer = next(_records(end[:-len(MAGIC)]))
    if not isinstance(footer, Footer):
        raise ValueError("no footer")
    if footer.summary_start == 0:
        return None
    tail_at = footer.summary_start - len(_DATA_END)
    if not len(MAGIC) <= tail_at < footer.summary_start <= footer_at:
        raise ValueError("the footer points outside the file")
    f.seek(tail_at)
    tail = f.read(size - tail_at)
    if len(tail) != size - tail_at or tail[-len(end):] != end:
        raise ValueError("the tail changed while it was read")
    if not isinstance(next(_records(tail[:len(_DATA_END)])), DataEnd):
        raise ValueError("no DataEnd before the summary")
    summary = tail[len(_DATA_END):footer_at - tail_at]
    if footer.summary_crc and zlib.crc32(end[:_FOOTER_SIZE - 4], zlib.crc32(summary)) != footer.summary_crc:
        raise ValueError("the summary's CRC does not match")
    return list(_records(summary))


def _from_summary(f, known: dict) -> tuple[_Builder, dict | None] | None:
    """The index's parts from the summary (:func:`_summary`) and the message indexes; None
    without a summary; raises if the summary does not verify or a part it points at does not
    read (the last chunk is read and its CRC checked, as ``is_complete`` does). ``known``: chunks
    indexed before from their message indexes (:attr:`ReplayIndex.reusable`), reused as they
    were (chunks, their message indexes and metadata records are never written over)."""
    records = _summary(f)
    if records is None:
        return None
    b = _Builder()
    chunk_indexes, metadata_indexes, statistics = [], [], None
    for record in records:
        if isinstance(record, Schema):
            b.schemas[record.id] = record
        elif isinstance(record, Channel):
            b.channels[record.id] = record
        elif isinstance(record, ChunkIndex):
            chunk_indexes.append(record)
        elif isinstance(record, MetadataIndex):
            metadata_indexes.append(record)
        elif isinstance(record, Statistics):
            statistics = record
    for mi in metadata_indexes:
        f.seek(mi.offset)
        record = next(_records(f.read(mi.length)))
        if isinstance(record, Metadata):
            b.metadata.append(record)
    event_ids = {cid for cid, ch in b.channels.items() if ch.topic == EVENT_TOPIC}
    chunk_indexes.sort(key=lambda c: c.chunk_start_offset)
    for k, ci in enumerate(chunk_indexes):
        entry = ChunkEntry(ci.chunk_start_offset, ci.chunk_length, ci.message_start_time, ci.message_end_time, 0)
        seen = known.get(_chunk_key(entry))
        opened = not ci.message_index_offsets or event_ids & ci.message_index_offsets.keys()
        if seen is not None and not opened:
            b.add_known_chunk(*seen)
        elif not opened:
            f.seek(ci.chunk_start_offset + ci.chunk_length)
            raw = f.read(ci.message_index_length)
            if len(raw) != ci.message_index_length:
                raise ValueError("a message index runs past the end of the file")
            b.add_indexed_chunk(entry, raw)
        else:                                            # events in it (or no message indexes): opened
            b.add_opened_chunk(entry, _read_chunk(f, entry))
        if k == len(chunk_indexes) - 1 and not opened:
            _read_chunk(f, entry)                        # the last chunk reads whole, with its CRC
    topics = None
    if statistics is not None:
        topics = {}
        for cid, n in statistics.channel_message_counts.items():
            topic = b.channel_topic(cid) or "?"
            topics[topic] = topics.get(topic, 0) + n
    return b, topics


def _sequential(f, size: int) -> _Builder:
    """The index's parts from the data section read in order, up to the first record that does
    not read or chunk whose CRC fails (a torn tail ends the file there)."""
    b = _Builder()
    for record in data_records(f, size, emit_chunks=True):
        if isinstance(record, Schema):
            b.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            b.channels.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            b.metadata.append(record)
        elif isinstance(record, Chunk):
            length = _chunk_record_length(record)
            entry = ChunkEntry(f.tell() - length, length, record.message_start_time, record.message_end_time, 0)
            try:
                b.add_opened_chunk(entry, _chunk_data(record))
            except Exception:  # noqa: BLE001 - CRC, lz4, struct errors: a torn chunk ends the file
                break
    return b


# ============================================================================ the index
_cache: OrderedDict[tuple[str, int, int], ReplayIndex] = OrderedDict()
_cache_lock = threading.Lock()


def _check_magic(path: Path, f) -> None:
    if f.read(len(MAGIC)) != MAGIC:
        raise ReplayError(path.name, "not an MCAP file (it does not start with the MCAP magic)")


def index(path: Path | str) -> ReplayIndex:
    """The :class:`ReplayIndex` of the recording at ``path`` (cached by path, size and mtime).

    FileNotFoundError for no file, IsADirectoryError/PermissionError as ``open`` raises them,
    :class:`ReplayError` for a file that is not MCAP."""
    path = Path(path)
    resolved = str(path.resolve())
    st = os.stat(path)
    with _cache_lock:
        cached = _cache.get((resolved, st.st_size, st.st_mtime_ns))
        if cached is not None:
            _cache.move_to_end((resolved, st.st_size, st.st_mtime_ns))
            return cached
        previous = next((idx for k, idx in reversed(_cache.items()) if k[0] == resolved), None)
    # cached under the size and mtime it was built at: what it holds may be newer than that,
    # never older (a file being recorded only grows: the next call sees another size, builds again)
    built = _build(path, previous)
    with _cache_lock:
        for k in [k for k in _cache if k[0] == resolved]:
            del _cache[k]
        _cache[(resolved, built.size, built.mtime_ns)] = built
        while len(_cache) > CACHE_SIZE:
            _cache.popitem(last=False)
    return built


#: s since a file's last change within which it may be being recorded: a summary that does not
#: verify is then read again (a checkpoint may have been written meanwhile), after 5 to 80 ms
RECENT_S = 5.0
RETRY_DELAYS_S = (0.005, 0.01, 0.02, 0.04, 0.08)


def _build(path: Path, previous: ReplayIndex | None) -> ReplayIndex:
    """The index: from the summary if the file is whole, else read in order. A summary that does
    not verify in a recently changed file (a checkpoint being written over the tail) is read
    again (:data:`RETRY_DELAYS_S`) before the file is read in order as a torn one."""
    with open(path, "rb") as f:
        st = os.fstat(f.fileno())
        # the same file grown since (a recording being written): its chunks on disk are as they were
        same_file = previous is not None and previous.inode == st.st_ino and previous.size <= st.st_size
        known = previous.reusable if same_file else {}
        _check_magic(path, f)
        delays = RETRY_DELAYS_S if time.time() - st.st_mtime < RECENT_S else ()
        parts = False
        for delay in (*delays, None):
            st = os.fstat(f.fileno())
            try:
                parts = _from_summary(f, known)
            except Exception:  # noqa: BLE001 - McapError, CRC, struct, lz4, EOF errors: not whole (yet)
                parts = False
            if parts is not False:
                break
            if delay is not None:
                time.sleep(delay)
        if parts:
            builder, topics = parts
            return builder.finish(path, st, complete=True, truncated=False, topics=topics)
        builder = _sequential(f, st.st_size)        # torn, or without a summary
        return builder.finish(path, st, complete=parts is None, truncated=True, topics=None)


# ============================================================================ frames
def _centres(angles, table, params: RobotParams) -> list | None:
    """O_m1..O_m7 (7 x [x, y, z] m, world frame) of a recorded pose, None for a malformed one;
    a missing reading (null) gives nulls, as the live frame's non-finite values do."""
    try:
        a = np.asarray(angles, dtype=float)
        if a.shape != (N_JOINTS, 2):
            return None
        c = world_joint_centres(np.ascontiguousarray(a), math.nan if table is None else float(table), params)
    except (TypeError, ValueError):
        return None
    return c.tolist() if np.isfinite(c).all() else np.where(np.isfinite(c), c, None).tolist()


def _classes(tensions, window: tuple[float, float]) -> list[str] | None:
    try:
        t = np.asarray(tensions, dtype=float)
    except (TypeError, ValueError):
        return None
    return tension_classes(t, *window) if t.shape == (N_CABLES,) else None


def as_frame(message: dict, t_s: float, params: RobotParams, window: tuple[float, float]) -> dict:
    """A recorded ``/csr/snapshot`` message as a telemetry frame: the joint centres of both poses
    (with ``params``) and the tension classes (``window`` = (T_min, T_max) N) where the message
    has none, and ``t_s``. Changes ``message`` in place and returns it."""
    if message.get("tension_classes") is None:
        message["tension_classes"] = _classes(message.get("measured_tensions"), window)
    for key, angles, table in (("joint_centres_desired", "desired_angles", "table_desired"),
                               ("joint_centres_measured", "measured_angles", "table_measured")):
        if message.get(key) is None:
            message[key] = _centres(message.get(angles), message.get(table), params)
    message["t_s"] = t_s
    return message


def _read_selected(idx: ReplayIndex, selected: np.ndarray) -> Iterator[tuple[int, dict]]:
    """(log time ns, decoded message) of the snapshots ``selected`` (positions in the index's
    time order), chunk by chunk in file order, each chunk's in time order. Only the chunks that
    hold them are read; a chunk that does not read (a damaged chunk under an intact summary:
    its CRC fails) gives none."""
    chunks = idx.snapshot_chunk[selected]
    slots = idx.snapshot_slot[selected]
    order = np.lexsort((slots, chunks))
    chunks, slots = chunks[order], slots[order]
    bounds = np.flatnonzero(np.diff(chunks)) + 1
    with open(idx.path, "rb") as f:
        for group_chunks, group_slots in zip(np.split(chunks, bounds), np.split(slots, bounds)):
            if not len(group_chunks):
                continue
            wanted = set(group_slots.tolist())
            try:
                data = _read_chunk(f, idx.chunks[int(group_chunks[0])])
                out = []
                slot = 0
                for channel_id, log_time, start, end in _messages(data):
                    if channel_id in idx.snapshot_channels:
                        if slot in wanted:
                            message = _decode(data[start:end])
                            if isinstance(message, dict):
                                out.append((log_time, message))
                        slot += 1
            except Exception:  # noqa: BLE001 - CRC, lz4, struct, EOF errors: nothing from this chunk
                continue
            out.sort(key=lambda x: x[0])
            yield from out


def select(idx: ReplayIndex, start_s: float, end_s: float, rate_hz: float | None) -> np.ndarray:
    """Positions (in time order) of the snapshots in [``start_s``, ``end_s``] s from the first:
    every one (``rate_hz`` None), or the one nearest each point of the ``1 / rate_hz`` grid of
    recording time that falls in the window (the grid starts at the first snapshot, so
    consecutive windows decimate alike; a window between two grid points gives its first)."""
    rel = idx.snapshot_times - (idx.start_ns or 0)
    lo = int(np.searchsorted(rel, math.ceil(start_s * 1e9), side="left"))
    hi = int(np.searchsorted(rel, math.floor(end_s * 1e9), side="right"))
    if hi <= lo or rate_hz is None:
        return np.arange(lo, max(lo, hi))
    inside = rel[lo:hi]
    grid = np.arange(math.ceil(start_s * rate_hz), math.floor(end_s * rate_hz) + 1) * (1e9 / rate_hz)
    if not len(grid):
        return np.array([lo])
    right = np.minimum(np.searchsorted(inside, grid), len(inside) - 1)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(inside[left] - grid) <= np.abs(inside[right] - grid), left, right)
    return lo + np.unique(nearest)


def tension_window(params: RobotParams, min_tension: float | None = None,
                   max_tension: float | None = None) -> tuple[float, float]:
    """(T_min, T_max) N: the given ones, else the supervisor's default T_min and the model's T_max."""
    return (SupervisorLimits().min_tension if min_tension is None else min_tension,
            params.max_tension if max_tension is None else max_tension)


def frames(path: Path | str, start_s: float, end_s: float, rate_hz: float | None = 25.0, *,
           params: RobotParams | None = None, min_tension: float | None = None,
           max_tension: float | None = None) -> list[dict]:
    """The snapshots in [``start_s``, ``end_s``] (s from the first snapshot) as telemetry frames
    (:func:`as_frame`), in time order, at most ``rate_hz`` a second of recording time: the one
    nearest each point of the ``1 / rate_hz`` grid (:func:`select`; None: every one).

    The joint centres use the recording's robot model, else ``params`` (else the nominal one);
    the tension classes (T_min, T_max) = ``min_tension``/``max_tension`` N, each by default the
    supervisor's T_min and the model's T_max. A window past the end gives the frames there are
    (maybe none); the window is not limited here (:data:`MAX_WINDOW_S` is the REST route's).
    ValueError for a window or rate that is not one; :class:`ReplayError` for a recording
    without snapshots; the errors of :func:`index`.
    """
    if not (math.isfinite(start_s) and math.isfinite(end_s) and start_s <= end_s):
        raise ValueError(f"the window [{start_s}, {end_s}] s is not one: give finite start_s <= end_s")
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number of frames per second, got {rate_hz}")
    idx = index(path)
    if idx.snapshots == 0:
        raise ReplayError(idx.name, no_snapshots(idx))
    model = idx.params or params or RobotParams()
    window = tension_window(model, min_tension, max_tension)
    out = sorted(_read_selected(idx, select(idx, start_s, end_s, rate_hz)), key=lambda x: x[0])
    return [as_frame(message, (t - idx.start_ns) / 1e9, model, window) for t, message in out]


def iter_snapshots(idx: ReplayIndex) -> Iterator[tuple[float, dict]]:
    """Every snapshot of the recording as (t_s, decoded message), chunk by chunk (one chunk in
    memory at a time), for exports."""
    for t, message in _read_selected(idx, np.arange(idx.snapshots)):
        yield (t - idx.start_ns) / 1e9, message


def no_snapshots(idx: ReplayIndex) -> str:
    """Why a recording has nothing to replay, in words (to follow its name)."""
    what = ", ".join(f"{n} on {topic}" for topic, n in sorted(idx.topics.items()) if n) or "no messages at all"
    cut = " (read up to its last whole chunk: the file is torn)" if idx.truncated else ""
    return f"no {SNAPSHOT_TOPIC} messages to replay ({what}){cut}"
