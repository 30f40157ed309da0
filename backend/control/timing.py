"""The control loop's own timing: its measured periods and compute times, as statistics
(:class:`~backend.control.snapshot.LoopStats`, in every snapshot) and as the history of the last
ticks (``tick_times``, for ``GET /api/loop/timing``).

Written by the loop thread only, a few array stores per tick; read by others without locks (a
reader may see a tick half recorded, which only shifts a statistic by one sample).
"""

from __future__ import annotations

import numpy as np

from backend.control.snapshot import LoopStats

TICK_HISTORY = 1 << 16          # ticks whose wall-clock times are kept (a minute at 1 kHz)
TICK_TIMES = np.dtype([("wall_time", "<f8"), ("compute", "<f8")])    # what tick_times() returns


class TickTiming:
    """Rings of the last ``window`` tick periods and compute times (s), and the start (wall
    clock, s since the epoch) and compute time of the last :data:`TICK_HISTORY` ticks."""

    def __init__(self, period: float, window: int):
        self.period = period
        self._periods = np.full(window, np.nan)
        self._computes = np.full(window, np.nan)
        self._period_count = 0              # periods written so far (the ring's cursor)
        self._compute_count = 0
        self._last_start: float | None = None
        self._walls = np.zeros(TICK_HISTORY)
        self._tick_computes = np.zeros(TICK_HISTORY)

    def started(self, start: float) -> None:
        """A tick started at ``start`` (the monotonic clock, s): the period since the last one."""
        if self._last_start is not None:
            self._periods[self._period_count % len(self._periods)] = start - self._last_start
            self._period_count += 1
        self._last_start = start

    def computed(self, compute: float) -> None:
        """The tick took ``compute`` s, sense to command."""
        self._computes[self._compute_count % len(self._computes)] = compute
        self._compute_count += 1

    def published(self, tick: int, start_wall: float, compute: float) -> None:
        """Tick number ``tick``, started at ``start_wall`` (s since the epoch), into the history."""
        self._walls[tick % TICK_HISTORY] = start_wall
        self._tick_computes[tick % TICK_HISTORY] = compute

    def history(self, tick: int, ticks: int, since_wall: float) -> np.ndarray:
        """The last ``ticks`` ticks up to number ``tick`` that started at or after ``since_wall``,
        oldest first, as a structured array of :data:`TICK_TIMES`."""
        n = min(ticks, TICK_HISTORY - 1)
        if n <= 0:
            return np.zeros(0, TICK_TIMES)
        idx = np.arange(tick - n + 1, tick + 1) % TICK_HISTORY
        out = np.empty(n, TICK_TIMES)
        out["wall_time"], out["compute"] = self._walls[idx], self._tick_computes[idx]
        return out[out["wall_time"] >= since_wall]

    def stats(self, *, overruns: int, ticks: int, reference_delay: float, sensor_holds: int = 0) -> LoopStats:
        """The statistics of the rings (a sort per ring: tens of microseconds, where
        ``np.quantile`` takes hundreds)."""
        n = min(self._period_count, len(self._periods))
        periods = np.sort(self._periods[:n]) if n else np.full(1, self.period)
        m = min(self._compute_count, len(self._computes))
        computes = np.sort(self._computes[:m]) if m else np.zeros(1)
        jitter = np.sort(np.abs(periods - self.period))
        return LoopStats(period=self.period, period_p50=quantile(periods, 0.5), period_p99=quantile(periods, 0.99),
                         period_max=float(periods[-1]), jitter_p99=quantile(jitter, 0.99),
                         compute_p50=quantile(computes, 0.5), compute_p99=quantile(computes, 0.99),
                         overruns=overruns, ticks=ticks, reference_delay=reference_delay,
                         sensor_holds=sensor_holds)


def quantile(ordered: np.ndarray, q: float) -> float:
    """The ``q`` quantile of sorted values, linearly interpolated (as ``np.quantile``)."""
    x = q * (len(ordered) - 1)
    k = int(x)
    if k + 1 >= len(ordered):
        return float(ordered[-1])
    return float(ordered[k] + (x - k) * (ordered[k + 1] - ordered[k]))
