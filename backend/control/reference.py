"""References for the control loop: where the joints and the table should be at each tick.

Two sources, one interface (:meth:`sample(t)` -> :class:`ReferenceSample`):

- :class:`SetpointMove`: an operator's joint target reached by a smooth, synchronised,
  limited move from the current reference (all joints start and arrive together; a minimum-
  jerk profile scaled so that no joint exceeds its rate or acceleration limit). A setpoint
  never steps the motors.
- :class:`TrajectoryReference`: a time-parameterised joint trajectory with table positions
  (from the tip-following planner), interpolated at tick times.

Both hold their final point when they end. Angles (6, 2) rad, table m, times s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.profiles import min_jerk, min_jerk_duration


@dataclass(frozen=True)
class ReferenceSample:
    """Desired state at one instant: angles, rates, accelerations (6, 2); table position (m)."""

    angles: np.ndarray
    rates: np.ndarray
    accels: np.ndarray
    table: float
    table_rate: float = 0.0
    done: bool = False


def synchronised_duration(start: np.ndarray, goal: np.ndarray, max_rate: float, max_accel: float,
                          start_table: float = 0.0, goal_table: float = 0.0, table_rate: float = 0.05,
                          table_accel: float = 0.2) -> float:
    """Shortest duration (s) of a minimum-jerk move within the rate and acceleration limits."""
    dist = float(np.abs(np.asarray(goal) - np.asarray(start)).max(initial=0.0))
    table = abs(goal_table - start_table)
    return max(min_jerk_duration(dist, max_rate, max_accel), min_jerk_duration(table, table_rate, table_accel))


class SetpointMove:
    """Minimum-jerk move from ``start`` to ``goal`` (6, 2) rad beginning at time ``t0`` (s)."""

    def __init__(self, start: np.ndarray, goal: np.ndarray, t0: float, *, max_rate: float, max_accel: float,
                 start_table: float = 0.0, goal_table: float | None = None, table_rate: float = 0.05,
                 table_accel: float = 0.2, min_duration: float = 0.0):
        self.start = np.array(start, dtype=float)
        self.goal = np.array(goal, dtype=float)
        self.start_table = float(start_table)
        self.goal_table = float(start_table if goal_table is None else goal_table)
        self.t0 = float(t0)
        self.duration = max(min_duration, synchronised_duration(self.start, self.goal, max_rate, max_accel,
                                                                self.start_table, self.goal_table, table_rate,
                                                                table_accel))

    @property
    def end_time(self) -> float:
        return self.t0 + self.duration

    def sample(self, t: float) -> ReferenceSample:
        if self.duration <= 0.0:
            z = np.zeros_like(self.goal)
            return ReferenceSample(self.goal.copy(), z, z.copy(), self.goal_table, 0.0, True)
        s, ds, dds = min_jerk((t - self.t0) / self.duration)
        delta = self.goal - self.start
        dt = self.goal_table - self.start_table
        return ReferenceSample(self.start + s * delta, delta * ds / self.duration,
                               delta * dds / self.duration**2, self.start_table + s * dt,
                               dt * ds / self.duration, t >= self.end_time)


class TrajectoryReference:
    """A sampled trajectory: ``times`` (N,) s from its start, ``angles`` (N, 6, 2), ``table`` (N,)."""

    def __init__(self, times: np.ndarray, angles: np.ndarray, table: np.ndarray, t0: float):
        times = np.asarray(times, dtype=float)
        angles = np.asarray(angles, dtype=float)
        table = np.asarray(table, dtype=float)
        if times.ndim != 1 or len(times) < 2 or np.any(np.diff(times) <= 0):
            raise ValueError("trajectory times must be a strictly increasing sequence of at least 2 values")
        if angles.shape != (len(times), 6, 2) or table.shape != (len(times),):
            raise ValueError(f"trajectory shapes: times {times.shape}, angles {angles.shape} (want (N, 6, 2)), "
                             f"table {table.shape} (want (N,))")
        if not (np.all(np.isfinite(angles)) and np.all(np.isfinite(table))):
            raise ValueError("trajectory contains non-finite values")
        self.times = times - times[0]
        self.angles = angles
        self.table = table
        self.t0 = float(t0)
        flat = angles.reshape(len(times), 12)
        self._rates = np.gradient(flat, self.times, axis=0)
        self._accels = np.gradient(self._rates, self.times, axis=0)
        self._table_rates = np.gradient(table, self.times)

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    @property
    def end_time(self) -> float:
        return self.t0 + self.duration

    def sample(self, t: float) -> ReferenceSample:
        local = t - self.t0
        if local >= self.times[-1]:
            z = np.zeros((6, 2))
            return ReferenceSample(self.angles[-1].copy(), z, z.copy(), float(self.table[-1]), 0.0, True)
        local = max(local, 0.0)
        k = int(np.searchsorted(self.times, local, side="right") - 1)
        k = min(max(k, 0), len(self.times) - 2)
        w = (local - self.times[k]) / (self.times[k + 1] - self.times[k])
        angles = (1 - w) * self.angles[k] + w * self.angles[k + 1]
        rates = ((1 - w) * self._rates[k] + w * self._rates[k + 1]).reshape(6, 2)
        accels = ((1 - w) * self._accels[k] + w * self._accels[k + 1]).reshape(6, 2)
        table = (1 - w) * self.table[k] + w * self.table[k + 1]
        table_rate = (1 - w) * self._table_rates[k] + w * self._table_rates[k + 1]
        return ReferenceSample(angles, rates, accels, float(table), float(table_rate), False)


class HoldReference:
    """Stand still at ``angles`` (6, 2) and ``table``."""

    def __init__(self, angles: np.ndarray, table: float):
        self.angles = np.array(angles, dtype=float)
        self.table = float(table)
        self.end_time = -np.inf

    def sample(self, t: float) -> ReferenceSample:
        z = np.zeros((6, 2))
        return ReferenceSample(self.angles.copy(), z, z.copy(), self.table, 0.0, True)
