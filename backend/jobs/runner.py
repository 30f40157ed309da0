"""The job queue: jobs run one at a time per lane, in the order they were submitted.

Two lanes, each a thread: ``robot`` (jobs that move the live robot: move-to, executing a tip
path) and ``compute`` (planning and previewing, the batch experiments, which never touch the
live robot). So one job at a time runs on the robot, the rest wait in order; a long experiment
does not hold up a move. Every job has an id, a state (queued, running, succeeded, failed,
cancelled), a progress 0..1, a result and an error; all of it is persisted (:mod:`.store`).

A job's handler (:mod:`.kinds`) gets a :class:`JobContext`: it reports progress, checks for
cancellation, and raises :class:`JobFailed` with an operator's message when it cannot finish.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from typing import Callable

from backend.jobs.model import Job, JobState
from backend.jobs.store import TERMINAL, JobStore


class JobFailed(Exception):
    """The job cannot finish; the message is for the operator."""


class JobCancelled(Exception):
    """Raised inside a handler when the job was cancelled."""


class JobContext:
    """What a running job's handler sees."""

    def __init__(self, runner: "JobRunner", job: Job):
        self.runner = runner
        self.job = job
        self.runtime = runner.runtime
        self.cancelled = threading.Event()
        self.abort_reason: str | None = None
        self._last_write = 0.0
        self.recording: str | None = None

    @property
    def params(self) -> dict:
        return self.job.params

    def progress(self, fraction: float, message: str | None = None, *, force: bool = False) -> None:
        """Report progress 0..1 (written to the database at most 5 times a second)."""
        now = time.monotonic()
        if not force and now - self._last_write < 0.2:
            return
        self._last_write = now
        fields = {"progress": float(min(max(fraction, 0.0), 1.0))}
        if message is not None:
            fields["message"] = message
        self.runner.store.update(self.job.id, **fields)

    def check(self) -> None:
        """Raise JobCancelled / JobFailed if the job was cancelled or aborted."""
        if self.cancelled.is_set():
            if self.abort_reason:
                raise JobFailed(self.abort_reason)
            raise JobCancelled()

    def wait(self, seconds: float) -> None:
        """Sleep up to ``seconds``, waking at once on cancellation (then raise)."""
        self.cancelled.wait(seconds)
        self.check()


Handler = Callable[[JobContext], object]


class JobRunner:
    """Queues and runs jobs; one thread per lane."""

    LANES = ("robot", "compute")

    def __init__(self, runtime, store: JobStore, handlers: dict[str, tuple[str, Handler]],
                 on_start: Callable[[JobContext], None] | None = None,
                 on_end: Callable[[JobContext, JobState, str], None] | None = None):
        self.runtime = runtime
        self.store = store
        self.handlers = handlers                      # kind -> (lane, handler)
        self.on_start = on_start
        self.on_end = on_end
        self._queues = {lane: queue.Queue() for lane in self.LANES}
        self._running: dict[str, JobContext] = {}     # lane -> context
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()

    def start(self) -> None:
        for lane in self.LANES:
            t = threading.Thread(target=self._work, args=(lane,), name=f"jobs-{lane}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, timeout: float = 10.0) -> None:
        """Cancel what runs and what waits, and join the lanes."""
        self._stopping.set()
        with self._lock:
            for ctx in self._running.values():
                ctx.abort_reason = "the server is shutting down"
                ctx.cancelled.set()
        for lane in self.LANES:
            self._queues[lane].put(None)
        for t in self._threads:
            t.join(timeout=timeout)
        self._threads = []
        for job in self.store.list(state=JobState.QUEUED, limit=10_000):
            self.store.update(job.id, state=JobState.CANCELLED, error="the server shut down before it ran",
                              finished=time.time())

    # ------------------------------------------------------------------ API side
    def lane_of(self, kind: str, params: dict) -> str:
        lane, _ = self.handlers[kind]
        return lane(params) if callable(lane) else lane

    def submit(self, kind: str, params: dict, operator: str | None) -> Job:
        if kind not in self.handlers:
            raise KeyError(kind)
        job = self.store.create(kind, params, operator)
        self._queues[self.lane_of(kind, params)].put(job.id)
        return job

    def cancel(self, job_id: str) -> Job | None:
        """Cancel a queued job at once, or ask a running one to stop; a finished job stays as it is."""
        job = self.store.get(job_id)
        if job is None:
            return None
        with self._lock:
            for ctx in self._running.values():
                if ctx.job.id == job_id:
                    ctx.cancelled.set()
                    return self.store.get(job_id)
            if job.state is JobState.QUEUED:
                self.store.update(job_id, state=JobState.CANCELLED, finished=time.time(),
                                  error="cancelled before it ran")
        return self.store.get(job_id)

    def abort_robot_jobs(self, reason: str) -> None:
        """E-stop: fail the running robot job and cancel the queued ones (nothing moves after a reset)."""
        with self._lock:
            ctx = self._running.get("robot")
            if ctx is not None:
                ctx.abort_reason = reason
                ctx.cancelled.set()
        for job in self.store.list(state=JobState.QUEUED, limit=10_000):
            if self.lane_of(job.kind, job.params) == "robot":
                self.store.update(job.id, state=JobState.CANCELLED, error=f"cancelled: {reason}",
                                  finished=time.time())

    def active(self) -> list[str]:
        with self._lock:
            return [ctx.job.id for ctx in self._running.values()]

    def robot_busy(self) -> str | None:
        """Id of the job running on the robot, if any."""
        with self._lock:
            ctx = self._running.get("robot")
            return None if ctx is None else ctx.job.id

    # ------------------------------------------------------------------ lanes
    def _work(self, lane: str) -> None:
        q = self._queues[lane]
        while True:
            job_id = q.get()
            if job_id is None or self._stopping.is_set():
                return
            job = self.store.get(job_id)
            if job is None or job.state is not JobState.QUEUED:
                continue                               # cancelled while it waited
            self._run(lane, job)

    def _run(self, lane: str, job: Job) -> None:
        ctx = JobContext(self, job)
        with self._lock:
            self._running[lane] = ctx
        self.store.update(job.id, state=JobState.RUNNING, started=time.time(), progress=0.0)
        state, error, result, message = JobState.SUCCEEDED, None, None, "done"
        try:
            if self.on_start is not None:
                self.on_start(ctx)
            _, handler = self.handlers[job.kind]
            result = handler(ctx)
        except JobCancelled:
            state, error, message = JobState.CANCELLED, "cancelled", "cancelled"
        except JobFailed as exc:
            state, error, message = JobState.FAILED, str(exc), "failed"
        except Exception as exc:  # noqa: BLE001 - a bug in a handler fails the job, not the lane
            state, error, message = JobState.FAILED, f"internal error: {exc!r}", "failed"
            traceback.print_exc()
        finally:
            with self._lock:
                self._running.pop(lane, None)
        if self.on_end is not None:
            try:
                self.on_end(ctx, state, error or message)
            except Exception:  # noqa: BLE001
                traceback.print_exc()
        fields = dict(state=state, error=error, finished=time.time(), message=message)
        if state is JobState.SUCCEEDED:
            fields["progress"] = 1.0
        if result is not None:
            fields["result"] = result
        self.store.update(job.id, **fields)
