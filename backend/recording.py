"""Recordings: the loop's telemetry written to MCAP files that Foxglove and PlotJuggler read.

Every job and every stretch of motion outside jobs gets its own file in
``data_dir/recordings``: ``job-<id>-<time>.mcap`` or ``motion-<time>.mcap``. Channels are JSON
with JSON-schema schemas (Foxglove's ``json`` / ``jsonschema`` encodings):

- ``/csr/snapshot`` (schema ``csr.Snapshot``): the loop's snapshot, at ``recording_rate_hz``;
- ``/csr/events`` (schema ``csr.Event``): job starts and ends, state changes, trips.

Crash safety: nothing is buffered in the process beyond the open chunk, and the writer is
flushed (the chunk closed and handed to the kernel in one ``os.write``) at least every
``recording_flush_s``, so a server killed with
SIGKILL leaves the header and every complete chunk up to the last flush: all but the last
fraction of a second. Such a file lacks its summary; :func:`read_messages` reads it anyway and
:func:`repair` (run at the next start) rewrites it complete.

The same channels are published live on a Foxglove WebSocket server when one is given.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Iterator

from mcap.stream_reader import StreamReader
from mcap.records import Channel, Footer, Message, Schema
from mcap.writer import CompressionType, Writer

from backend.api.schemas import Snapshot as SnapshotSchema
from backend.telemetry import snapshot_message

MAGIC = b"\x89MCAP0\r\n"
SNAPSHOT_TOPIC = "/csr/snapshot"
EVENT_TOPIC = "/csr/events"
EVENT_SCHEMA = {
    "type": "object", "title": "csr.Event",
    "properties": {"kind": {"type": "string"}, "message": {"type": "string"},
                   "job": {"type": ["string", "null"]}, "wall_time": {"type": "number"}},
}


def channel_schemas() -> dict[str, tuple[str, dict]]:
    """topic -> (schema name, JSON schema) of every channel."""
    return {SNAPSHOT_TOPIC: ("csr.Snapshot", SnapshotSchema.model_json_schema()),
            EVENT_TOPIC: ("csr.Event", EVENT_SCHEMA)}


class _DirectFile:
    """A file whose every ``write`` is one ``os.write`` of whole records (no user-space buffer):
    what the writer has flushed is in the kernel, whatever happens to the process next."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class McapFile:
    """One recording being written; not thread-safe (the :class:`Recorder` serialises calls)."""

    def __init__(self, path: Path, metadata: dict[str, str]):
        self.path = path
        self._file = _DirectFile(path)
        self._writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.LZ4)
        self._writer.start(profile="", library="csr-console")
        self._channels: dict[str, int] = {}
        for topic, (name, schema) in channel_schemas().items():
            sid = self._writer.register_schema(name=name, encoding="jsonschema",
                                               data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=sid)
        self._writer.add_metadata("csr", {k: str(v) for k, v in metadata.items()})
        self._writer.flush()
        self._last_flush = time.monotonic()
        self.messages = 0

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self._writer.add_message(self._channels[topic], log_time_ns, data, log_time_ns, sequence=self.messages)
        self.messages += 1

    def flush_if_due(self, every: float) -> None:
        if time.monotonic() - self._last_flush >= every:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._file.close()


def is_complete(path: Path) -> bool:
    """True when the file ends with the MCAP footer magic (it was closed properly)."""
    try:
        size = path.stat().st_size
        if size < 2 * len(MAGIC):
            return False
        with open(path, "rb") as f:
            f.seek(size - len(MAGIC))
            return f.read() == MAGIC
    except OSError:
        return False


def read_messages(path: Path) -> Iterator[tuple[str, int, dict]]:
    """Every readable message of a recording as (topic, log_time ns, decoded JSON), in file order.

    Reads a complete file and also one cut short by a crash (up to its last whole record).
    """
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    yield topics.get(record.channel_id, "?"), record.log_time, json.loads(record.data)
                elif isinstance(record, Footer):
                    break
        except Exception:  # noqa: BLE001 - McapError, struct.error, EOF...: a torn tail ends the file
            return


def repair(path: Path) -> int:
    """Rewrite an incomplete recording as a complete one (with summary); returns its message count."""
    messages = list(read_messages(path))
    tmp = path.with_suffix(".repairing")
    out = McapFile(tmp, {"repaired_from": path.name})
    for topic, log_time, data in messages:
        if topic in out._channels:
            out.write(topic, log_time, json.dumps(data, separators=(",", ":")).encode())
    out.close()
    os.replace(tmp, path)
    return len(messages)


