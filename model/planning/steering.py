"""Steered follow-the-leader: a tip path that grows where the operator steers, and the chain on it.

:class:`SteeredPath` is the model of follow-the-leader teleoperation. It starts from the
robot's pose (the straight line along X through the proximal joint centres that are still on
it, then a C2 spline through the bent ones to the tip, as :func:`~model.planning.tip_path`
builds it) and then, for each step of the feed:

- **advance** ``ds`` m with a commanded curvature ``kappa`` (2,) 1/m in the tip frame: the
  path grows at the tip by a cubic piece whose position, tangent and second derivative continue
  the path's (so it stays C2), whose curvature moves towards the command by at most
  ``max_curvature_rate * ds`` (curvature is continuous: no kink at a change of steering) and
  never above ``1 / min_bend_radius`` (the sharpest curve the chain of finite links can follow
  within its joint limits); the table feeds by ``ds`` and every joint centre is placed on the
  path by :func:`~model.planning.follow_the_leader` (the body follows the tip);
- **retract** ``ds`` m: the table withdraws and the chain slides back along the path it came in
  by, down to where the session started (``start_table``), and no further. Advancing after a
  retract first cuts the path at the tip, so that the new steering acts where the tip is.

The tip frame: its x axis is the path's tangent at the tip; its y and z axes start as the last
link's (``Link_6``: on the straight arm, world y and z) and are carried along the path without
twist (parallel transport). ``kappa = (k_y, k_z)`` turns the heading towards the tip frame's +y
(yaw, left on the straight arm) and +z (pitch, up): :func:`curvature_from_steering` makes it
from heading rates (rad/s) and the feed speed (m/s); :func:`pursuit_rates` gives the rates that
steer towards a point ahead (as an operator steers through a ring, or a script does).

A step that would put a joint outside its limits or the table outside its travel is refused
(:class:`~model.planning.PlanningError` naming it) and changes nothing. SI units throughout.
"""

from __future__ import annotations

import math

import numpy as np

from model._path_kernels import _carry, _piece_arcs, _steer_piece
from model.kinematics import (KinematicsError, check_table_within_travel, check_within_limits, pose_from_angles,
                              world_joint_centres)
from model.params import N_JOINTS, RobotParams
from model.planning.errors import PlanningError
from model.planning.follow_the_leader import follow_the_leader
from model.planning.path import TipPath, _fit_spline

_X = np.array([1.0, 0.0, 0.0])

#: m of path kept ahead of the tip: the steering acts this far ahead (the tip's advance differs
#: from the table's by microns a step where the path bends)
LEAD = 1e-5

#: links of length over which the curvature may rise from 0 to its maximum (its rate's bound)
CURVATURE_RAMP_LINKS = 0.25

#: the fraction of a joint's limit the chain may use on the sharpest path it is let follow: the
#: rest is margin for a path whose curvature changes along a link (the chords then bend unevenly)
BEND_LIMIT_FRACTION = 0.9


def min_bend_radius(params: RobotParams, fraction: float = BEND_LIMIT_FRACTION) -> float:
    """The smallest radius (m) of a circular path the chain can follow with every joint within
    ``fraction`` of its limits.

    On a circle of radius R the joint centres (chord l_i apart) turn by asin(l_i / 2R) +
    asin(l_(i+1) / 2R) at joint i+1 (i = 1..5: the joints whose both links lie on the path; joint
    1's proximal link is the table's straight part), in any direction, and a universal joint
    bends least far along one of its own axes: the limit is the smaller of that joint's two
    angle limits. Solved for the largest R that any joint needs (bisection, to 1e-9 m)."""
    lengths = params.link_length_array()
    limits = np.abs(np.asarray(params.joint_limits, dtype=float)).reshape(N_JOINTS, 2, 2).min(axis=(1, 2))
    radius = 0.0
    for i in range(1, N_JOINTS):
        bend = fraction * float(limits[i])
        l_in, l_out = float(lengths[i]), float(lengths[i + 1])
        lo, hi = 0.5 * max(l_in, l_out), 1e3
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if math.asin(l_in / (2 * mid)) + math.asin(l_out / (2 * mid)) > bend:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-9:
                break
        radius = max(radius, hi)
    return radius


