"""Joint-space moves: :func:`plan_joint_move` and its result :class:`JointTrajectory`.

All joints move together from one pose (6, 2) rad to another along the one minimum-jerk
profile of :mod:`model.profiles`, with the table held still; the move is assessed like a
tip-following plan (:mod:`model.planning.feasibility`), without the path checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.kinematics import KinematicsError, check_angles, check_within_limits
from model.obstacles import check_obstacles
from model.params import N_JOINTS, RobotParams
from model.planning.errors import PlanLimits, PlanningError
from model.planning.feasibility import _assess, _refuse
from model.planning.report import FeasibilityReport
from model.profiles import min_jerk, min_jerk_duration


@dataclass(frozen=True, eq=False)
class JointTrajectory:
    """A synchronised joint-space move: times (N,) s, angles, rates, accels (N, 6, 2), table (N,) m."""

    times: np.ndarray
    angles: np.ndarray
    rates: np.ndarray
    accels: np.ndarray
    table: np.ndarray
    report: FeasibilityReport
    dt: float

    @property
    def duration(self) -> float:
        """Length of the move, s."""
        return float(self.times[-1])


def plan_joint_move(start, goal, params: RobotParams, limits: PlanLimits | None = None, *,
                    table_position: float = 0.0, obstacles=(), dt: float = 0.001, duration: float | None = None,
                    check: bool = True) -> JointTrajectory:
    """Synchronised quintic (minimum-jerk) move of all joints from ``start`` to ``goal`` (6, 2) rad.

    Every angle follows ``start + (goal - start) s(t/T)`` with s the quintic at rest at both
    ends, so all joints arrive together; T is the least that keeps every rate and acceleration
    within ``limits`` (or ``duration`` s if longer), rounded up to a whole number of ``dt``.
    The table stays at ``table_position`` m (``obstacles`` are in the world frame).
    """
    limits = limits or PlanLimits()
    obstacles = check_obstacles(obstacles)
    a = check_angles(start, name="start")
    b = check_angles(goal, name="goal")
    if a.shape != (N_JOINTS, 2) or b.shape != (N_JOINTS, 2):
        raise PlanningError(f"start and goal must have shape (6, 2); got {a.shape} and {b.shape}", reason="bad input")
    for name, q in (("start", a), ("goal", b)):
        try:
            check_within_limits(q, params, name=name)
        except KinematicsError as exc:
            raise PlanningError(str(exc), reason="joint_limit", time=0.0 if name == "start" else None) from None
    delta = b - a
    t_needed = max(min_jerk_duration(delta, limits.joint_rate_array(), limits.joint_accel_array()),
                   float(duration or 0.0))
    n = max(1, int(math.ceil(t_needed / dt - 1e-9))) if t_needed > 0.0 else 0
    times = np.arange(n + 1) * dt
    total = max(n * dt, dt)
    s, ds, dds = min_jerk((times / total)[:, None, None])
    angles = a + delta * s
    rates = delta * ds / total
    accels = delta * dds / total ** 2
    table = np.full(len(times), float(table_position))
    report = _assess(times, angles, table, params, limits, obstacles, rates=rates, accels=accels)
    traj = JointTrajectory(times, angles, rates, accels, table, report, dt)
    if check and not report.ok:
        _refuse(traj)
    return traj
