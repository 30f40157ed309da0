"""The server's side of the loop process: :class:`LoopProcess` starts, watches and stops it, and
offers the control loop's public interface, so that the API, teleoperation, jobs and the 3D
scene use it as they would use a :class:`~backend.control.loop.ControlLoop`.

- **Snapshots** come from the shared ring (:mod:`backend.loophost.ring`): :attr:`snapshot` is
  the newest (decoded once per new record), :meth:`read_since` gives every record after a
  cursor (the recorder), listeners get the newest snapshot at ``follow_hz``, each as soon as
  the loop published it: the loop process rings a doorbell (a pipe) on every tick the follower
  wants and on a change of state, and the follower sleeps on it.
- **Commands** cross a pipe as calls of the loop's methods; a refusal comes back as the same
  exception with the same message (:class:`~backend.control.loop.LoopCommandError`,
  :class:`~backend.control.loop.ReferenceSuperseded`). The e-stop takes the shortest path:
  a counter in the ring's control block that the loop reads before every tick, then the call
  with its reason.
- **Liveness.** A follower thread beats the server's heartbeat into the ring, follows the
  snapshots and waits on the process's sentinel: a dead loop process is noticed within
  milliseconds; :attr:`lost` then says why in plain words and every command is refused with
  that reason (:class:`LoopUnavailable`). :meth:`reset` starts a fresh loop process, which
  restarts from the measured state.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import threading
import time
from dataclasses import replace
from multiprocessing.connection import wait
from typing import Callable

import numpy as np

from backend.control import loop as loop_module
from backend.control.timing import TICK_TIMES
from backend.control.loop import LoopCommandError, LoopConfig, ReferenceSuperseded
from backend.control.snapshot import LoopState, Snapshot
from backend.control.supervisor import SupervisorLimits
from backend.loophost.child import LoopSpec, drain, main as child_main
from backend.loophost.ring import RingTrip, SnapshotRing, Truth, snapshot_of
from model.gains import ControlGains
from model.params import RobotParams

START_TIMEOUT = 120.0        # s for a loop process to report ready (a cold machine compiles kernels)
CALL_TIMEOUT = 30.0          # s for a command to be answered


class LoopUnavailable(LoopCommandError):
    """The loop process is not running (it died, or is starting): commands wait for a reset."""


class LoopProcess:
    """See the module docstring."""

    def __init__(self, spec: LoopSpec, params: RobotParams, config: LoopConfig, *, ring_slots: int = 16384,
                 follow_hz: float = 100.0, on_lost: Callable[[str], None] | None = None):
        self.params = params
        self.config = config
        self.period = 1.0 / config.rate_hz
        self.ring = SnapshotRing.create(ring_slots)
        self.follow_period = 1.0 / follow_hz
        # the doorbell rings every follow period's ticks
        self.spec = replace(spec, ring=self.ring.name, doorbell_every=max(1, round(self.follow_period / self.period)))
        self.on_lost = on_lost
        self._ctx = mp.get_context("spawn")
        self._process: mp.process.BaseProcess | None = None
        self._conn = None
        self._doorbell = None                          # the read end of the loop process's doorbell pipe
        self._call_lock = threading.Lock()
        self._req = 0
        self._listeners: list[Callable[[Snapshot], None]] = []
        self._cache: tuple[int, Snapshot, float, Truth | None] | None = None
        self._cache_lock = threading.Lock()
        self._follower: threading.Thread | None = None
        self._stopping = threading.Event()
        self._tick_cond = threading.Condition()
        self.lost: str | None = "the control loop is starting"
        self.lost_at: float | None = None              # monotonic s when it was noticed dead
        self.noticed_after: float | None = None        # s from its last tick to the notice
        self.started_at: float | None = None
        self.restarts = 0
        self.realtime: dict = {}
        self.pid: int | None = None
        self._gains = None
        self._lost_view: tuple[tuple, Snapshot] | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "LoopProcess":
        self._spawn()
        self._follower = threading.Thread(target=self._follow, name="loop-follower", daemon=True)
        self._follower.start()
        return self

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        bell, bell_child = self._ctx.Pipe(duplex=False)       # read end here, write end there
        last = self.snapshot
        spec = replace(self.spec, first_tick=1 if last is None else last.tick + 1)
        process = self._ctx.Process(target=child_main, args=(spec, child, bell_child), name="csr-loop", daemon=True)
        process.start()
        child.close()
        bell_child.close()
        os.set_blocking(bell.fileno(), False)
        deadline = time.monotonic() + START_TIMEOUT
        while not parent.poll(0.05):
            if not process.is_alive():
                raise RuntimeError(f"the loop process exited at start (code {process.exitcode})")
            if time.monotonic() > deadline:
                process.kill()
                raise RuntimeError(f"the loop process did not start in {START_TIMEOUT:g} s")
        kind, info = parent.recv()
        if kind != "ready":
            process.join(5)
            raise RuntimeError(f"the loop process could not start: {info}")
        old_bell, self._doorbell = self._doorbell, bell
        self._process, self._conn = process, parent
        if old_bell is not None:
            old_bell.close()
        self.pid = info["pid"]
        self.realtime = info["realtime"]
        self.started_at = time.monotonic()
        self.lost = None
        self.lost_at = None

    def stop(self) -> None:
        """Hold, drives off, the loop process ended; the ring released. Safe to call twice."""
        self._stopping.set()
        process = self._process
        if process is not None and process.is_alive():
            try:
                self._call("shutdown", timeout=10.0)
            except Exception:  # noqa: BLE001 - it died meanwhile
                pass
            process.join(10.0)
            if process.is_alive():
                process.kill()
                process.join(5.0)
        if self._follower is not None:
            self._follower.join(2.0)
            self._follower = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._doorbell is not None:
            self._doorbell.close()
            self._doorbell = None
        self.ring.close()
        self.ring.unlink()

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive() and self.lost is None

    # ------------------------------------------------------------------ follower thread
    def _follow(self) -> None:
        """Beat the server's heartbeat, notice the loop process's death, and give the listeners
        each new snapshot the doorbell announces (or, without one, a snapshot each follow period)."""
        last_dispatched = None
        while not self._stopping.is_set():
            self.ring.beat()
            process, bell = self._process, self._doorbell
            if process is not None and self.lost is None:
                waits = [process.sentinel] if bell is None or bell.closed else [process.sentinel, bell]
                ready = wait(waits, timeout=self.follow_period)
                if process.sentinel in ready:
                    self._noticed_death(process)
                elif bell in ready and not drain(bell.fileno()):
                    bell.close()             # the loop process's end closed: it is ending; wait on its sentinel
            else:
                time.sleep(self.follow_period)
            latest = self._latest()
            if latest is None or (latest[0], self.lost) == last_dispatched:
                continue
            last_dispatched = (latest[0], self.lost)
            snap = self._view(latest)
            with self._tick_cond:
                self._tick_cond.notify_all()
            for fn in list(self._listeners):
                try:
                    fn(snap)
                except Exception:  # noqa: BLE001 - a listener's error must not stop the follower
                    pass

    def _noticed_death(self, process) -> None:
        if self._stopping.is_set():
            return
        process.join(0.1)
        code = process.exitcode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        ended = self._exit_report(process.pid) if code == 0 else None
        if ended is not None and ended.get("exit"):
            self.lost = (f"the control loop process ended ({ended['exit']}): it stopped the robot and turned the "
                         f"drives off; reset to start a new one")
        else:
            self.lost = (f"the control loop process died ({how}); the drives brake on their own watchdog; "
                         f"reset to start a new one")
        self.lost_at = time.monotonic()
        last = self.wall_time                      # the last tick it published: it died after that
        self.noticed_after = None if last is None else max(time.time() - last, 0.0)
        if self.on_lost is not None:
            self.on_lost(self.lost)

    def _exit_report(self, pid: int) -> dict | None:
        """The report the loop process ``pid`` wrote as it ended (why, how it left the robot), or
        None: none written, unreadable, or an earlier process's."""
        if not self.spec.report_path:
            return None
        try:
            with open(self.spec.report_path) as f:
                report = json.load(f)
        except (OSError, ValueError):
            return None
        return report if isinstance(report, dict) and report.get("pid") == pid else None

    # ------------------------------------------------------------------ reading
    def _latest(self) -> tuple[int, Snapshot, float, Truth | None] | None:
        head = self.ring.head
        cache = self._cache
        if cache is not None and cache[0] == head:
            return cache
        latest = self.ring.latest()
        if latest is None:
            return None
        if cache is not None and latest[0] <= cache[0]:     # the newest was being written: never go back
            return cache
        snap, wall, truth = snapshot_of(latest[1])
        with self._cache_lock:
            if self._cache is None or self._cache[0] < latest[0]:
                self._cache = (latest[0], snap, wall, truth)
        return latest[0], snap, wall, truth

    @property
    def snapshot(self) -> Snapshot | None:
        """The newest snapshot (None before the first tick). While the loop process is lost, the
        last one it published, ``stopped``, with the reason as a trip (``loop.lost``)."""
        latest = self._latest()
        return None if latest is None else self._view(latest)

    def _view(self, latest: tuple[int, Snapshot, float, Truth | None]) -> Snapshot:
        """The snapshot of a record as readers see it: itself, or while lost the stopped view."""
        lost = self.lost
        if lost is None or self.lost_at is None:
            return latest[1]
        view = self._lost_view
        if view is None or view[0] != (latest[0], lost):
            snap = replace(latest[1], state=LoopState.STOPPED,
                           trips=latest[1].trips + (RingTrip("loop.lost", lost, None),))
            self._lost_view = view = ((latest[0], lost), snap)
        return view[1]

    @property
    def wall_time(self) -> float | None:
        """When the snapshot last read (by :attr:`snapshot` or the follower) was published (s
        since the epoch): the publication time of the snapshot the caller has just been given,
        not of a newer record written meanwhile."""
        cache = self._cache
        if cache is None:
            latest = self._latest()
            return None if latest is None else latest[2]
        return cache[2]

    def truth(self) -> Truth | None:
        """The simulator's true pose at the newest tick (None for hardware)."""
        latest = self._latest()
        return None if latest is None else latest[3]

    @property
    def state(self):
        snap = self.snapshot
        return None if snap is None else snap.state

    @property
    def tensioning(self) -> bool:
        snap = self.snapshot
        return snap is not None and snap.tensioning

    def add_listener(self, fn: Callable[[Snapshot], None]) -> None:
        """Call ``fn(snapshot)`` from the follower thread with the newest snapshot, ``follow_hz``
        times a second at most (every record: :meth:`read_since`)."""
        self._listeners.append(fn)

    def read_since(self, cursor: int, limit: int | None = None):
        """Every record after ``cursor``: (payloads, new cursor, records lost to this reader)."""
        return self.ring.read_since(cursor, limit)

    def wait_for_tick(self, after: int, timeout: float = 1.0) -> Snapshot | None:
        deadline = time.monotonic() + timeout
        snap = self.snapshot
        while (snap is None or snap.tick <= after) and time.monotonic() < deadline:
            with self._tick_cond:
                self._tick_cond.wait(min(self.follow_period, max(deadline - time.monotonic(), 0.0)))
            snap = self.snapshot
        return snap

    def tick_times(self, seconds: float) -> np.ndarray:
        """The ticks of the last ``seconds``, oldest first (``wall_time``, ``compute``; s), as
        :meth:`ControlLoop.tick_times <backend.control.loop.ControlLoop.tick_times>`."""
        t = self.ring.tick_times(int(seconds / self.period) + 2)
        out = np.empty(len(t), TICK_TIMES)
        out["wall_time"], out["compute"] = t["wall_time"], t["compute"]
        return out[out["wall_time"] >= time.time() - seconds]

    # ------------------------------------------------------------------ commands
    def _call(self, method: str, *args, timeout: float = CALL_TIMEOUT, **kwargs):
        if method != "shutdown" and self.lost is not None:
            raise LoopUnavailable(f"cannot {method.replace('_', ' ')}: {self.lost}")
        with self._call_lock:
            conn = self._conn
            if conn is None:
                raise LoopUnavailable(f"cannot {method.replace('_', ' ')}: the control loop process is not running")
            self._req += 1
            req = self._req
            try:
                conn.send((req, method, args, kwargs))
                deadline = time.monotonic() + timeout
                while not conn.poll(0.05):
                    if self._process is None or not self._process.is_alive() or time.monotonic() > deadline:
                        raise LoopUnavailable(f"cannot {method.replace('_', ' ')}: the control loop process "
                                              f"does not answer")
                reply = conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                raise LoopUnavailable(f"cannot {method.replace('_', ' ')}: the control loop process is gone") from None
        if reply[0] != req:
            raise LoopUnavailable(f"the loop process answered request {reply[0]} for {req}")
        if reply[1] == "ok":
            return reply[2]
        kind, message = reply[2], reply[3]
        error = {"ReferenceSuperseded": ReferenceSuperseded, "LoopCommandError": LoopCommandError}.get(kind)
        if error is None:
            error = getattr(loop_module, kind, None) if kind.endswith("Error") else None
        raise (error if isinstance(error, type) and issubclass(error, Exception) else LoopCommandError)(message)

    def set_mode(self, mode) -> None:
        self._call("set_mode", getattr(mode, "value", mode))

    def set_gains(self, gains: ControlGains) -> None:
        """Set the loop's gains; a new loop process after a reset starts with them too."""
        self._call("set_gains", gains)
        self._gains = gains
        self.spec = replace(self.spec, loop_config={**self.spec.loop_config, "gains": gains.model_dump(mode="json")})

    def set_payload(self, payload) -> RobotParams:
        """Declare the payload (see ``ControlLoop.set_payload``); a new loop process after a
        reset starts with it too."""
        self.params = self._call("set_payload", payload)
        self.spec = replace(self.spec, payload_declared=True,
                            payload=None if payload is None else payload.model_dump(mode="json"))
        return self.params

    @property
    def gains(self) -> ControlGains:
        if self._gains is None or self.lost is None:
            try:
                self._gains = self._call("gains")
            except LoopUnavailable:
                if self._gains is None:
                    self._gains = self.config.start_gains
        return self._gains

    @property
    def limits(self) -> SupervisorLimits:
        return self.config.supervisor

    @property
    def last_reference_id(self) -> int:
        return self._call("last_reference_id")

    def set_joint_target(self, angles, table: float | None = None) -> int:
        return self._call("set_joint_target", np.asarray(angles, dtype=float), table)

    def run_trajectory(self, times, angles, table, *, supersedes: int | None = None,
                       start_at: float | None = None) -> int:
        return self._call("run_trajectory", np.asarray(times, dtype=float), np.asarray(angles, dtype=float),
                          np.asarray(table, dtype=float), supersedes=supersedes, start_at=start_at)

    def hold(self, *, supersedes: int | None = None) -> int:
        return self._call("hold", supersedes=supersedes)

    def request_estop(self) -> None:
        """Drives off at the loop's next tick: a counter in shared memory, no message, no lock."""
        self.ring.request_estop()

    def explain_estop(self, reason: str) -> None:
        self._call("explain_estop", reason)

    def reset(self) -> None:
        """Clear a stop; if the loop process is gone, start a new one (from the measured state)."""
        if self.lost is not None and not self._stopping.is_set():
            with self._call_lock:
                if self._conn is not None:
                    self._conn.close()
                    self._conn = None
                try:
                    self._spawn()
                except RuntimeError as exc:
                    raise LoopUnavailable(f"cannot reset: a new control loop process did not start ({exc})") from None
                self.restarts += 1
            return
        self._call("reset")

    def trip(self, code: str, message: str) -> None:
        self._call("trip", code, message)

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        """For /api/health and /api/state: alive, pid, why it is not, restarts, real-time settings."""
        return {"alive": self.alive, "pid": self.pid, "lost": self.lost, "restarts": self.restarts,
                "lost_at": self.lost_at, "noticed_after_s": self.noticed_after, "realtime": self.realtime}


