"""What both teleoperation modes share: one session at a time, kept alive by its operator's updates
and streamed to the control loop by a worker thread, with the server-side deadman.

:class:`DeadmanStream` is the base of :class:`backend.teleop.Teleop` (the tip) and
:class:`backend.teleop_follow.FollowTeleop` (follow-the-leader). A subclass keeps its session in
``_session`` (any object with ``owner``, ``last_update`` and ``reference_id``) and provides
:meth:`end`, :meth:`_due` (should the worker post now) and :meth:`_post` (post the next motion,
with ``_post_lock`` held). The worker ends a session (:meth:`_watch`) when its updates stop for
``timeout`` s (stopping the robot), when the loop stops or leaves RUNNING, when a job starts on
the robot, or when another command replaces the session's reference (the robot then does what
that command says).
"""

from __future__ import annotations

import threading
import time

from backend.control.loop import ReferenceSuperseded
from backend.control.snapshot import LoopState

DEADMAN_TIMEOUT = 0.3     # s without an update before the robot stops
TAKEN_OVER = "another command took over the robot"


class TeleopRefused(Exception):
    """Teleoperation cannot start or go on now; ``status`` is the HTTP status to answer."""

    def __init__(self, message: str, status: int = 409):
        super().__init__(message)
        self.status = status


def check_can_teleoperate(runtime):
    """The latest snapshot if the robot can be teleoperated now, else :class:`TeleopRefused`:
    the loop not running (503) or not RUNNING, tensioning up, or a job on the robot (409)."""
    loop = runtime.loop
    if loop is None or loop.snapshot is None:
        raise TeleopRefused("the control loop is not running", 503)
    snap = loop.snapshot
    if snap.state is not LoopState.RUNNING:
        raise TeleopRefused(f"cannot teleoperate: the control loop is {snap.state.value}; reset it first")
    if loop.tensioning:
        raise TeleopRefused("cannot teleoperate yet: the cables are tensioning up")
    busy = runtime.jobs.robot_busy() if runtime.jobs is not None else None
    if busy is not None:
        raise TeleopRefused(f"cannot teleoperate: job {busy} is running on the robot")
    return snap


_CREATE_LOCK = threading.Lock()


def created_once(runtime, attribute: str, factory):
    """``runtime.<attribute>``, made by ``factory(runtime)`` on first use (once, whichever thread asks)."""
    value = getattr(runtime, attribute, None)
    if value is None:
        with _CREATE_LOCK:
            value = getattr(runtime, attribute, None)
            if value is None:
                value = factory(runtime)
                setattr(runtime, attribute, value)
    return value


class DeadmanStream:
    """See the module docstring. ``rate_hz``: how often the worker may post a motion."""

    name = "teleoperation"     # for the log and the worker thread
    polls_per_period = 2       # how often a period the worker looks

    def __init__(self, runtime, timeout: float = DEADMAN_TIMEOUT, rate_hz: float = 25.0):
        self.runtime = runtime
        self.timeout = float(timeout)
        self.period = 1.0 / rate_hz
        self._lock = threading.RLock()
        # held while a motion is computed and posted: an end waits for the one in flight, so that
        # what it does supersedes the session's last reference, never one posted just after it
        self._post_lock = threading.Lock()
        self._session = None
        self._thread: threading.Thread | None = None
        self._closed = False
        self.last_end: dict | None = None       # {"reason", "time", "owner", ...} of the last session

    @property
    def loop(self):
        return self.runtime.loop

    @property
    def active_owner(self) -> str | None:
        session = self._session
        return None if session is None else session.owner

    # ------------------------------------------------------------------ to be provided
    def end(self, reason: str, *, owner: str | None = None, stop: bool = True) -> bool:
        raise NotImplementedError

    def _due(self, session) -> bool:
        raise NotImplementedError

    def _post(self, session) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ shared
    def _start_worker(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._work, name=self.name, daemon=True)
            self._thread.start()

    def _log_end(self, reason: str) -> None:
        recorder = self.runtime.recorder
        if recorder is not None:
            try:
                recorder.event("teleop", f"{self.name} ended: {reason}")
            except Exception:  # noqa: BLE001 - the recorder is stopping: nothing to log to
                pass

    def disconnected(self, owner: str) -> None:
        """The client ``owner`` went away: its session ends, the robot stops."""
        self.end("the client disconnected", owner=owner)

    def close(self) -> None:
        """End the session and refuse new ones (the service stops)."""
        with self._lock:
            self._closed = True
        self.end("the service is stopping")
        thread = self._thread
        if thread is not None:
            thread.join(timeout=2.0)

    def _watch(self, session) -> tuple[str | None, bool]:
        """Why the session must end now (reason, stop the robot) or (None, False)."""
        if time.monotonic() - session.last_update > self.timeout:
            return f"deadman: no update for {self.timeout:g} s", True
        loop = self.loop
        snap = None if loop is None else loop.snapshot
        if snap is None:
            return "the control loop stopped", False
        if snap.state is not LoopState.RUNNING:
            return f"the control loop is {snap.state.value}", False
        busy = self.runtime.jobs.robot_busy() if self.runtime.jobs is not None else None
        if busy is not None:
            return f"job {busy} started on the robot", False
        if session.reference_id is not None and loop.last_reference_id > session.reference_id:
            return TAKEN_OVER, False                 # another command's reference: applied or queued
        return None, False

    def _work(self) -> None:
        while True:
            time.sleep(self.period / self.polls_per_period)
            with self._lock:
                session = self._session
                if session is None:
                    if self._thread is threading.current_thread():
                        self._thread = None
                    return
            reason, stop = self._watch(session)
            if reason is not None:
                self.end(reason, owner=session.owner, stop=stop)
                continue
            if not self._due(session):
                continue
            ended = None
            with self._post_lock:
                if self._session is not session:     # ended meanwhile: it posts nothing more
                    continue
                try:
                    self._post(session)
                except ReferenceSuperseded:
                    ended = (TAKEN_OVER, False)
                except Exception as exc:  # noqa: BLE001 - a refused motion ends the session safely
                    ended = (f"the loop refused the motion: {exc}", True)
            if ended is not None:                     # (end takes the post lock itself)
                self.end(ended[0], owner=session.owner, stop=ended[1])
