"""The console's own stalls, and the time it was able to hear: :class:`StallLedger`.

A silence is judged against the time this console was able to hear, as a CANopen master's
heartbeat consumer checks reception against its own timer. The driver's monitor thread sees
its own stall (it ran later than due by more than one of its periods: a full garbage
collection holding the GIL, the process not scheduled); from its last run until the first
SYNC after the stall (at most ``STALL_RESUME_PERIODS`` SYNC periods more) is not counted in
any node's heartbeat silence or TPDO age, so nodes are not blamed for what the console's stall
caused: no SYNC asked for TPDOs, the frames that came were not taken in, and emulated devices
living in this process were stalled with it. A poller that finds the monitor overdue counts
the time since it last ran the same way. A node that really falls silent is still lost after
``heartbeat_timeout_s`` of the console's running time (on the real robot the drives' consumer
of the console's heartbeat, 0x1016, also faults them if the stall outlasts it). The sensor
ages ``read`` reports are counted the same way, and the waits for devices are timed in the
console's running time (:meth:`StallLedger.running_time_since`).

Times are the driver clock's (s) unless named wall (monotonic).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable

import numpy as np

logger = logging.getLogger(__name__)

#: The console's own stalls remembered (the latest ones; older than STALL_MEMORY_S are dropped).
STALL_HISTORY = 32
STALL_MEMORY_S = 60.0
#: A stall of the console lasts until its first SYNC after it, but at most this many SYNC periods.
STALL_RESUME_PERIODS = 5

Stalls = tuple[tuple[float, float], ...]


class StallLedger:
    """The stalls the monitor thread saw, as (start, end) intervals of the driver clock ``now``.

    Nothing is seen until :meth:`start` (a stepped clock: never, so no time is discounted).
    The intervals are replaced whole (a tuple), so readers need no lock; the writers are the
    monitor (:meth:`check_in`) and the SYNC thread (:meth:`sync_sent`).
    """

    def __init__(self, now: Callable[[], float]):
        self._now = now
        self._lock = threading.Lock()
        self.monitor_period = 0.01          # s between two runs of the monitor
        self.due = math.inf                 # driver time by which the monitor runs again
        self._sync_period = 0.0
        self._horizon = 1.0                 # s a stall can matter after it ended
        self._own_sync = False              # a SYNC thread of the driver's ends each stall
        self._warn_above = math.inf
        self.clear()

    def clear(self) -> None:
        """Forget every stall; the monitor is not running."""
        self._stalls: Stalls = ()
        self._open = False                  # the last stall lasts until the next SYNC
        self.due = math.inf

    def start(self, monitor_period: float, sync_period: float, horizon: float, *, own_sync: bool,
              warn_above: float) -> None:
        """The monitor runs every ``monitor_period`` s from now. ``horizon``: how long after its end
        a stall still matters (longer than any timeout); ``own_sync``: the driver's SYNC thread
        sends every SYNC (a stall lasts until its next one); ``warn_above``: stalls longer than
        this are logged as warnings."""
        self.monitor_period = monitor_period
        self._sync_period = sync_period
        self._horizon = horizon
        self._own_sync = own_sync
        self._warn_above = warn_above
        self.due = self._now() + monitor_period

    def check_in(self, due: float) -> float:
        """The monitor runs again, now (returned). Later than ``due`` by more than its period: the
        console itself was stalled, at some time since the monitor last ran (``due`` less a
        period) until now; all of it is the stall (a node's silence since before is still
        counted up to then, so a stall right after another is not mistaken for the nodes')."""
        now = self._now()
        if now - due > self.monitor_period:
            self._note(due - self.monitor_period, now)
        return now

    def _note(self, start: float, end: float) -> None:
        took = end - start
        with self._lock:
            stalls = tuple(s for s in self._stalls if s[1] > end - STALL_MEMORY_S)[-(STALL_HISTORY - 1):]
            if self._open and stalls:
                stalls = self._resumed(stalls, end)
            if stalls and stalls[-1][1] >= start:                 # one stall, not two that overlap
                start = min(start, stalls[-1][0])
                stalls = stalls[:-1]
            self._stalls = stalls + ((start, end),)
            self._open = self._own_sync
        level = logging.WARNING if took > self._warn_above else logging.INFO
        logger.log(level, "CAN: this console was stalled (its own process: e.g. a garbage collection, or "
                   "not scheduled): the monitor, due every %.0f ms, did not run for %.0f ms; node heartbeats "
                   "and TPDOs are not expected meanwhile", self.monitor_period * 1e3, took * 1e3)

    def _resumed(self, stalls: Stalls, now: float) -> Stalls:
        """``stalls`` with the last one, still open, lasting until ``now`` (within its bound)."""
        start, end = stalls[-1]
        return stalls[:-1] + ((start, max(end, min(now, end + STALL_RESUME_PERIODS * self._sync_period))),)

    def sync_sent(self) -> None:
        """The SYNC thread sent a SYNC: a stall noted before it is over."""
        if self._open:
            with self._lock:
                if self._open and self._stalls:
                    self._stalls = self._resumed(self._stalls, self._now())
                self._open = False

    def current(self, now: float, after: float | None = None) -> Stalls:
        """The console's stalls up to ``now``: the last one until the first SYNC after it, and the
        one going on if the monitor is overdue (a poller may run before the monitor that was
        stalled with it has noticed). None at all if the last ended before ``after`` (default:
        the horizon ago): the console has run since for longer than any timeout, so a silence
        from before is too long whatever its stalls, and the common case is cheap."""
        stalls = self._stalls
        if stalls and self._open:
            stalls = self._resumed(stalls, now)
        due = self.due
        if now - due > self.monitor_period:
            start = due - self.monitor_period
            if stalls:
                start = max(start, stalls[-1][1])                  # not twice, should it just be noted
            if start < now:
                stalls = stalls + ((start, now),)
        if not stalls or stalls[-1][1] <= (now - self._horizon if after is None else after):
            return ()
        return stalls

    def silence(self, since, now: float, stalls: Stalls | None = None):
        """Time since ``since`` (a float or an array) that the console was able to hear (its own
        stalls not counted)."""
        stalls = self.current(now) if stalls is None else stalls
        if not stalls:
            return now - since
        if np.ndim(since):
            stalled = np.zeros(np.shape(since))
            for start, end in stalls:
                stalled += np.maximum(min(end, now) - np.maximum(start, since), 0.0)
        else:
            stalled = sum(max(min(end, now) - max(start, since), 0.0) for start, end in stalls)
        return now - since - stalled

    def running_time_since(self, wall0: float) -> float:
        """Seconds since the monotonic time ``wall0`` that the console was running (its stalls not
        counted): what a timeout of waiting for a device is measured in."""
        elapsed = time.monotonic() - wall0
        now = self._now()
        return float(self.silence(now - elapsed, now, self.current(now, after=now - elapsed)))

    def intervals(self) -> list[tuple[float, float]]:
        """The stalls seen (driver clock start, duration s), latest last."""
        return [(start, end - start) for start, end in self._stalls]
