"""The tip-following plan: :func:`plan_tip_path` and its result :class:`Plan`.

From the current pose and table position, through the waypoints (world frame, m): refuse
waypoints behind the tip or out of reach, build the path (:mod:`model.planning.path`), find
the table position at which the tip reaches the last waypoint, solve the chain on a grid
(:mod:`model.planning.follow_the_leader`), time it (:mod:`model.planning.timing`), solve the
chain again at every sample and assess the result (:mod:`model.planning.feasibility`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.kinematics import (KinematicsError, check_angles, check_table_within_travel, check_within_limits,
                              pose_from_angles)
from model.obstacles import check_obstacles
from model.params import RobotParams
from model.planning.errors import PlanLimits, PlanningError
from model.planning.feasibility import _assess, _refuse
from model.planning.follow_the_leader import _status_message, follow_the_leader
from model.planning.path import TipPath, tip_path
from model.planning.report import FeasibilityReport
from model.planning.timing import _speed_bounds, _time_profile


@dataclass(frozen=True, eq=False)
class Plan:
    """A tip-following trajectory for the control loop, sampled every ``dt``.

    times (N,) s from 0; angles (N, 6, 2) rad; rates, accels (N, 6, 2) rad/s, rad/s^2 (central
    differences); table (N,) m table positions; tip_arc (N,) m arc length of the tip on
    ``path``; centre_arcs (N, 7) m arc lengths of O_m1..O_m7; ``report`` its feasibility.
    """

    times: np.ndarray
    angles: np.ndarray
    rates: np.ndarray
    accels: np.ndarray
    table: np.ndarray
    tip_arc: np.ndarray
    centre_arcs: np.ndarray
    path: TipPath
    report: FeasibilityReport
    dt: float

    @property
    def duration(self) -> float:
        """Length of the trajectory, s."""
        return float(self.times[-1])


def _end_table_position(path: TipPath, tau0: float, params: RobotParams) -> float:
    """Table position at which the tip reaches the last waypoint (bisection on the chain)."""
    end_u = float(path.param_from_arc(path.length))

    def tip_u(tau):
        return follow_the_leader(path, [tau], params).centre_params[0, -1]

    lo, hi = tau0, tau0 + max(path.length - path.start_tip_arc, 1e-6)
    for _ in range(60):
        if tip_u(hi) >= end_u:
            break
        lo, hi = hi, hi + 0.5 * (hi - tau0) + 1e-3
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if tip_u(mid) < end_u:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13:
            break
    return hi


def _check_waypoints_reachable(waypoints, angles: np.ndarray, table: float, params: RobotParams) -> None:
    """Refuse waypoints behind the tip or beyond what the arm plus the table's travel can reach."""
    w = np.asarray(waypoints, dtype=float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0 or not np.all(np.isfinite(w)):
        return                                   # tip_path names the shape or value problem
    pose = pose_from_angles(angles, params)
    tip = pose.tip + np.array([table, 0.0, 0.0])
    ahead = pose.link_frames[-1, :, 0]
    if float((w[0] - tip) @ ahead) <= 0.0:
        raise PlanningError(f"waypoint 0 at {w[0].round(4).tolist()} m is not ahead of the tip at "
                            f"{tip.round(4).tolist()} m: the arm only feeds forward", reason="waypoint behind tip",
                            waypoint=0)
    lengths = params.link_length_array()
    # A coarse bound only (the planner reports the table leaving its travel precisely): nothing
    # farther than the arm's length plus the whole table travel from the ground origin is reachable.
    reach = max(abs(params.table_travel[0]), abs(params.table_travel[1])) + lengths.sum()
    far = np.linalg.norm(w, axis=1)
    if np.any(far > 1.5 * reach):
        k = int(np.argmax(far > 1.5 * reach))
        raise PlanningError(f"waypoint {k} is {np.linalg.norm(w[k]):.3f} m from the ground origin, beyond the "
                            f"reach of the arm ({lengths.sum():.3f} m) fed by the table "
                            f"(up to {params.table_travel[1]:g} m)", reason="waypoint out of reach", waypoint=k)


def plan_tip_path(waypoints, current_angles, table_position: float, params: RobotParams,
                  limits: PlanLimits | None = None, directions=None, obstacles=(), dt: float = 0.001,
                  *, check: bool = True, grid_step: float = 5e-4) -> Plan:
    """Follow-the-leader trajectory that feeds the tip through ``waypoints`` with the sliding table.

    ``waypoints`` (n, 3) m in the world frame (``x_arm + table * X``), ahead of the current tip;
    ``directions`` None or n entries (None or a tip direction (3,)); ``current_angles`` (6, 2)
    rad and ``table_position`` m: the state now (the plan starts exactly there, at rest, and
    ends at rest with the tip on the last waypoint); ``obstacles`` world-frame
    :class:`~model.obstacles.Obstacle` s; ``dt`` s sampling; ``grid_step`` m of table travel
    between the chain solves that shape the time profile.

    Raises :class:`PlanningError` when the plan is infeasible (its ``plan`` attribute holds it);
    with ``check=False`` the plan is returned with its failing report for previewing.
    """
    limits = limits or PlanLimits()
    obstacles = check_obstacles(obstacles)
    if not (math.isfinite(dt) and dt > 0.0):
        raise PlanningError(f"dt must be positive; got {dt!r}", reason="bad dt")
    a0 = check_angles(current_angles, name="current_angles")
    try:
        check_within_limits(a0, params, name="the current pose")
    except KinematicsError as exc:
        raise PlanningError(str(exc), reason="start outside limits", time=0.0) from None
    try:
        tau0 = float(check_table_within_travel(table_position, params, name="table position", tolerance=1e-12))
    except KinematicsError as exc:
        raise PlanningError(str(exc), reason="start outside table travel", time=0.0) from None
    _check_waypoints_reachable(waypoints, a0, tau0, params)
    path = tip_path(waypoints, a0, tau0, params, directions)
    start = follow_the_leader(path, [tau0], params)
    mismatch = float(np.abs(start.angles[0] - a0).max())
    if start.status[0] or mismatch > 1e-7:
        raise PlanningError("the path cannot thread the current pose (the current joint centres are not its "
                            f"first intersections; angle mismatch {mismatch:.2e} rad): straighten the arm first",
                            reason="start not on path", time=0.0, waypoint=0)
    try:
        tau_end = _end_table_position(path, tau0, params)
    except (ZeroDivisionError, FloatingPointError):
        raise PlanningError("the arm cannot follow this path to its last waypoint (the chain has no "
                            "intersection with it): move the waypoints closer or ahead of the tip",
                            reason="path", waypoint=len(np.atleast_2d(waypoints)) - 1) from None
    # Geometry on a grid of table positions.
    n_int = max(2, int(math.ceil((tau_end - tau0) / grid_step)))
    tau_nodes = np.linspace(tau0, tau_end, n_int + 1)
    geo = follow_the_leader(path, tau_nodes, params)
    bad = np.flatnonzero(geo.status)
    if len(bad):
        k = int(bad[0])
        msg = _status_message(int(geo.status[k]), path, geo.centre_arcs[k])
        raise PlanningError(f"{msg} (table at {tau_nodes[k]:.4f} m)", reason="path",
                            waypoint=int(path.nearest_waypoint(geo.centre_arcs[k, -1])))
    v_nodes, accel = _speed_bounds(tau_nodes, geo, params, limits)
    times, tau = _time_profile(tau_nodes, v_nodes, accel, dt)
    run = follow_the_leader(path, tau, params)
    angles = run.angles
    angles[0] = a0                                    # identical to round-off (checked above)
    rates = np.gradient(angles, dt, axis=0) if len(times) > 1 else np.zeros_like(angles)
    accels = np.gradient(rates, dt, axis=0) if len(times) > 1 else np.zeros_like(angles)
    report = _assess(times, angles, tau, params, limits, obstacles, rates=rates, accels=accels,
                     path=path, run=run)
    plan = Plan(times, angles, rates, accels, tau, run.centre_arcs[:, -1].copy(), run.centre_arcs, path, report, dt)
    if check and not report.ok:
        _refuse(plan)
    return plan
