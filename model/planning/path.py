"""The C2 tip path in the world frame: :class:`TipPath` and :func:`tip_path`.

The path (:class:`TipPath`) is C2 and has two parts:

1. a straight line along +X from Link_0's proximal end through every joint centre of the
   current pose that is still on the X axis (joints 1..k straight: O_m1..O_m(k+1)); and
2. a cubic spline, tangent to X with zero curvature where the line ends, through the
   remaining joint centres of the current pose (the bent part of the current backbone, up to
   the tip O_m7) and then the waypoints, optionally with prescribed tip directions. Among all
   C2 cubic splines that meet these conditions it has the least bending energy
   ``int |P''(u)|^2 du`` (a natural spline when no directions are given).

Points, waypoints and directions are in the world frame (m); arc lengths ``s`` are m from
Link_0's proximal end. The spline evaluation, arc length and projection run in the compiled
kernels of :mod:`model._path_kernels`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline

from model._path_kernels import _arcs_from_params, _params_from_arcs, _piece_arcs, _project_batch
from model.kinematics import check_angles, pose_from_angles
from model.params import N_JOINTS, RobotParams
from model.planning.errors import PlanningError

_X = np.array([1.0, 0.0, 0.0])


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
