"""Feasibility of a sampled trajectory: every limit checked before anything moves.

:func:`_assess` checks a trajectory (times (N,) s, angles, rates, accels (N, 6, 2) rad,
rad/s, rad/s^2, table (N,) m) against the joint limits and rates, the table's travel, speed
and acceleration, the tip's path speed and acceleration and every joint centre's deviation
from the path (tip-following plans only), the obstacles' clearance and the cable tensions
(inverse dynamics, whenever :mod:`model.dynamics` is there), and returns a
:class:`~model.planning.report.FeasibilityReport`. :func:`_refuse` raises the
:class:`~model.planning.errors.PlanningError` for a trajectory whose report is not ok.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model._path_kernels import _project_batch
from model.kinematics import world_joint_centres
from model.obstacles import backbone_clearance
from model.params import ANGLE_NAMES, N_CABLES, N_LINKS, RobotParams
from model.planning.errors import PlanLimits, PlanningError
from model.planning.follow_the_leader import FollowTheLeader
from model.planning.path import TipPath
from model.planning.report import FeasibilityReport, Problem

try:  # the inverse dynamics is a separate module; the tension check runs whenever it is there
    from model.dynamics import inverse_dynamics as _inverse_dynamics
except ImportError:  # pragma: no cover - only while model.dynamics is missing
    _inverse_dynamics = None


@dataclass(frozen=True, eq=False)
class _Samples:
    """A sampled trajectory under assessment; ``path``/``run`` only for tip-following plans."""

    times: np.ndarray
    angles: np.ndarray
    table: np.ndarray
    rates: np.ndarray
    accels: np.ndarray
    path: TipPath | None
    run: FollowTheLeader | None

    @property
    def dt(self) -> float:
        return float(self.times[1] - self.times[0]) if len(self.times) > 1 else 1.0

    def near(self, k: int, centre: int) -> int | None:
        """Waypoint nearest joint centre O_m(centre+1) at sample k (None for joint-space moves)."""
        if self.path is None or self.run is None:
            return None
        return int(self.path.nearest_waypoint(self.run.centre_arcs[k, centre]))


def _exceeds(values: np.ndarray, limit: float, rel: float) -> int | None:
    """Index of the first of ``values`` above ``limit (1 + rel)``, or None."""
    over = values > limit * (1.0 + rel)
    return int(np.argmax(over)) if np.any(over) else None


def _check_joints(sm: _Samples, params: RobotParams, limits: PlanLimits) -> tuple[list[Problem], float]:
    """Joint limits (with the path curvature as the likely cause) and joint rates (finite differences)."""
    problems = []
    times, angles = sm.times, sm.angles
    lim = params.joint_limit_array()
    lo, hi = lim[..., 0], lim[..., 1]
    over = (angles < lo - 1e-9) | (angles > hi + 1e-9)
    for i, j in zip(*np.nonzero(over.any(axis=0))):
        k = int(np.argmax(over[:, i, j]))
        worst = angles[:, i, j][np.argmax(np.abs(angles[:, i, j]))]
        wp = sm.near(k, i)
        text = (f"{ANGLE_NAMES[2 * i + j]} reaches {math.degrees(worst):.1f} deg (limits "
                f"[{math.degrees(lo[i, j]):.1f}, {math.degrees(hi[i, j]):.1f}] deg), first at t = {times[k]:.3f} s")
        if wp is not None:
            span = np.linspace(sm.run.centre_arcs[k, max(i - 1, 0)], sm.run.centre_arcs[k, i + 1], 41)
            kappa = float(sm.path.curvature(span).max())
            allow = 2.0 * math.sin(0.5 * float(np.abs(lim[i]).min())) / float(params.link_length_array()[i + 1])
            text += (f", near waypoint {wp}: the path curvature there is {kappa:.2f} 1/m, the joint limits "
                     f"allow about {allow:.2f} 1/m")
        problems.append(Problem("joint_limit", text, float(times[k]), wp, int(i) + 1, value=float(worst),
                                limit=float(hi[i, j] if worst > 0 else lo[i, j])))
    if len(times) < 2:
        return problems, 0.0
    rate_lim = limits.joint_rate_array()
    fd = np.abs(np.diff(angles, axis=0)) / sm.dt
    for i, j in zip(*np.nonzero((fd > rate_lim * (1.0 + 1e-6) + 1e-12).any(axis=0))):
        k = _exceeds(fd[:, i, j], rate_lim[i, j], 1e-6)
        problems.append(Problem("joint_rate", f"{ANGLE_NAMES[2 * i + j]} moves at {fd[:, i, j].max():.3f} rad/s "
                                f"(limit {rate_lim[i, j]:g} rad/s), first at t = {times[k]:.3f} s",
                                float(times[k]), sm.near(k, i), int(i) + 1, value=float(fd[:, i, j].max()),
                                limit=float(rate_lim[i, j])))
    return problems, float(fd.max())


def _check_table(sm: _Samples, params: RobotParams, limits: PlanLimits) -> tuple[list[Problem], float]:
    """Table travel, speed and acceleration."""
    problems = []
    times, table, tip = sm.times, sm.table, N_LINKS - 1
    lo_t, hi_t = params.table_travel
    out = (table < lo_t - 1e-12) | (table > hi_t + 1e-12)
    if np.any(out):
        k = int(np.argmax(out))
        problems.append(Problem("table_travel", f"the table reaches {table[k]:.4f} m, outside its travel "
                                f"[{lo_t:g}, {hi_t:g}] m, at t = {times[k]:.3f} s", float(times[k]),
                                sm.near(k, tip), value=float(table[k]),
                                limit=float(hi_t if table[k] > hi_t else lo_t)))
    if len(times) < 2:
        return problems, 0.0
    v_t = np.abs(np.diff(table)) / sm.dt
    v_lim = limits.table_speed_limit(params)
    if (k := _exceeds(v_t, v_lim, 1e-6)) is not None:
        problems.append(Problem("table_speed", f"the table moves at {v_t.max():.4f} m/s (limit {v_lim:g} m/s), "
                                f"first at t = {times[k]:.3f} s", float(times[k]), sm.near(k, tip),
                                value=float(v_t.max()), limit=v_lim))
    a_t = np.abs(np.diff(table, 2)) / sm.dt ** 2
    if len(a_t) and (k := _exceeds(a_t, limits.table_accel, 1e-3)) is not None:
        problems.append(Problem("table_accel", f"the table accelerates at {a_t.max():.4f} m/s^2 (limit "
                                f"{limits.table_accel:g} m/s^2), first at t = {times[k]:.3f} s", float(times[k]),
                                sm.near(k, tip), value=float(a_t.max()), limit=limits.table_accel))
    return problems, float(v_t.max())


def _check_path(sm: _Samples, params: RobotParams, limits: PlanLimits):
    """Tip speed and acceleration along the path, and the deviation of every joint centre, recomputed
    from the output angles by forward kinematics. Returns (problems, peak tip speed, max deviation (7,))."""
    problems = []
    n, times, tip = len(sm.times), sm.times, N_LINKS - 1
    if sm.run is None:
        return problems, 0.0, np.zeros(N_LINKS)
    peak = 0.0
    if n > 1:
        s_tip = sm.run.centre_arcs[:, -1]
        v_s = np.abs(np.diff(s_tip)) / sm.dt
        peak = float(v_s.max())
        if (k := _exceeds(v_s, limits.path_speed, 1e-6)) is not None:
            problems.append(Problem("path_speed", f"the tip moves at {peak:.4f} m/s along the path (limit "
                                    f"{limits.path_speed:g} m/s), first at t = {times[k]:.3f} s", float(times[k]),
                                    sm.near(k, tip), value=peak, limit=limits.path_speed))
        a_s = np.abs(np.diff(s_tip, 2)) / sm.dt ** 2
        if len(a_s) and (k := _exceeds(a_s, limits.path_accel, 1e-3)) is not None:
            problems.append(Problem("path_accel", f"the tip accelerates at {a_s.max():.4f} m/s^2 along the path "
                                    f"(limit {limits.path_accel:g} m/s^2), first at t = {times[k]:.3f} s",
                                    float(times[k]), sm.near(k, tip), value=float(a_s.max()),
                                    limit=limits.path_accel))
    flat = np.ascontiguousarray(world_joint_centres(sm.angles, sm.table, params).reshape(-1, 3))
    u = np.empty(len(flat))
    dist = np.empty(len(flat))
    _project_batch(sm.path.breaks, sm.path.coeffs, flat, np.ascontiguousarray(sm.run.centre_params.ravel()), u, dist)
    dist = dist.reshape(n, N_LINKS)
    max_dev = dist.max(axis=0)
    for c in np.flatnonzero(max_dev > limits.max_deviation):
        k = _exceeds(dist[:, c], limits.max_deviation, 0.0)
        hint = (" (O_m1 is fixed to the table: it leaves the path once it passes the straight part; "
                "straighten the proximal joints or shorten the feed)") if c == 0 else ""
        problems.append(Problem("deviation", f"joint centre O_m{c + 1} leaves the path by "
                                f"{max_dev[c] * 1e3:.2f} mm (limit {limits.max_deviation * 1e3:.2f} mm), first at "
                                f"t = {times[k]:.3f} s{hint}", float(times[k]), sm.near(k, c), int(c) + 1,
                                value=float(max_dev[c]), limit=limits.max_deviation))
    return problems, peak, max_dev


def _subsample(n: int, every: float, dt: float) -> np.ndarray:
    """Sample indices every ``every`` s, always with the first and the last."""
    step = max(1, int(round(every / dt)))
    return np.unique(np.append(np.arange(0, n, step), n - 1))


def _check_obstacles(sm: _Samples, params: RobotParams, limits: PlanLimits, obstacles) -> tuple[list[Problem], float]:
    """Conservative link-tube clearance every ``clearance_dt``, less half the largest motion between checks."""
    problems = []
    if not obstacles:
        return problems, math.inf
    idx = _subsample(len(sm.times), limits.clearance_dt, sm.dt)
    centres = world_joint_centres(sm.angles[idx], sm.table[idx], params)
    base = np.zeros((len(idx), 3))
    base[:, 0] = sm.table[idx]
    move = 0.0
    if len(idx) > 1:
        move = float(np.linalg.norm(np.diff(np.concatenate([base[:, None], centres], axis=1), axis=0), axis=-1).max())
    min_clear = math.inf
    for ob in obstacles:
        clear = backbone_clearance(ob, centres, base, params.disc_radius) - 0.5 * move      # (m, 7)
        min_clear = min(min_clear, float(clear.min()))
        hit = clear < limits.min_clearance
        if not np.any(hit):
            continue
        m = int(np.argmax(hit.any(axis=1)))
        link = int(np.argmax(hit[m]))
        k = int(idx[m])
        wp = None
        if sm.path is not None and sm.run is not None:
            # The waypoint nearest the point of that link which is closest to the obstacle.
            ends = np.vstack([base[m:m + 1], centres[m]])[link:link + 2]
            pts = ends[0] + np.linspace(0.0, 1.0, 101)[:, None] * (ends[1] - ends[0])
            contact = pts[int(np.argmin(ob.distance(pts)))]
            arc, _ = sm.path.closest(contact[None], guess_arc=sm.run.centre_arcs[k, min(link, N_LINKS - 1)])
            wp = int(sm.path.nearest_waypoint(arc[0]))
        where = f", near waypoint {wp}" if wp is not None else ""
        problems.append(Problem("collision", f"Link_{link} comes within {clear[m, link] * 1e3:.1f} mm of "
                                f"obstacle '{ob.name}' (required {limits.min_clearance * 1e3:.1f} mm) at "
                                f"t = {sm.times[k]:.3f} s{where}", float(sm.times[k]), wp, link, obstacle=ob.name,
                                value=float(clear[:, link].min()), limit=limits.min_clearance))
    return problems, min_clear


def _check_tensions(sm: _Samples, params: RobotParams, limits: PlanLimits):
    """Inverse dynamics every ``tension_dt``. Returns (problems, min (18,), max (18,), notes).

    T_pre is what the inverse dynamics holds at each cable's anchor (the smallest of each joint's
    three); towards the motor, friction may take a paying-out cable a little lower, which is no
    problem. T_max is checked everywhere along every cable.
    """
    t_min = np.full(N_CABLES, np.nan)
    t_max = np.full(N_CABLES, np.nan)
    if _inverse_dynamics is None:
        return [], t_min, t_max, ["cable tensions not checked: model.dynamics is not available"]
    idx = _subsample(len(sm.times), limits.tension_dt, sm.dt)
    first: dict[tuple, Problem] = {}
    for k in idx:
        r = _inverse_dynamics(sm.angles[k], sm.rates[k], sm.accels[k], params)
        peak = np.maximum(r.segment_tensions.max(axis=0), r.tensions)
        anchor = getattr(r, "anchor_tensions", r.tensions)
        t_min = np.fmin(t_min, r.tensions)
        t_max = np.fmax(t_max, peak)
        t = float(sm.times[k])
        for j in np.flatnonzero((peak > params.max_tension) | (anchor < params.pretension * (1.0 - 1e-9))):
            high = peak[j] > params.max_tension
            value = float(peak[j] if high else anchor[j])
            first.setdefault(("tension", int(j)), Problem(
                "tension", f"cable C{j + 1} needs {value:.1f} N, outside [{params.pretension:g}, "
                f"{params.max_tension:g}] N, at t = {t:.3f} s", t, sm.near(k, N_LINKS - 1), cable=int(j) + 1,
                value=value, limit=float(params.max_tension if high else params.pretension)))
        for i in r.unholdable_joints:
            first.setdefault(("unholdable", int(i)), Problem(
                "unholdable", f"joint {i} cannot be held with all three of its cables at or above T_pre = "
                f"{params.pretension:g} N at t = {t:.3f} s", t, sm.near(k, int(i) - 1), joint=int(i)))
    note = (f"tensions evaluated every {limits.tension_dt:g} s, without the table's own acceleration (at most "
            f"{limits.table_accel:g} m/s^2); T_pre is checked at each cable's anchor, T_max all along it")
    return list(first.values()), t_min, t_max, [note]


def _assess(times, angles, table, params: RobotParams, limits: PlanLimits, obstacles, *, rates, accels,
            path: TipPath | None = None, run: FollowTheLeader | None = None) -> FeasibilityReport:
    """Check a sampled trajectory against every limit; see :class:`FeasibilityReport`."""
    sm = _Samples(times, angles, table, rates, accels, path, run)
    joint_problems, peak_rate = _check_joints(sm, params, limits)
    table_problems, peak_table = _check_table(sm, params, limits)
    path_problems, peak_path, max_dev = _check_path(sm, params, limits)
    obstacle_problems, min_clear = _check_obstacles(sm, params, limits, obstacles)
    tension_problems, t_min, t_max, notes = _check_tensions(sm, params, limits)
    problems = joint_problems + table_problems + path_problems + obstacle_problems + tension_problems
    problems.sort(key=lambda p: p.time if p.time is not None else -1.0)
    return FeasibilityReport(tuple(problems), max_dev, min_clear, t_min, t_max, peak_rate, peak_table, peak_path,
                             tuple(notes))


def _refuse(plan) -> None:
    """Raise the :class:`PlanningError` for ``plan`` (a Plan or JointTrajectory) from its first problem."""
    first = plan.report.problems[0]
    more = len(plan.report.problems) - 1
    text = first.message + (f" (and {more} more problem{'s' if more > 1 else ''})" if more else "")
    raise PlanningError(f"infeasible plan: {text}", reason=first.kind, waypoint=first.waypoint, time=first.time,
                        problems=plan.report.problems, plan=plan)