class Recorder:
    """Writes the loop's snapshots to the current recording, in its own thread.

    Jobs call :meth:`begin` / :meth:`end`; outside jobs a recording starts when the reference
    starts moving and ends ``motion_idle_s`` after it stopped (``record_motion``).
    """

    def __init__(self, loop, directory: Path, *, rate_hz: float = 100.0, flush_s: float = 0.5,
                 record_motion: bool = True, motion_idle_s: float = 1.5, live=None):
        self.loop = loop
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.rate_hz = rate_hz
        self.flush_s = flush_s
        self.record_motion = record_motion
        self.motion_idle_s = motion_idle_s
        self.live = live                       # a FoxgloveLive or None
        self._lock = threading.Lock()
        self._file: McapFile | None = None
        self._kind: str | None = None          # "job" or "motion"
        self._job: str | None = None
        self._still_since: float | None = None
        self._last_tick = -1
        self._last_state = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        for path in sorted(self.directory.glob("*.mcap")):
            if not is_complete(path):
                try:
                    repair(path)
                except Exception:  # noqa: BLE001 - leave an unreadable file as it is
                    pass
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            self._close()

    @property
    def current(self) -> str | None:
        f = self._file
        return None if f is None else f.path.name

    def begin(self, job_id: str, metadata: dict) -> str:
        """Start the recording of job ``job_id`` (closing a motion recording); returns its name."""
        with self._lock:
            self._close()
            stamp = time.strftime("%Y%m%d-%H%M%S")
            name = f"job-{job_id}-{stamp}.mcap"
            self._open(name, "job", {"job": job_id, **metadata})
            self._job = job_id
            self._event("job.start", f"job {job_id} started", job_id)
            return name

    def end(self, job_id: str, message: str) -> None:
        with self._lock:
            if self._kind == "job" and self._job == job_id:
                self._event("job.end", message, job_id)
                self._close()

    def event(self, kind: str, message: str) -> None:
        with self._lock:
            self._event(kind, message, self._job)

    # ------------------------------------------------------------------ internals (lock held)
    def _open(self, name: str, kind: str, metadata: dict) -> None:
        self._file = McapFile(self.directory / name, {"kind": kind, **metadata})
        self._kind = kind
        self._still_since = None

    def _close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            finally:
                self._file = None
                self._kind = None
                self._job = None

    def _event(self, kind: str, message: str, job: str | None) -> None:
        data = json.dumps({"kind": kind, "message": message, "job": job, "wall_time": time.time()}).encode()
        now = time.time_ns()
        if self._file is not None:
            self._file.write(EVENT_TOPIC, now, data)
        if self.live is not None:
            self.live.log(EVENT_TOPIC, data, now)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()
            try:
                self._step()
            except Exception as exc:  # noqa: BLE001 - a full disk must not stop the service
                with self._lock:
                    self._close()
                print(f"csr: recording stopped: {exc!r}", flush=True)

    def _step(self) -> None:
        snap = self.loop.snapshot
        if snap is None or snap.tick == self._last_tick:
            return
        self._last_tick = snap.tick
        now = time.monotonic()
        with self._lock:
            moving = not snap.reference_done
            if self._file is None and self.record_motion and moving:
                self._open(f"motion-{time.strftime('%Y%m%d-%H%M%S')}-{snap.tick}.mcap", "motion", {})
            if self._last_state is not None and snap.state != self._last_state:
                self._event("state", f"loop state {self._last_state.value} -> {snap.state.value}", self._job)
            self._last_state = snap.state
            need_live = self.live is not None and self.live.active
            if self._file is None and not need_live:
                return
            wall = time.time()
            data = json.dumps(snapshot_message(snap, wall), separators=(",", ":")).encode()
            stamp = int(wall * 1e9)
            if need_live:
                self.live.log(SNAPSHOT_TOPIC, data, stamp)
            if self._file is None:
                return
            self._file.write(SNAPSHOT_TOPIC, stamp, data)
            if self._kind == "motion":
                if moving:
                    self._still_since = None
                elif self._still_since is None:
                    self._still_since = now
                elif now - self._still_since >= self.motion_idle_s:
                    self._close()
                    return
            self._file.flush_if_due(self.flush_s)


class FoxgloveLive:
    """The recording channels served live on a Foxglove WebSocket (``foxglove-sdk``).

    Foxglove (or PlotJuggler's Foxglove bridge client) connects to ``ws://host:port``; messages
    are only encoded while someone subscribes.
    """

    def __init__(self, host: str, port: int):
        import foxglove

        self._context = foxglove.Context()
        self.server = foxglove.start_server(name="csr-console", host=host, port=port, context=self._context)
        self.port = self.server.port
        self._channels = {}
        for topic, (name, schema) in channel_schemas().items():
            self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
                message_encoding="json", context=self._context)

    @property
    def active(self) -> bool:
        return any(ch.has_sinks() for ch in self._channels.values())

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is not None and channel.has_sinks():
            channel.log(data, log_time=log_time_ns)

    def stop(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self.server.stop()
