"""What the control loop publishes every tick: an immutable snapshot readers take without locks."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class LoopState(str, Enum):
    IDLE = "idle"                        # not started, or the driver is inactive
    RUNNING = "running"
    PROTECTIVE_STOP = "protective_stop"  # holding the pose after a trip; reset to resume
    ESTOP = "estop"                      # latched emergency stop; reset to resume
    STOPPED = "stopped"                  # the loop has ended


@dataclass(frozen=True)
class LoopStats:
    """Timing of the loop: nominal period and the measured ones (s)."""

    period: float
    period_p50: float = 0.0
    period_p99: float = 0.0
    period_max: float = 0.0
    jitter_p99: float = 0.0          # p99 of |measured period - nominal|
    compute_p50: float = 0.0         # time spent inside a tick
    compute_p99: float = 0.0
    overruns: int = 0                # ticks that started more than a period late
    ticks: int = 0
    reference_delay: float = 0.0     # s the references lag the loop clock by (stalls, since the last restart)
    sensor_holds: int = 0            # ticks the loop held its command on a frame too old to act on


@dataclass(frozen=True)
class Snapshot:
    """The loop's state after one tick. Arrays are read-only; SI units.

    angles: (6, 2) rad; tensions and lengths: (18,) N and m; table: m.
    """

    tick: int
    time: float
    state: LoopState
    mode: str
    desired_angles: np.ndarray
    measured_angles: np.ndarray
    desired_tensions: np.ndarray
    measured_tensions: np.ndarray
    theory_lengths: np.ndarray
    measured_distances: np.ndarray
    motor_command: np.ndarray
    motor_positions: np.ndarray
    table_desired: float
    table_measured: float
    reference_done: bool
    reference_id: int = 0          # id returned by the command that started the current reference
    trips: tuple = ()
    faults: tuple = ()
    stats: LoopStats = field(default_factory=lambda: LoopStats(0.0))
    tension_problems: tuple = ()
    reference_time: float = 0.0    # s, the references' clock: ``time`` less the stalls (see ControlLoop)
    tensioning: bool = False       # the start-up / after-reset tension ramp runs, slack check not armed yet


def frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a
