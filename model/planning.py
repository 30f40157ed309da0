"""Tip-following (follow-the-leader) path planning with the sliding table, and joint-space moves.

Frames. The kinematics' global frame rides on the sliding table (origin at the proximal end
of Link_0). Planning uses a *world* frame fixed to the ground: ``x_world = x_arm +
table_position * X``. Waypoints, paths and obstacles are in the world frame.

The path (:class:`TipPath`) is C2 and has two parts:

1. a straight line along +X from Link_0's proximal end through every joint centre of the
   current pose that is still on the X axis (joints 1..k straight: O_m1..O_m(k+1)); and
2. a cubic spline, tangent to X with zero curvature where the line ends, through the
   remaining joint centres of the current pose (the bent part of the current backbone, up to
   the tip O_m7) and then the waypoints, optionally with prescribed tip directions. Among all
   C2 cubic splines that meet these conditions it has the least bending energy
   ``int |P''(u)|^2 du`` (a natural spline when no directions are given).

Follow-the-leader. Link_0 is fixed to the table and the table slides along X, so O_m1 =
(table + l_0, 0, 0) is dictated by the table. Every further joint centre is placed on the path,
base first: O_m(i+1) is the first intersection ahead of O_mi of the sphere |x - O_mi| = l_i
with the path (the geometric method of Xie et al. 2019, run from the base: the only point the
mechanism fixes is O_m1). O_m2..O_m7 are thus on the path to round-off by construction; O_m1
is on it as long as it stays on the straight part. The link directions u_ix = (O_m(i+1) -
O_mi) / l_i give the link frames by eq 2 and the angles by eqs 14-15; a universal-joint chain
realises any such directions exactly (tests check ``pose_from_angles`` reproduces the centres).
On a straight path the tip advances exactly as far as the table; where the path bends, chords
are shorter than arcs and the tip's arc length advances slightly faster or slower than the
table (``Plan.tip_arc`` records it).

If the arm is bent at joint 1 when the plan starts, the path leaves the X axis at O_m1 and O_m1
(fixed to the table) leaves the path as soon as the table feeds; the report measures that
deviation and refuses the plan once it exceeds ``PlanLimits.max_deviation``. Straighten the
proximal joints first (:func:`plan_joint_move`) to feed further.

Time parameterisation. The table position tau is the path coordinate. On a grid of tau the
chain is solved, the limits (path speed of the tip, table speed, every joint rate) become an
upper bound on d tau/dt, and a forward-backward pass under the acceleration limits (table
and tip path acceleration) gives the fastest profile that starts and ends at rest. It is
then sampled at ``dt`` (the duration rounded up to a whole number of samples, which only
slows it) and the chain is solved again exactly at every sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline

from model._path_kernels import _arcs_from_params, _follow_batch, _params_from_arcs, _piece_arcs, _project_batch
from model.kinematics import (KinematicsError, check_angles, check_table_within_travel, check_within_limits,
                              pose_from_angles, world_joint_centres)
from model.obstacles import backbone_clearance, check_obstacles
from model.params import ANGLE_NAMES, N_CABLES, N_JOINTS, N_LINKS, RobotParams
from model.profiles import min_jerk, min_jerk_duration

try:  # the inverse dynamics is a separate module; the tension check runs whenever it is there
    from model.dynamics import inverse_dynamics as _inverse_dynamics
except ImportError:  # pragma: no cover - only while model.dynamics is missing
    _inverse_dynamics = None

_X = np.array([1.0, 0.0, 0.0])


# ============================================================================ errors, limits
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


# ============================================================================ report
@dataclass(frozen=True)
class Problem:
    """One reason a trajectory is infeasible, at its first occurrence.

    ``kind``: joint_limit, joint_rate, table_travel, table_speed, table_accel, path_speed,
    path_accel, deviation, collision, tension, unholdable. ``time`` s from the start;
    ``waypoint`` 0-based index of the nearest waypoint (None for joint-space moves); ``joint``
    1-based joint (or joint centre O_m<joint> for ``deviation``, link for ``collision``);
    ``cable`` 1-based; ``value`` the worst value over the motion and ``limit`` what it broke.
    """

    kind: str
    message: str
    time: float | None = None
    waypoint: int | None = None
    joint: int | None = None
    cable: int | None = None
    obstacle: str | None = None
    value: float | None = None
    limit: float | None = None


@dataclass(frozen=True, eq=False)
class FeasibilityReport:
    """What a trajectory does against its limits, before anything moves.

    problems          tuple of :class:`Problem`, ordered by time
    max_deviation     (7,) m, largest distance of O_m1..O_m7 from the path (zeros for joint moves)
    min_clearance     m, least conservative clearance of any link tube to any obstacle (inf if none)
    tension_min/max   (18,) N, extreme motor-side tension of each cable (NaN if not checked)
    peak_joint_rate   rad/s, peak_table_speed m/s, peak_path_speed m/s (finite differences)
    notes             things the report did not check, and why
    """

    problems: tuple[Problem, ...]
    max_deviation: np.ndarray
    min_clearance: float
    tension_min: np.ndarray
    tension_max: np.ndarray
    peak_joint_rate: float
    peak_table_speed: float
    peak_path_speed: float
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when nothing is in the way of running the trajectory."""
        return not self.problems

    def summary(self) -> str:
        """One line per problem, or 'feasible'."""
        if self.ok:
            return "feasible"
        return "\n".join(p.message for p in self.problems)


