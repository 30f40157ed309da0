"""The recorder: the loop's snapshots and events to the current recording, in a thread of its own."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

from backend.auth import make_private
from backend.recording.channels import EVENT_TOPIC, SNAPSHOT_TOPIC
from backend.recording.integrity import is_complete, repair
from backend.recording.mcap_file import McapFile
from backend.telemetry import snapshot_message
from backend.wire import Event


#: the metadata record naming the controller's robot model: ``model`` (in words) and ``params``
#: (the RobotParams as JSON)
ROBOT_MODEL_METADATA = "robot_model"


class Recorder:
    """Writes the loop's snapshots to the current recording, in its own thread.

    Jobs call :meth:`begin` / :meth:`end`; outside jobs a recording starts when the reference
    starts moving and ends ``motion_idle_s`` after it stopped (``record_motion``).
    """

    def __init__(self, loop, directory: Path, *, rate_hz: float = 100.0, flush_s: float = 0.5,
                 record_motion: bool = True, motion_idle_s: float = 1.5, live=None, robot_params=None):
        """``robot_params``: the controller's robot model, written into every file (metadata
        ``robot_model``) so that a recording says what its corrected readings were corrected by
        (``csr calibrate --from-recording`` turns them back into the raw ones)."""
        self.loop = loop
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.rate_hz = rate_hz
        self.flush_s = flush_s
        self.record_motion = record_motion
        self.motion_idle_s = motion_idle_s
        self.live = live                       # a FoxgloveLive or None
        self.robot_params = robot_params
        self._lock = threading.Lock()
        self._file: McapFile | None = None
        self._name: str | None = None          # the current recording's, set before its file exists
        self._kind: str | None = None          # "job" or "motion"
        self._job: str | None = None
        self._still_since: float | None = None
        self._last_tick = -1
        self._last_state = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cursor: int | None = None        # the snapshot ring's record the recorder has read up to
        self._every = 1                        # ticks between two recorded snapshots
        self.recorded = 0
        self.dropped = 0                       # ring records lost before the recorder read them

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        for path in sorted(self.directory.glob("*.mcap")):
            make_private(path)                                   # files of older versions were 0644
            if not is_complete(path, verify=True):               # a killed server's files are complete
                try:
                    repair(path)
                except Exception:  # noqa: BLE001 - leave an unreadable file as it is
                    pass
        if hasattr(self.loop, "read_since"):               # the loop process's ring: every record, in order
            self._every = max(1, int(round(self.loop.config.rate_hz / self.rate_hz)))
            self._cursor = self.loop.ring.head
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def stats(self) -> dict:
        """Snapshots recorded (files or Foxglove) and ring records lost before the recorder read them."""
        return {"recorded": self.recorded, "dropped": self.dropped}

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            self._close()

    @property
    def current(self) -> str | None:
        """The name of the recording being written (already while its file is being created: the
        file is a complete MCAP file from its first write on, only this tells it is still active)."""
        return self._name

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
        self._name = name
        try:
            self._file = McapFile(self.directory / name, {"kind": kind, **metadata}, flush_s=self.flush_s)
            if self.robot_params is not None:
                self._file.add_metadata(ROBOT_MODEL_METADATA, {
                    "model": self.robot_params.describe(),
                    "params": self.robot_params.model_dump_json(exclude_none=True)})
        except BaseException:
            self._name = None
            raise
        self._kind = kind
        self._still_since = None

    def _close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            finally:
                self._file = None
                self._name = None
                self._kind = None
                self._job = None

    def _event(self, kind: str, message: str, job: str | None) -> None:
        data = Event(kind=kind, message=message, job=job, wall_time=time.time()).model_dump_json().encode()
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
            elif delay < -period:      # a stall: skip the samples it missed, keep the rate from now on
                next_t = time.monotonic()
            # (woken less than a period late: sample now; the next wait is shorter and the rate holds)
            try:
                self._step()
                with self._lock:
                    if self._file is not None:
                        self._file.flush_if_due(self.flush_s)
            except Exception as exc:  # noqa: BLE001 - a full disk must not stop the service
                with self._lock:
                    try:
                        self._close()
                    except Exception:  # noqa: BLE001 - the file stays as its last checkpoint left it
                        pass
                print(f"csr: recording stopped: {exc!r}", flush=True)

    def _step(self) -> None:
        for snap, wall in self._samples():
            self._record(snap, wall)

    def _samples(self):
        """The snapshots to record since the last call, with their publication times: every
        ``every``-th tick from the loop process's ring (its lost records counted in ``dropped``),
        or the newest snapshot of a loop in this process."""
        if self._cursor is None:
            snap = self.loop.snapshot
            if snap is None or snap.tick == self._last_tick:
                return
            self._last_tick = snap.tick
            yield snap, time.time()
            return
        from backend.loophost.ring import snapshot_of

        records, self._cursor, lost = self.loop.read_since(self._cursor)
        self.dropped += lost
        for payload in records:
            tick = int(payload["tick"])
            if tick - self._last_tick < self._every and tick > self._last_tick:
                continue
            self._last_tick = tick
            snap, wall, _ = snapshot_of(payload)
            yield snap, wall

    def _record(self, snap, wall: float) -> None:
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
            data = json.dumps(snapshot_message(snap, wall), separators=(",", ":")).encode()
            stamp = int(wall * 1e9)
            if need_live:
                self.live.log(SNAPSHOT_TOPIC, data, stamp)
            self.recorded += 1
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
