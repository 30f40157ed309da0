"""The recorder: the loop's snapshots and events to the current recording, in a thread of its own,
with the channels of Foxglove's conventions beside them (:mod:`backend.recording.foxglove_messages`)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from backend.auth import make_private
from backend.recording import foxglove_messages as fox
from backend.recording.channels import (ANGLES_TOPIC, CABLES_TOPIC, EVENT_TOPIC, ROBOT_DESCRIPTION_TOPIC, SCENE_TOPIC,
                                        SNAPSHOT_TOPIC, TENSIONS_TOPIC, TF_TOPIC, recording_channels)
from backend.recording.integrity import is_complete, repair
from backend.recording.mcap_file import McapFile
from backend.telemetry import snapshot_json
from backend.wire import Event


#: the metadata record naming the controller's robot model: ``model`` (in words) and ``params``
#: (the RobotParams as JSON)
ROBOT_MODEL_METADATA = "robot_model"
#: Hz: ``/csr/cables`` comes with every ``round(rate_hz / cables_rate_hz)``-th recorded snapshot
#: (the costliest message: 144 points); ``/tf``, ``/csr/angles`` and ``/csr/tensions`` with every one
CABLES_RATE_HZ = 25.0
#: s between the recorder's wake-ups when it reads the loop process's ring (which holds seconds): it
#: records the 4 snapshots since at once. Waking for each one cost the server's recorder thread a
#: third more CPU (0.06-0.09 -> 0.04-0.06 of a CPU at 100 Hz); a live Foxglove viewer gets them up
#: to this much later.
RING_WAKE_S = 0.04


class Recorder:
    """Writes the loop's snapshots to the current recording, in its own thread.

    Jobs call :meth:`begin` / :meth:`end`; outside jobs a recording starts when the reference
    starts moving and ends ``motion_idle_s`` after it stopped (``record_motion``). With the robot
    model, every file (and the live server) also has the channels of Foxglove's conventions:
    ``/robot_description`` once per file, ``/tf``, ``/csr/angles`` and ``/csr/tensions`` with
    every snapshot, ``/csr/cables`` at :data:`CABLES_RATE_HZ`, ``/csr/scene`` (:meth:`set_scene`)
    when it changes and once at the start of a file.
    """

    def __init__(self, loop, directory: Path, *, rate_hz: float = 100.0, flush_s: float = 0.5,
                 record_motion: bool = True, motion_idle_s: float = 1.5, live=None, robot_params=None,
                 foxglove_channels: bool = True, tension_window=None, cables_rate_hz: float = CABLES_RATE_HZ,
                 ring_wake_s: float = RING_WAKE_S):
        """``robot_params``: the controller's robot model, written into every file (metadata
        ``robot_model``) so that a recording says what its corrected readings were corrected by
        (``csr calibrate --from-recording`` turns them back into the raw ones), and the URDF and
        kinematics of the Foxglove channels (``foxglove_channels``; without the model, or False:
        only the snapshot and the events). ``tension_window()``: (T_min, T_max) N of the cables'
        colours (default: the loop's supervisor limits, as the console's). ``ring_wake_s``: from the
        loop process's ring, the recorder wakes this often (s) and records every snapshot since."""
        self.loop = loop
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.rate_hz = rate_hz
        self.ring_wake_s = ring_wake_s
        self.flush_s = flush_s
        self.record_motion = record_motion
        self.motion_idle_s = motion_idle_s
        self.live = live                       # a FoxgloveLive or None
        self.robot_params = robot_params
        self.foxglove_channels = bool(foxglove_channels and robot_params is not None)
        self._channels = recording_channels(self.foxglove_channels)
        self._tension_window = tension_window
        self._cables_every = max(1, int(round(rate_hz / cables_rate_hz)))
        self._cables_due = 0                   # recorded snapshots until the next /csr/cables
        self._scene: tuple | None = None       # (path (N, 3) m or None, [(centre, radius m)]) last set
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
        if self.foxglove_channels and live is not None:
            live.latch(ROBOT_DESCRIPTION_TOPIC, fox.robot_description(robot_params), time.time_ns())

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

    def set_scene(self, path_points=None, obstacles=()) -> None:
        """The scene the robot moves in, for ``/csr/scene``: the tip path ``path_points`` (N, 3) m
        in the world frame (None: none) and the obstacles, each (centre (3,) m, radius m).
        Written now (to the open file and the live server) and at the start of every later file."""
        path = None if path_points is None else np.array(path_points, dtype=float).reshape(-1, 3)
        scene = (path, [(tuple(float(v) for v in c), float(r)) for c, r in obstacles])
        with self._lock:
            self._scene = scene
            try:
                self._write_scene(time.time_ns())
            except Exception as exc:  # noqa: BLE001 - a full disk must not fail the caller's job
                try:
                    self._close()
                except Exception:  # noqa: BLE001 - the file stays as its last checkpoint left it
                    pass
                print(f"csr: recording stopped: {exc!r}", flush=True)

    # ------------------------------------------------------------------ internals (lock held)
    def _open(self, name: str, kind: str, metadata: dict) -> None:
        self._name = name
        try:
            self._file = McapFile(self.directory / name, {"kind": kind, **metadata}, flush_s=self.flush_s,
                                  channels=self._channels)
            if self.robot_params is not None:
                self._file.add_metadata(ROBOT_MODEL_METADATA, {
                    "model": self.robot_params.describe(),
                    "params": self.robot_params.model_dump_json(exclude_none=True)})
            if self.foxglove_channels:
                now = time.time_ns()
                self._file.write(ROBOT_DESCRIPTION_TOPIC, now, fox.robot_description(self.robot_params))
                if self._scene is not None:
                    self._file.write(SCENE_TOPIC, now, fox.scene(*self._scene, now))
        except BaseException:
            if self._file is not None:
                self._file.close()
                self._file = None
            self._name = None
            raise
        self._kind = kind
        self._still_since = None
        self._cables_due = 0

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

    def _write_scene(self, stamp: int) -> None:
        if not self.foxglove_channels or self._scene is None:
            return
        data = fox.scene(*self._scene, stamp)
        if self.live is not None:
            self.live.latch(SCENE_TOPIC, data, stamp)
        if self._file is not None:
            self._file.write(SCENE_TOPIC, stamp, data)

    def tension_window(self) -> tuple[float, float]:
        """(T_min, T_max) N of the cables' colours: ``tension_window()`` if given, else the loop's
        supervisor limits (T_max defaulting to the robot's), else the supervisor's defaults."""
        window = self._tension_window() if self._tension_window is not None else None
        if window is not None:
            return window
        limits = getattr(self.loop, "limits", None)
        if limits is None:
            from backend.control.supervisor import SupervisorLimits

            limits = SupervisorLimits()
        return limits.min_tension, limits.max_tension or self.robot_params.max_tension

    def _record_foxglove(self, snap, stamp: int, live: bool) -> None:
        """The Foxglove channels' messages of one snapshot, to the open file and (``live``) to
        the live server's subscribed channels; each built only if someone takes it."""
        params = self.robot_params
        self._emit(TF_TOPIC, stamp, live, fox.transforms, snap, params, stamp)
        self._emit(ANGLES_TOPIC, stamp, live, fox.angles, snap)
        self._emit(TENSIONS_TOPIC, stamp, live, fox.tensions, snap)
        self._cables_due -= 1
        if self._cables_due <= 0 and self._emit(CABLES_TOPIC, stamp, live, fox.cables, snap, params,
                                                self.tension_window(), stamp):
            self._cables_due = self._cables_every

    def _emit(self, topic: str, stamp: int, live: bool, build, *args) -> bool:
        """``build(*args)`` on ``topic`` if the file is open or a live client subscribes; whether it was."""
        to_live = live and self.live.wants(topic)
        if self._file is None and not to_live:
            return False
        data = build(*args)
        if to_live:
            self.live.log(topic, data, stamp)
        if self._file is not None:
            self._file.write(topic, stamp, data)
        return True

    def _run(self) -> None:
        # from the ring every snapshot since the last wake-up is there: wake less often than the rate
        period = 1.0 / self.rate_hz if self._cursor is None else max(1.0 / self.rate_hz, self.ring_wake_s)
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
            data = snapshot_json(snap, wall)
            stamp = int(wall * 1e9)
            if need_live:
                self.live.log(SNAPSHOT_TOPIC, data, stamp)
            self.recorded += 1
            if self._file is not None:
                self._file.write(SNAPSHOT_TOPIC, stamp, data)
            if self.foxglove_channels:
                self._record_foxglove(snap, stamp, need_live)
            if self._file is None:
                return
            if self._kind == "motion":
                if moving:
                    self._still_since = None
                elif self._still_since is None:
                    self._still_since = now
                elif now - self._still_since >= self.motion_idle_s:
                    self._close()
