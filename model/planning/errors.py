"""Errors and limits of the planner: :class:`PlanningError` and :class:`PlanLimits`.

:class:`PlanningError` is what every planning function raises for a plan that must not run
(bad input, a path the chain cannot follow, a trajectory its feasibility report refuses).
:class:`PlanLimits` holds the limits (SI units) that plans are shaped by and checked against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.params import N_JOINTS, RobotParams


class PlanningError(ValueError):
    """A plan that must not run. ``reason``, ``waypoint`` (0-based) and ``time`` (s) describe the
    first problem; ``problems`` lists them all; ``plan`` is the refused plan when one was made."""

    def __init__(self, message: str, *, reason: str = "", waypoint: int | None = None,
                 time: float | None = None, problems: tuple = (), plan=None):
        super().__init__(message)
        self.reason = reason or message
        self.waypoint = waypoint
        self.time = time
        self.problems = tuple(problems)
        self.plan = plan

    @property
    def report(self):
        """The refused plan's feasibility report, or None when no plan was made."""
        return None if self.plan is None else self.plan.report


@dataclass(frozen=True)
class PlanLimits:
    """Limits a plan must respect (SI units).

    path_speed    m/s    tip speed along the path
    path_accel    m/s^2  tip acceleration along the path
    joint_rate    rad/s  every |d alpha_i/dt|, |d beta_i/dt|: a number or (6, 2)
    joint_accel   rad/s^2 every joint acceleration of a joint-space move: a number or (6, 2)
    table_speed   m/s    None: ``params.table_max_speed`` (never more than it)
    table_accel   m/s^2
    min_clearance m      least gap between a link tube (radius ``params.disc_radius``) and any obstacle
    max_deviation m      largest distance of any joint centre from the path
    tension_dt    s      spacing of the inverse-dynamics check along the trajectory
    clearance_dt  s      spacing of the obstacle check along the trajectory
    """

    path_speed: float = 0.03
    path_accel: float = 0.05
    joint_rate: float | tuple = 0.5
    joint_accel: float | tuple = 1.0
    table_speed: float | None = None
    table_accel: float = 0.1
    min_clearance: float = 0.0
    max_deviation: float = 0.5e-3
    tension_dt: float = 0.01
    clearance_dt: float = 0.01

    def __post_init__(self):
        for name in ("path_speed", "path_accel", "table_accel", "max_deviation", "tension_dt", "clearance_dt"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"PlanLimits.{name} must be positive and finite; got {v!r}")
        if self.table_speed is not None and not (math.isfinite(self.table_speed) and self.table_speed > 0.0):
            raise ValueError(f"PlanLimits.table_speed must be positive and finite; got {self.table_speed!r}")
        if not math.isfinite(self.min_clearance):
            raise ValueError(f"PlanLimits.min_clearance must be finite; got {self.min_clearance!r}")
        for name in ("joint_rate", "joint_accel"):
            a = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (N_JOINTS, 2))
            if not (np.all(np.isfinite(a)) and np.all(a > 0.0)):
                raise ValueError(f"PlanLimits.{name} must be positive and finite, a number or (6, 2)")

    def joint_rate_array(self) -> np.ndarray:
        """Joint rate limits, shape (6, 2), rad/s."""
        return np.broadcast_to(np.asarray(self.joint_rate, dtype=float), (N_JOINTS, 2)).copy()

    def joint_accel_array(self) -> np.ndarray:
        """Joint acceleration limits, shape (6, 2), rad/s^2."""
        return np.broadcast_to(np.asarray(self.joint_accel, dtype=float), (N_JOINTS, 2)).copy()

    def table_speed_limit(self, params: RobotParams) -> float:
        """The table speed limit, m/s: this limit or the table's own, whichever is lower."""
        return params.table_max_speed if self.table_speed is None else min(self.table_speed, params.table_max_speed)