# ============================================================================ path
@dataclass(frozen=True, eq=False)
class TipPath:
    """A C2 tip path in the world frame, by arc length ``s`` (m) from Link_0's proximal end.

    Internally a piecewise cubic in a curve parameter ``u`` (equal to ``s`` on the initial
    straight part): ``breaks`` (K+1,), ``coeffs`` (K, 4, 3) power-basis coefficients of each
    piece in (u - breaks[k]), ``arc_breaks`` (K+1,) arc length at the breaks. A straight
    extension past the last waypoint lets the chain solver look beyond the end.
    ``line_start`` world x of s = 0; ``straight_length`` m of the initial straight part along X;
    ``waypoint_arcs`` (n,) s of each waypoint; ``length`` s of the last waypoint.
    """

    breaks: np.ndarray
    coeffs: np.ndarray
    arc_breaks: np.ndarray
    line_start: float
    straight_length: float
    waypoint_params: np.ndarray
    waypoint_arcs: np.ndarray
    start_tip_arc: float
    length: float

    def param_from_arc(self, s) -> np.ndarray:
        """Curve parameter u of arc lengths ``s`` (...,) m."""
        s = np.asarray(s, dtype=float)
        out = np.empty(s.size)
        _params_from_arcs(self.breaks, self.coeffs, self.arc_breaks, np.ascontiguousarray(s.ravel()), out)
        return out.reshape(s.shape)

    def arc_from_param(self, u) -> np.ndarray:
        """Arc lengths s (...,) m of curve parameters ``u`` (...,)."""
        u = np.asarray(u, dtype=float)
        out = np.empty(u.size)
        _arcs_from_params(self.breaks, self.coeffs, self.arc_breaks, np.ascontiguousarray(u.ravel()), out)
        return out.reshape(u.shape)

    def _eval(self, u, nu: int) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        k = np.clip(np.searchsorted(self.breaks, u, side="right") - 1, 0, len(self.breaks) - 2)
        x = (u - self.breaks[k])[..., None]
        c = self.coeffs[k]                                   # (..., 4, 3)
        if nu == 0:
            return c[..., 0, :] + x * (c[..., 1, :] + x * (c[..., 2, :] + x * c[..., 3, :]))
        if nu == 1:
            return c[..., 1, :] + x * (2.0 * c[..., 2, :] + 3.0 * x * c[..., 3, :])
        return 2.0 * c[..., 2, :] + 6.0 * x * c[..., 3, :]

    def point(self, s) -> np.ndarray:
        """Points (..., 3) m at arc lengths ``s`` (...,) m."""
        return self._eval(self.param_from_arc(s), 0)

    def tangent(self, s) -> np.ndarray:
        """Unit tangents (..., 3) at arc lengths ``s`` (...,) m."""
        d = self._eval(self.param_from_arc(s), 1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def curvature(self, s) -> np.ndarray:
        """Curvature (...,) 1/m at arc lengths ``s`` (...,) m."""
        u = self.param_from_arc(s)
        d1, d2 = self._eval(u, 1), self._eval(u, 2)
        return np.linalg.norm(np.cross(d1, d2), axis=-1) / np.linalg.norm(d1, axis=-1) ** 3

    def closest(self, points, guess_arc=None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest path point to each of ``points`` (..., 3): (arc length (...,), distance (...,)), m.

        A local search from ``guess_arc`` (...,) m, or from the best of a coarse scan.
        """
        p = np.asarray(points, dtype=float)
        flat = np.ascontiguousarray(p.reshape(-1, 3))
        if guess_arc is None:
            grid = np.linspace(0.0, self.length, max(64, int(self.length / 0.005)))
            gp = self.point(grid)
            guess_u = self.param_from_arc(grid[np.argmin(((flat[:, None, :] - gp[None]) ** 2).sum(-1), axis=1)])
        else:
            guess_u = self.param_from_arc(np.broadcast_to(guess_arc, p.shape[:-1]).ravel())
        u = np.empty(len(flat))
        dist = np.empty(len(flat))
        _project_batch(self.breaks, self.coeffs, flat, np.ascontiguousarray(guess_u, dtype=float), u, dist)
        return self.arc_from_param(u).reshape(p.shape[:-1]), dist.reshape(p.shape[:-1])

    def nearest_waypoint(self, s) -> np.ndarray:
        """0-based index of the waypoint nearest in arc length to each ``s`` (...,) m."""
        s = np.asarray(s, dtype=float)
        return np.abs(s[..., None] - self.waypoint_arcs).argmin(axis=-1)


def _fit_spline(sites: np.ndarray, tangent0: np.ndarray, directions: np.ndarray):
    """Least-bending C2 cubic through ``sites`` (n, 3), P'(0) = tangent0, P''(0) = 0, and
    P'(u_j) = directions[j] where that row is finite. Chord-length parameter from 0.

    Returns (breaks (K+1,), coeffs (K, 4, 3), site parameters (n,)).
    """
    chord = np.linalg.norm(np.diff(sites, axis=0), axis=1)
    u_sites = np.concatenate([[0.0], np.cumsum(chord)])
    # Knots at the sites and at the thirds between them: room for the direction conditions;
    # the natural spline (knots at the sites) is in this space, so without directions it is it.
    b = np.concatenate([np.linspace(u_sites[k], u_sites[k + 1], 4)[:-1] for k in range(len(chord))]
                       + [u_sites[-1:]])
    t = np.concatenate([[b[0]] * 3, b, [b[-1]] * 3])
    nc = len(t) - 4
    basis = BSpline(t, np.eye(nc), 3, extrapolate=True)
    xg, wg = np.polynomial.legendre.leggauss(3)               # B'' is linear per interval: exact
    mid, half = 0.5 * (b[1:] + b[:-1]), 0.5 * (b[1:] - b[:-1])
    xs = (mid[:, None] + half[:, None] * xg).ravel()
    ws = (half[:, None] * wg).ravel()
    b2 = basis(xs, 2)
    energy = (b2 * ws[:, None]).T @ b2
    rows = [basis(u_sites, 0), basis(u_sites[:1], 1), basis(u_sites[:1], 2)]
    rhs = [sites, tangent0[None, :], np.zeros((1, 3))]
    has_dir = np.all(np.isfinite(directions), axis=1)
    if np.any(has_dir):
        rows.append(basis(u_sites[has_dir], 1))
        rhs.append(directions[has_dir])
    a = np.vstack(rows)
    r = np.vstack(rhs)
    m = len(a)
    kkt = np.zeros((nc + m, nc + m))
    kkt[:nc, :nc] = energy
    kkt[:nc, nc:] = a.T
    kkt[nc:, :nc] = a
    full_rhs = np.vstack([np.zeros((nc, 3)), r])
    try:
        sol = np.linalg.solve(kkt, full_rhs)
    except np.linalg.LinAlgError:
        sol = np.linalg.lstsq(kkt, full_rhs, rcond=None)[0]
    spline = BSpline(t, sol[:nc], 3)
    coeffs = np.empty((len(b) - 1, 4, 3))
    coeffs[:, 0] = spline(b[:-1])
    coeffs[:, 1] = spline(b[:-1], 1)
    coeffs[:, 2] = spline(b[:-1], 2) / 2.0
    coeffs[:, 3] = spline(mid, 3) / 6.0
    return b, coeffs, u_sites


def _as_waypoints(waypoints) -> np.ndarray:
    w = np.asarray(waypoints, dtype=float)
    if w.ndim == 1 and w.shape == (3,):
        w = w[None]
    if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0:
        raise PlanningError(f"waypoints must have shape (n, 3) in m (world frame); got shape {w.shape}",
                            reason="bad waypoints")
    bad = np.flatnonzero(~np.all(np.isfinite(w), axis=1))
    if len(bad):
        raise PlanningError(f"waypoint {bad[0]} is not finite: {w[bad[0]].tolist()}", reason="bad waypoints",
                            waypoint=int(bad[0]))
    return w


def _as_directions(directions, n: int) -> np.ndarray:
    out = np.full((n, 3), np.nan)
    if directions is None:
        return out
    rows = list(directions) if not isinstance(directions, np.ndarray) else list(np.asarray(directions, float))
    if len(rows) != n:
        raise PlanningError(f"directions must have one row per waypoint ({n}); got {len(rows)}",
                            reason="bad directions")
    for k, d in enumerate(rows):
        if d is None:
            continue
        v = np.asarray(d, dtype=float)
        if v.shape != (3,):
            raise PlanningError(f"direction of waypoint {k} must be 3 numbers; got {d!r}", reason="bad directions",
                                waypoint=k)
        if np.all(np.isnan(v)):
            continue
        norm = np.linalg.norm(v)
        if not (np.all(np.isfinite(v)) and norm > 1e-9):
            raise PlanningError(f"direction of waypoint {k} must be a finite non-zero vector; got {v.tolist()}",
                                reason="bad directions", waypoint=k)
        out[k] = v / norm
    return out


def tip_path(waypoints, current_angles, table_position: float, params: RobotParams,
             directions=None) -> TipPath:
    """The C2 follow-the-leader path (module docstring) from the current pose through ``waypoints``.

    ``waypoints`` (n, 3) m world frame; ``current_angles`` (6, 2) rad; ``table_position`` m;
    ``directions`` None or n entries, each None/NaN or a tip direction (3,) at that waypoint.
    A first waypoint on the current tip is allowed (it is the start); consecutive coincident
    waypoints are refused.
    """
    w = _as_waypoints(waypoints)
    dirs = _as_directions(directions, len(w))
    a = check_angles(current_angles, name="current_angles")
    if a.shape != (N_JOINTS, 2):
        raise PlanningError(f"current_angles must have shape (6, 2); got {a.shape}", reason="bad start")
    centres = pose_from_angles(a, params).joint_centers + float(table_position) * _X        # (7, 3) world
    k = 0
    while k < N_JOINTS and np.abs(a[k]).max() <= 1e-12:
        k += 1
    join = centres[k]                        # last joint centre on the X axis
    backbone = centres[k + 1:]
    tip = centres[-1]
    keep = np.ones(len(w), dtype=bool)
    if np.linalg.norm(w[0] - tip) <= 1e-6:
        keep[0] = False                      # the first waypoint is the current tip itself
    for j in range(1, len(w)):
        if np.linalg.norm(w[j] - w[j - 1]) <= 1e-6:
            raise PlanningError(f"waypoint {j} coincides with waypoint {j - 1} ({w[j].tolist()} m)",
                                reason="coincident waypoints", waypoint=j)
    if not np.any(keep):
        raise PlanningError("the only waypoint is the current tip: nothing to plan", reason="empty path", waypoint=0)
    sites = np.vstack([join[None], backbone, w[keep]])
    site_dirs = np.vstack([np.full((1 + len(backbone), 3), np.nan), dirs[keep]])
    line_start = float(table_position)
    straight = float(join[0] - line_start)
    b, coeffs, u_sites = _fit_spline(sites, _X, site_dirs)
    b = b + straight
    # Pieces: the straight part, the spline, a straight extension past the end.
    h = b[-1] - b[-2]
    end_p = coeffs[-1, 0] + h * (coeffs[-1, 1] + h * (coeffs[-1, 2] + h * coeffs[-1, 3]))
    end_d = coeffs[-1, 1] + h * (2.0 * coeffs[-1, 2] + 3.0 * h * coeffs[-1, 3])
    ext = 2.0 * float(params.link_length_array().max()) + 0.05
    ext_u = ext / float(np.linalg.norm(end_d))
    first = np.zeros((1, 4, 3))
    first[0, 0] = [line_start, 0.0, 0.0]
    first[0, 1] = _X
    last = np.zeros((1, 4, 3))
    last[0, 0] = end_p
    last[0, 1] = end_d
    breaks = np.ascontiguousarray(np.concatenate([[0.0], b, [b[-1] + ext_u]]))
    all_coeffs = np.ascontiguousarray(np.concatenate([first, coeffs, last]))
    arc_breaks = np.zeros(len(breaks))
    seg = np.empty(len(breaks) - 1)
    _piece_arcs(breaks, all_coeffs, seg)
    arc_breaks[1:] = np.cumsum(seg)
    wp_u = np.empty(len(w))
    wp_u[keep] = u_sites[1 + len(backbone):] + straight
    wp_u[~keep] = u_sites[len(backbone)] + straight          # the tip
    tip_u = u_sites[len(backbone)] + straight
    arcs = np.empty(len(w) + 1)
    _arcs_from_params(breaks, all_coeffs, arc_breaks, np.ascontiguousarray(np.append(wp_u, tip_u)), arcs)
    return TipPath(breaks, all_coeffs, arc_breaks, line_start, straight, wp_u, arcs[:-1], float(arcs[-1]),
                   float(arcs[-2]))


# ============================================================================ follow the leader
@dataclass(frozen=True, eq=False)
class FollowTheLeader:
    """The chain on the path for a sequence of table positions.

    angles (N, 6, 2) rad; centres (N, 7, 3) O_m1..O_m7 world m; centre_arcs (N, 7) their arc
    lengths on the path, m; base_deviation (N,) m, distance of O_m1 from the path (the others
    are on it by construction); status (N,) 0 when every centre was placed.
    """

    angles: np.ndarray
    centres: np.ndarray
    centre_arcs: np.ndarray
    base_deviation: np.ndarray
    status: np.ndarray
    centre_params: np.ndarray


def follow_the_leader(path: TipPath, table_positions, params: RobotParams) -> FollowTheLeader:
    """Joint angles that keep every joint centre on ``path`` at each of ``table_positions`` (N,) m."""
    tau = np.ascontiguousarray(np.atleast_1d(np.asarray(table_positions, dtype=float)))
    n = len(tau)
    lengths = params.link_length_array()
    u = np.empty((n, N_LINKS))
    pts = np.empty((n, N_LINKS, 3))
    ang = np.empty((n, N_JOINTS, 2))
    dev = np.empty(n)
    st = np.empty(n, dtype=np.int64)
    _follow_batch(path.breaks, path.coeffs, path.line_start, path.straight_length, tau + lengths[0], lengths,
                  u, pts, ang, dev, st)
    return FollowTheLeader(ang, pts, path.arc_from_param(u), dev, st, u)


def follow_the_leader_step(path: TipPath, table_position: float, params: RobotParams) -> np.ndarray:
    """Joint angles (6, 2) rad keeping the joint centres on ``path`` at one table position (m)."""
    res = follow_the_leader(path, [table_position], params)
    if res.status[0]:
        raise PlanningError(_status_message(int(res.status[0]), path, res.centre_arcs[0]), reason="path")
    return res.angles[0]


def _status_message(status: int, path: TipPath, arcs) -> str:
    kind, centre = divmod(status, 10)
    where = int(path.nearest_waypoint(arcs[min(centre, N_LINKS - 1)]))
    if kind == 1:
        return f"joint centre O_m{centre + 1} runs past the end of the path"
    return (f"the path folds back within a link length near waypoint {where}: joint centre O_m{centre + 1} "
            f"has no nearest intersection on it")


# ============================================================================ plans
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


def _time_profile(tau_nodes: np.ndarray, v_nodes: np.ndarray, accel: np.ndarray, dt: float):
    """Fastest rest-to-rest profile under speed bounds ``v_nodes`` (n,) and accelerations ``accel``
    (n-1,) per interval; sampled at ``dt``. Returns (times (N,), tau (N,))."""
    h = np.diff(tau_nodes)
    V = v_nodes ** 2
    V[0] = V[-1] = 0.0
    for k in range(len(h)):
        V[k + 1] = min(V[k + 1], V[k] + 2.0 * accel[k] * h[k])
    for k in range(len(h) - 1, -1, -1):
        V[k] = min(V[k], V[k + 1] + 2.0 * accel[k] * h[k])
    v = np.sqrt(V)
    t_nodes = np.concatenate([[0.0], np.cumsum(2.0 * h / (v[:-1] + v[1:]))])
    total = t_nodes[-1]
    n = max(1, int(math.ceil(total / dt - 1e-9)))
    scale = total / (n * dt)                 # <= 1: the profile only slows down
    times = np.arange(n + 1) * dt
    t0 = times * scale
    k = np.clip(np.searchsorted(t_nodes, t0, side="right") - 1, 0, len(h) - 1)
    tl = t0 - t_nodes[k]
    acc = (V[k + 1] - V[k]) / (2.0 * h[k])
    tau = tau_nodes[k] + v[k] * tl + 0.5 * acc * tl ** 2
    tau = np.minimum(np.maximum(tau, tau_nodes[k]), tau_nodes[k + 1])
    tau[-1] = tau_nodes[-1]
    return times, tau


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


def _refuse(plan) -> None:
    first = plan.report.problems[0]
    more = len(plan.report.problems) - 1
    text = first.message + (f" (and {more} more problem{'s' if more > 1 else ''})" if more else "")
    raise PlanningError(f"infeasible plan: {text}", reason=first.kind, waypoint=first.waypoint, time=first.time,
                        problems=plan.report.problems, plan=plan)


def _speed_bounds(tau_nodes, geo: FollowTheLeader, params: RobotParams, limits: PlanLimits):
    """Upper bounds on the table speed (n,) m/s at the nodes and table accelerations (n-1,) m/s^2."""
    margin = 0.97
    h = np.diff(tau_nodes)
    dq = np.abs(np.diff(geo.angles.reshape(len(tau_nodes), -1), axis=0)) / h[:, None]     # (n-1, 12)
    ds = np.diff(geo.centre_arcs[:, -1]) / h                                                # (n-1,)
    nb_q = dq.copy()                                   # worst slope of this and the neighbour intervals
    nb_q[1:] = np.maximum(nb_q[1:], dq[:-1])
    nb_q[:-1] = np.maximum(nb_q[:-1], dq[1:])
    nb_s = ds.copy()
    nb_s[1:] = np.maximum(nb_s[1:], ds[:-1])
    nb_s[:-1] = np.maximum(nb_s[:-1], ds[1:])
    rate = limits.joint_rate_array().ravel()
    with np.errstate(divide="ignore"):
        v_int = np.minimum.reduce([np.full(len(h), limits.table_speed_limit(params)),
                                   limits.path_speed / np.maximum(nb_s, 1e-12),
                                   np.min(rate / np.maximum(nb_q, 1e-12), axis=1)]) * margin
    v_nodes = np.empty(len(tau_nodes))
    v_nodes[0], v_nodes[-1] = v_int[0], v_int[-1]
    v_nodes[1:-1] = np.minimum(v_int[:-1], v_int[1:])
    # Tip acceleration s'' = s' tau'' + s''(tau) tau'^2: keep it under path_accel with the curvature term.
    d2s = np.zeros(len(h))
    if len(h) > 1:
        second = np.diff(ds) / (0.5 * (h[:-1] + h[1:]))
        d2s[1:] = np.abs(second)
        d2s[:-1] = np.maximum(d2s[:-1], np.abs(second))
    v_top = np.maximum(v_nodes[:-1], v_nodes[1:])
    path_acc = (limits.path_accel - d2s * v_top ** 2) / np.maximum(nb_s, 1e-12)
    accel = np.minimum(limits.table_accel, np.maximum(path_acc, 0.05 * limits.path_accel)) * margin
    return v_nodes, accel


# ============================================================================ assessment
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


# ============================================================================ joint-space moves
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


# ============================================================================ the paper's test
def paper_continuous_path(params: RobotParams, table_position: float = 0.0, *, feed: float = 0.3,
                          rise: float = 0.08, n_points: int = 13) -> np.ndarray:
    """Waypoints (n_points, 3) m, world frame, of a tip path like the continuous test (Figs 11-13).

    From a straight arm with the table at ``table_position``, the tip path rises by ``rise`` m in
    the vertical X-Z plane and levels off again (a raised-cosine S over ``feed`` m along X), so
    that feeding about ``feed`` m of table travel bends the distal pitch joints alpha_4..alpha_6
    the most (to about 15-20 deg with the defaults; upward is negative alpha).
    """
    tip = float(table_position) + float(params.link_length_array().sum())
    x = np.linspace(0.0, feed, n_points + 1)[1:]
    z = rise * 0.5 * (1.0 - np.cos(np.pi * x / feed))
    return np.stack([tip + x, np.zeros_like(x), z], axis=1)