class _Pieces:
    """The path's cubic pieces in growable arrays: ``breaks`` (n+1,), ``coeffs`` (n, 4, 3) and the
    arc length at each break (each piece's arc computed once, when it is added). One slot more is
    kept for the straight run past the end that the chain solver looks along."""

    def __init__(self, breaks, coeffs):
        n = len(coeffs)
        cap = max(64, 2 * n)
        self.breaks = np.zeros(cap + 2)
        self.coeffs = np.zeros((cap + 1, 4, 3))
        self.arcs = np.zeros(cap + 2)
        self.n = 0
        self.breaks[0] = breaks[0]
        for k in range(n):
            self.append(coeffs[k], breaks[k + 1] - breaks[k])

    def append(self, c: np.ndarray, h: float) -> None:
        """A piece of parameter length ``h`` with power-basis coefficients ``c`` (4, 3)."""
        n = self.n
        if n + 2 > len(self.coeffs):
            grow = len(self.coeffs)
            self.breaks = np.concatenate([self.breaks, np.zeros(grow)])
            self.coeffs = np.concatenate([self.coeffs, np.zeros((grow, 4, 3))])
            self.arcs = np.concatenate([self.arcs, np.zeros(grow)])
        self.coeffs[n] = c
        self.breaks[n + 1] = self.breaks[n] + h
        seg = np.empty(1)
        _piece_arcs(self.breaks[n:n + 2], self.coeffs[n:n + 1], seg)
        self.arcs[n + 1] = self.arcs[n] + seg[0]
        self.n = n + 1

    def cut(self, u: float) -> None:
        """End the path at parameter ``u`` (inside its last piece or an earlier one)."""
        k = max(int(np.searchsorted(self.breaks[:self.n + 1], u, side="right")) - 1, 0)
        c, h = self.coeffs[k].copy(), u - self.breaks[k]
        self.n = k
        self.append(c, h)

    def end(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, first and second derivative (3,) at the end."""
        c, h = self.coeffs[self.n - 1], self.breaks[self.n] - self.breaks[self.n - 1]
        return (c[0] + h * (c[1] + h * (c[2] + h * c[3])), c[1] + h * (2.0 * c[2] + 3.0 * h * c[3]),
                2.0 * c[2] + 6.0 * h * c[3])

    def copy(self) -> "_Pieces":
        out = object.__new__(_Pieces)
        out.breaks, out.coeffs, out.arcs, out.n = self.breaks.copy(), self.coeffs.copy(), self.arcs.copy(), self.n
        return out

    def tip_path(self, line_start: float, straight: float, run: float, *, copy: bool) -> TipPath:
        """The path with a straight run of ``run`` m past its end: views of the arrays (the run
        written into their spare slot: for the owner's thread only), or with ``copy`` new arrays
        (the stored ones only read: safe beside the owner's appends)."""
        n = self.n
        breaks, coeffs, arcs = self.breaks[:n + 2], self.coeffs[:n + 1], self.arcs[:n + 2]
        if copy:
            breaks, coeffs, arcs = breaks.copy(), coeffs.copy(), arcs.copy()
        c, h = coeffs[n - 1], breaks[n] - breaks[n - 1]
        p, d = c[0] + h * (c[1] + h * (c[2] + h * c[3])), c[1] + h * (2.0 * c[2] + 3.0 * h * c[3])
        coeffs[n] = 0.0
        coeffs[n, 0], coeffs[n, 1] = p, d / np.linalg.norm(d)
        breaks[n + 1] = breaks[n] + run
        arcs[n + 1] = arcs[n] + run
        length = float(arcs[-2])
        return TipPath(breaks, coeffs, arcs, line_start, straight, breaks[-2:-1].copy(), np.array([length]),
                       length, length)


def curvature_from_steering(yaw_rate: float, pitch_rate: float, feed_speed: float) -> np.ndarray:
    """Curvature (2,) 1/m in the tip frame (y, z) that turns the heading at ``yaw_rate`` and
    ``pitch_rate`` (rad/s) while the tip advances at ``feed_speed`` (m/s, > 0)."""
    if not feed_speed > 0.0:
        raise ValueError(f"feed_speed must be positive to steer by (m/s); got {feed_speed!r}")
    return np.array([yaw_rate, pitch_rate], dtype=float) / feed_speed


def pursuit_rates(tip, frame, targets, feed_speed: float, *, max_rate: float = 1.0) -> tuple[float, float]:
    """Heading rates (yaw, pitch) rad/s that steer the tip at ``tip`` (3,) m with tip frame
    ``frame`` (3, 3: tangent, y, z as columns) towards the first of ``targets`` (K, 3) m at
    least 10 mm ahead of it, feeding at ``feed_speed`` m/s: pure pursuit, the arc through the
    target tangent to the heading (curvature ``2 d_perp / |d|^2``), each rate clipped to
    ``max_rate``. (0, 0) once no target is ahead: straight on. World frame, SI units."""
    tip = np.asarray(tip, dtype=float)
    frame = np.asarray(frame, dtype=float)
    for target in np.atleast_2d(np.asarray(targets, dtype=float)):
        d = target - tip
        if d @ frame[:, 0] > 0.01:
            kappa = 2.0 * np.array([d @ frame[:, 1], d @ frame[:, 2]]) / float(d @ d)
            rates = np.clip(kappa * feed_speed, -max_rate, max_rate)
            return float(rates[0]), float(rates[1])
    return 0.0, 0.0


class SteeredPath:
    """See the module docstring. ``angles`` (6, 2) rad and ``table`` m: the pose it starts from."""

    def __init__(self, angles, table: float, params: RobotParams, *, min_radius: float | None = None,
                 max_curvature_rate: float | None = None):
        a = check_within_limits(angles, params, name="start angles")
        table = float(check_table_within_travel(table, params, name="start table"))
        self.params = params
        self.min_radius = float(min_radius) if min_radius is not None else min_bend_radius(params)
        self.max_curvature = 1.0 / self.min_radius
        lengths = params.link_length_array()
        # by default the curvature may rise from 0 to its maximum over a quarter of a link length
        # (25 mm: at 20 mm/s the heading follows a change of steering within ~1 s)
        self.max_curvature_rate = (float(max_curvature_rate) if max_curvature_rate is not None
                                   else self.max_curvature / (CURVATURE_RAMP_LINKS * float(lengths[1:].min())))
        self.start_table = table
        self.start_angles = a.copy()
        self._build_start(a, table)
        self.table = table
        self._fed_to = table                 # the furthest table position fed to on this path
        self.angles = a.copy()
        #: O_m1..O_m7 (7, 3) m, world frame: the joint centres and the tip where the chain is now
        self.centres = world_joint_centres(a, table, params)
        self._start_centres = self.centres.copy()

    # ------------------------------------------------------------------ the start
    def _build_start(self, angles: np.ndarray, table: float) -> None:
        pose = pose_from_angles(angles, self.params)
        centres = pose.joint_centers + table * _X
        k = 0
        while k < N_JOINTS and np.abs(angles[k]).max() <= 1e-12:
            k += 1
        join = centres[k]                                    # the last joint centre on the X axis
        self.line_start = table
        self.straight = float(join[0] - table)
        first = np.zeros((1, 4, 3))
        first[0, 0] = [table, 0.0, 0.0]
        first[0, 1] = _X
        if k == N_JOINTS:                                    # a straight arm: the line is the path
            self._pieces = _Pieces([0.0, self.straight], first)
        else:
            b, coeffs, _ = _fit_spline(centres[k:], _X, np.full((N_JOINTS + 1 - k, 3), np.nan))
            self._pieces = _Pieces(np.concatenate([[0.0], b + self.straight]), np.concatenate([first, coeffs]))
        self._end_state()
        tip_axes = pose.link_frames[-1]
        tangent = self._d / np.linalg.norm(self._d)
        self._normals = np.empty((2, 3))                     # the last link's y, z made normal to the path
        _carry(tangent, tangent, np.ascontiguousarray(tip_axes[:, 1:].T), self._normals)
        self._retracted = False
        self._lead = 0.0                        # m of path ahead of the tip (curve parameter)
        self._run = 2.0 * float(self.params.link_length_array().max())

    def _end_state(self) -> None:
        """Position, first and second derivative (3,) at the path's end."""
        self._p, self._d, self._dd = self._pieces.end()

    # ------------------------------------------------------------------ reading
    @property
    def path(self) -> TipPath:
        """The path as it is now (the recorded part and the extension), with a straight run past
        its end for the chain solver to look beyond the tip."""
        return self._pieces.tip_path(self.line_start, self.straight, self._run, copy=True)

    @property
    def tip_frame(self) -> np.ndarray:
        """(3, 3): the tip frame's axes as columns (tangent, y, z) at the path's end, world frame."""
        t = self._d / np.linalg.norm(self._d)
        return np.column_stack([t, self._normals[0], self._normals[1]])

    @property
    def curvature(self) -> np.ndarray:
        """The path's curvature (2,) 1/m at its end, in the tip frame (y, z)."""
        speed2 = float(self._d @ self._d)
        normal = self._dd - self._d * (self._dd @ self._d) / speed2
        return self._normals @ normal / speed2

    @property
    def fed_to(self) -> float:
        """The furthest table position fed to on this path, m (where the recorded path ends)."""
        return self._fed_to

    @property
    def fed(self) -> float:
        """m the table has fed since the start (0 at the start, never below)."""
        return self.table - self.start_table

    # ------------------------------------------------------------------ moving
    def advance(self, ds: float, kappa) -> np.ndarray:
        """Feed ``ds`` m (> 0) steering towards curvature ``kappa`` (2,) 1/m in the tip frame;
        returns the new joint angles (6, 2) rad (``table`` has moved by ``ds``)."""
        ds = _positive_step(ds)
        target = np.ascontiguousarray(kappa, dtype=float)
        if target.shape != (2,) or not np.all(np.isfinite(target)):
            raise ValueError(f"kappa must be 2 finite numbers (1/m, tip frame y and z); got {kappa!r}")
        table = float(check_table_within_travel(self.table + ds, self.params, name="table feed"))
        saved = (self._pieces.copy() if self._retracted else self._pieces.n, self._p, self._d, self._dd,
                 self._normals)
        if self._retracted:
            self._cut_at_tip()
        # where the path bends, the tip advances a little more or less than the table (chords are
        # shorter than arcs): the path is extended to keep its end LEAD ahead of the tip, and
        # further if the tip would still run past it
        self._extend(max(ds + LEAD - self._lead, 0.1 * ds), target)
        try:
            angles, u_tip, centres = self._solve(table)
            for _ in range(3):
                overrun = u_tip - float(self._pieces.breaks[self._pieces.n])
                if overrun <= 0.0:
                    break
                self._extend(overrun + LEAD, target)
                angles, u_tip, centres = self._solve(table)
        except PlanningError:
            pieces, self._p, self._d, self._dd, self._normals = saved
            if isinstance(pieces, _Pieces):
                self._pieces = pieces
            else:
                self._pieces.n = pieces
            raise
        self.table, self.angles, self.centres, self._retracted, self._fed_to = table, angles, centres, False, table
        self._lead = float(self._pieces.breaks[self._pieces.n]) - u_tip
        return angles

    def retract(self, ds: float) -> np.ndarray:
        """Withdraw ``ds`` m (> 0) along the path, at most back to ``start_table``; returns the new
        joint angles (6, 2) rad. At the start it changes nothing."""
        ds = _positive_step(ds)
        return self.move_to(max(self.table - ds, self.start_table))

    def pose_at(self, tables) -> np.ndarray:
        """Joint angles (N, 6, 2) rad of the chain on the path at each table position (N,) m,
        between ``start_table`` and the furthest point fed (where the path is recorded); the
        state is kept."""
        t = np.atleast_1d(np.asarray(tables, dtype=float))
        if not np.all(np.isfinite(t)) or t.min() < self.start_table - 1e-12 or t.max() > self._fed_to + 1e-12:
            raise ValueError(f"table positions must lie on the recorded path, between {self.start_table:.6f} "
                             f"and {self._fed_to:.6f} m; got {t.min():.6f} to {t.max():.6f} m")
        res = follow_the_leader(self._pieces.tip_path(self.line_start, self.straight, self._run, copy=False),
                                t, self.params)
        if res.status.any():
            raise PlanningError("the chain cannot follow the path here (a joint centre has no place on it)",
                                reason="path")
        out = res.angles
        out[t == self.start_table] = self.start_angles
        return out

    def move_to(self, table: float) -> np.ndarray:
        """Put the table at ``table`` m on the recorded path (between ``start_table`` and the
        furthest point fed so far: a withdrawal, or a return along it); returns the joint angles
        (6, 2) rad. The next :meth:`advance` cuts the path there and steers on from it."""
        table = float(table)
        if not (math.isfinite(table) and self.start_table <= table <= self._fed_to + 1e-12):
            raise ValueError(f"table {table!r} m is off the recorded path ({self.start_table:.6f} to "
                             f"{self._fed_to:.6f} m)")
        if table == self.table:
            return self.angles
        if table == self.start_table:
            angles = self.start_angles.copy()       # exactly the start: no round-off left behind
            centres = self._start_centres.copy()
        else:
            angles, _, centres = self._solve(table)
        self.table, self.angles, self.centres, self._retracted = table, angles, centres, True
        return angles

    def _solve(self, table: float) -> tuple[np.ndarray, float, np.ndarray]:
        """The chain on the path at ``table`` m: joint angles (6, 2) rad, the tip's parameter and
        the joint centres (7, 3) m, world frame."""
        res = follow_the_leader(self._pieces.tip_path(self.line_start, self.straight, self._run, copy=False),
                                [table], self.params)
        if res.status[0]:
            raise PlanningError("the chain cannot follow the path here (a joint centre has no place on it)",
                                reason="path")
        try:
            angles = check_within_limits(res.angles[0], self.params, name="the chain on the path")
        except KinematicsError as exc:
            raise PlanningError(str(exc), reason="joint limit") from None
        return angles, float(res.centre_params[0, -1]), res.centres[0]

    def _cut_at_tip(self) -> None:
        """After a retract the path runs ahead of the tip: cut it at the tip's parameter."""
        res = follow_the_leader(self._pieces.tip_path(self.line_start, self.straight, self._run, copy=False),
                                [self.table], self.params)
        u_tip = float(res.centre_params[0, -1])
        if u_tip >= self._pieces.breaks[self._pieces.n] - 1e-12:
            return
        self._pieces.cut(u_tip)
        self._lead = 0.0
        old_tangent = self._d / np.linalg.norm(self._d)
        self._end_state()
        self._normals = self._carried(old_tangent)

    def _carried(self, old_tangent: np.ndarray) -> np.ndarray:
        """The tip frame's normals carried without twist from ``old_tangent`` to the current one."""
        out = np.empty((2, 3))
        _carry(old_tangent, self._d / np.linalg.norm(self._d), self._normals, out)
        return out

    def _extend(self, ds: float, target: np.ndarray) -> None:
        """One cubic piece of parameter length ``ds`` continuing the path's end to second order,
        its curvature ramped towards ``target`` (the compiled ``_steer_piece``)."""
        c, normals = np.empty((4, 3)), np.empty((2, 3))
        _steer_piece(self._p, self._d, self._dd, self._normals, target, float(ds), self.max_curvature,
                     self.max_curvature_rate, c, normals)
        self._pieces.append(c, ds)
        self._end_state()
        self._normals = normals


def _positive_step(ds) -> float:
    ds = float(ds)
    if not (math.isfinite(ds) and ds > 0.0):
        raise ValueError(f"ds must be a positive number of metres; got {ds!r}")
    return ds
