"""Kinematics by link eigenvectors (paper section 3, eqs 1-17).

Joint angles are arrays of shape ``(..., 6, 2)`` holding ``[alpha_i, beta_i]`` in rad; any
leading batch dimensions are carried through every function. The generalised coordinates
``q`` are the same numbers flattened to ``(..., 12)`` in the order alpha_1, beta_1, ...,
alpha_6, beta_6.

Frames are rotation matrices whose columns are the eigenvectors (u_ix, u_iy, u_iz) of a link
or (v_ix, v_iy, v_iz) of a hollow ring, in the global frame (origin at the proximal end of
Link_0, X along the straight arm, Z up). ``R_0 = I`` and ``R_i = R_(i-1) Ry(alpha_i)
Rz(beta_i)``, which is eqs 16-17; ``angles_from_pose`` is eqs 14-15.

The length of a cable in the gap of joint i, s_ij of eq 4, depends only on that joint's two
angles: ``P_ij - D_ij = R_(i-1) w_ij`` with ``w_ij = d (Q_i e_x + e_x) + r_d (Q_i - I) h_j``,
``Q_i = Ry(alpha_i) Rz(beta_i)`` and ``h_j = (0, cos psi_j, sin psi_j)``. Everything below
uses that local form; ``pose_from_angles`` gives the global holes of eq 5 as well.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from model import _cable_kernels
from model._kinematics_kernels import forward_chain
from model._per_params import per_params
from model.params import (
    ANGLE_NAMES,
    CABLE_JOINT,
    HOLE_ANGLES,
    JOINT_CABLES,
    N_CABLES,
    N_JOINTS,
    RobotParams,
)

#: (6, 18) bool: True where cable j runs through the gap of joint i (i <= t_j).
CABLE_IN_JOINT = (np.arange(1, N_JOINTS + 1)[:, None] <= CABLE_JOINT[None, :])
_COS_PSI = np.cos(HOLE_ANGLES)
_SIN_PSI = np.sin(HOLE_ANGLES)


class KinematicsError(ValueError):
    """Input that has no kinematic meaning: wrong shape, NaN, or no solution."""


class NoSolutionError(KinematicsError):
    """Cable lengths that no joint configuration reproduces."""

    def __init__(self, message: str, joint: int, residual: float):
        super().__init__(message)
        self.joint = joint
        self.residual = residual


@dataclass(frozen=True)
class Pose:
    """The geometry of the whole arm for one (or a batch of) configuration(s).

    Attributes (leading batch dimensions ``...`` omitted from the shapes):
      link_frames   (7, 3, 3)   columns u_ix, u_iy, u_iz of Link_0..Link_6
      ring_frames   (6, 3, 3)   columns v_ix, v_iy, v_iz of HR_1..HR_6
      joint_centers (7, 3)      O_m1..O_m6 and the tip O_m7, m
      disc_a        (6, 3)      O_a1..O_a6, distal disc centres of Link_0..Link_5, m
      disc_b        (7, 3)      O_b0..O_b6, proximal disc centres of Link_0..Link_6, m
      holes_p       (7, 18, 3)  P_0j..P_6j, holes on the proximal discs, m
      holes_d       (6, 18, 3)  D_1j..D_6j, holes on the distal discs of the parent links, m
    """

    link_frames: np.ndarray
    ring_frames: np.ndarray
    joint_centers: np.ndarray
    disc_a: np.ndarray
    disc_b: np.ndarray
    holes_p: np.ndarray
    holes_d: np.ndarray

    @property
    def tip(self) -> np.ndarray:
        """Tip position O_m7, shape (..., 3), m."""
        return self.joint_centers[..., -1, :]


# ---------------------------------------------------------------------------- checks
def check_angles(angles, *, name: str = "angles") -> np.ndarray:
    """Return ``angles`` as a float array of shape (..., 6, 2), or raise KinematicsError."""
    a = np.asarray(angles, dtype=float)
    if a.ndim < 2 or a.shape[-2:] != (N_JOINTS, 2):
        raise KinematicsError(
            f"{name} must have shape (..., 6, 2) holding [alpha_i, beta_i] in rad; got shape {a.shape}")
    if not np.isfinite(a.sum()):        # one reduction; an overflowing sum of finite values is caught below
        if np.all(np.isfinite(a)):
            return a
        bad = np.argwhere(~np.isfinite(a))[0]
        raise KinematicsError(f"{name} contains a non-finite value at {ANGLE_NAMES[2 * bad[-2] + bad[-1]]}"
                              f" (index {tuple(int(x) for x in bad)})")
    return a


def check_within_limits(angles, params: RobotParams, *, name: str = "angles",
                        tolerance: float = 1e-12) -> np.ndarray:
    """Check ``angles`` (..., 6, 2) against ``params.joint_limits``; raise naming the joint."""
    a = check_angles(angles, name=name)
    lim = params.joint_limit_array()
    low, high = lim[..., 0], lim[..., 1]
    over = (a < low - tolerance) | (a > high + tolerance)
    if np.any(over):
        idx = np.argwhere(over)[0]
        i, k = int(idx[-2]), int(idx[-1])
        value = a[tuple(idx)]
        raise KinematicsError(
            f"{name}: {ANGLE_NAMES[2 * i + k]} = {value:.6g} rad ({np.degrees(value):.3f} deg) is outside "
            f"its limits [{low[i, k]:.6g}, {high[i, k]:.6g}] rad")
    return a


def check_table_within_travel(table, params: RobotParams, *, name: str = "table target",
                              tolerance: float = 0.0) -> np.ndarray:
    """Check table position(s) ``table`` (m, a number or an array) against ``params.table_travel``;
    raise naming the first value outside it (or not finite). The one table check of the controller
    side: the loop, the API and the planner use it."""
    t = np.asarray(table, dtype=float)
    lo, hi = params.table_travel
    bad = ~np.isfinite(t) | (t < lo - tolerance) | (t > hi + tolerance)
    if np.any(bad):
        value = t.flat[int(np.flatnonzero(bad.ravel())[0])]
        raise KinematicsError(f"{name} {float(value)!r} m is outside the table travel [{lo:g}, {hi:g}] m")
    return t


# ---------------------------------------------------------------------------- rotations
def local_rotations(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ring and link rotations of each joint relative to the parent link.

    Returns ``(Ry(alpha_i), Ry(alpha_i) Rz(beta_i))``, each of shape (..., 6, 3, 3).
    """
    ca, sa = np.cos(angles[..., 0]), np.sin(angles[..., 0])
    cb, sb = np.cos(angles[..., 1]), np.sin(angles[..., 1])
    zero, one = np.zeros_like(ca), np.ones_like(ca)
    ry = np.stack([np.stack([ca, zero, sa], -1),
                   np.stack([zero, one, zero], -1),
                   np.stack([-sa, zero, ca], -1)], -2)
    q = np.stack([np.stack([ca * cb, -ca * sb, sa], -1),
                  np.stack([sb, cb, zero], -1),
                  np.stack([-sa * cb, sa * sb, ca], -1)], -2)
    return ry, q


def link_rotations(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global link frames (..., 7, 3, 3) and ring frames (..., 6, 3, 3) from angles (..., 6, 2)."""
    ry, q = local_rotations(angles)
    batch = angles.shape[:-2]
    links = np.empty(batch + (N_JOINTS + 1, 3, 3))
    links[..., 0, :, :] = np.eye(3)
    for i in range(N_JOINTS):
        links[..., i + 1, :, :] = links[..., i, :, :] @ q[..., i, :, :]
    rings = links[..., :-1, :, :] @ ry
    return links, rings


def world_joint_centres(angles, table, params: RobotParams) -> np.ndarray:
    """O_m1..O_m7 (..., 7, 3) m in the world frame, the tip last: ``pose_from_angles(angles)
    .joint_centers`` moved by the sliding table's position ``table`` (m, per batch entry) along X."""
    a = np.asarray(angles, dtype=float)
    if a.shape == (N_JOINTS, 2) and np.ndim(table) == 0:       # one pose: the compiled kernel
        out = np.empty((N_JOINTS + 1, 3))
        forward_chain(a, params.link_length_array(), np.empty((N_JOINTS + 1, 3, 3)), out,
                      np.empty((N_JOINTS, 2, 3)))
        out[:, 0] += float(table)
        return out
    links, _ = link_rotations(a)
    centres = np.cumsum(params.link_length_array()[:, None] * links[..., :, :, 0], axis=-2)
    centres[..., 0] += np.asarray(table, dtype=float)[..., None]
    return centres


def frames_from_link_directions(u_x) -> np.ndarray:
    """Link frames from the link eigenvectors u_1x..u_6x alone (eq 2).

    ``u_x`` has shape (..., 6, 3) (unit vectors, global frame); returns (..., 7, 3, 3) with
    Link_0's frame the identity. u_iz = (u_ix x u_(i-1)y)/|.|, u_iy = u_iz x u_ix.
    """
    u_x = np.asarray(u_x, dtype=float)
    batch = u_x.shape[:-2]
    frames = np.empty(batch + (N_JOINTS + 1, 3, 3))
    frames[..., 0, :, :] = np.eye(3)
    for i in range(N_JOINTS):
        ux = u_x[..., i, :] / np.linalg.norm(u_x[..., i, :], axis=-1, keepdims=True)
        uz = np.cross(ux, frames[..., i, :, 1])
        norm = np.linalg.norm(uz, axis=-1, keepdims=True)
        if np.any(norm < 1e-12):
            raise KinematicsError(f"u_{i + 1}x is parallel to u_{i}y: joint {i + 1} is at beta = 90 deg")
        uz = uz / norm
        frames[..., i + 1, :, 0] = ux
        frames[..., i + 1, :, 1] = np.cross(uz, ux)
        frames[..., i + 1, :, 2] = uz
    return frames


# ---------------------------------------------------------------------------- forward
def pose_from_angles(angles, params: RobotParams) -> Pose:
    """Link and ring frames, joint centres, disc centres and holes (eqs 1-6, 16-17)."""
    a = check_angles(angles)
    links, rings = link_rotations(a)
    lengths = params.link_length_array()
    d, r = params.disc_offset, params.hole_circle_radius
    u_x = links[..., :, :, 0]                               # (..., 7, 3)
    centers = np.cumsum(lengths[:, None] * u_x, axis=-2)    # O_m1..O_m7
    disc_a = centers[..., :-1, :] - d * u_x[..., :-1, :]    # O_ai = O_mi - d u_(i-1)x
    disc_b = np.empty_like(centers)
    disc_b[..., 0, :] = 0.0                                  # O_b0 = 0 (eq 5 initial values)
    disc_b[..., 1:, :] = centers[..., :-1, :] + d * u_x[..., 1:, :]
    # Hole offsets in the disc plane: r_d (cos psi_j u_y + sin psi_j u_z).
    offsets = r * (_COS_PSI[:, None] * links[..., :, None, :, 1] + _SIN_PSI[:, None] * links[..., :, None, :, 2])
    holes_p = disc_b[..., :, None, :] + offsets             # (..., 7, 18, 3)
    holes_d = disc_a[..., :, None, :] + offsets[..., :-1, :, :]
    if params.disc_geometry is not None:                    # as built: each disc its own offset and holes
        geometry = params.disc_geometry
        a, b = geometry.holes()                             # (6, 18, 3) from O_mi, parent / child frame
        off = np.asarray(geometry.offsets, dtype=float)
        disc_a = centers[..., :-1, :] - off[:, 0, None] * u_x[..., :-1, :]
        disc_b[..., 1:, :] = centers[..., :-1, :] + off[:, 1, None] * u_x[..., 1:, :]
        holes_d = centers[..., :-1, None, :] + np.einsum("...kmn,kjn->...kjm", links[..., :-1, :, :], a)
        holes_p = holes_p.copy()
        holes_p[..., 1:, :, :] = centers[..., :-1, None, :] + np.einsum("...kmn,kjn->...kjm", links[..., 1:, :, :], b)
    return Pose(links, rings, centers, disc_a, disc_b, holes_p, holes_d)


def angles_from_pose(pose: Pose) -> np.ndarray:
    """Joint angles (..., 6, 2) from the link frames of ``pose`` (eqs 14-15)."""
    frames = np.asarray(pose.link_frames)
    parent, child = frames[..., :-1, :, :], frames[..., 1:, :, 0]
    proj = np.einsum("...ki,...k->...i", parent, child)     # (Proj_x, Proj_y, Proj_z)
    alpha = -np.arctan2(proj[..., 2], proj[..., 0])
    beta = np.arctan2(proj[..., 1], np.hypot(proj[..., 0], proj[..., 2]))
    return np.stack([alpha, beta], axis=-1)


@per_params
def _coefficients(params: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """The hole-distance coefficients (K (6, 18), G (6, 18, 8)) of the robot's discs: the
    nominal design's, or its as-built ``disc_geometry``'s (:mod:`model._cable_kernels`)."""
    if params.disc_geometry is None:
        return _nominal_coefficients(params.disc_offset, params.hole_circle_radius)
    k0, g = _cable_kernels.hole_coefficients_from_holes(*params.disc_geometry.holes())
    k0.setflags(write=False)
    g.setflags(write=False)
    return k0, g


@lru_cache(maxsize=16)
def _nominal_coefficients(d: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    k0, g = _cable_kernels.hole_coefficients(d, r)
    k0.setflags(write=False)
    g.setflags(write=False)
    return k0, g


def _as_batch(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a.reshape(-1, N_JOINTS, 2))


def segment_lengths(angles, params: RobotParams) -> np.ndarray:
    """s_ij of eqs 4-6: hole distance across joint i for cable j, shape (..., 6, 18), m.

    Every entry is a geometric hole distance; cable j is physically present only where
    ``CABLE_IN_JOINT[i, j]`` (joint i+1 <= t_j). The straight arm gives 2d everywhere.
    """
    a = check_angles(angles)
    k0, g = _coefficients(params)
    flat = _as_batch(a)
    out = np.empty((flat.shape[0], N_JOINTS, N_CABLES))
    _cable_kernels.segment_lengths_batch(flat, k0, g, out)
    return out.reshape(a.shape[:-2] + (N_JOINTS, N_CABLES))


def cable_lengths(angles, params: RobotParams) -> np.ndarray:
    """Pseudo total cable lengths C_sj of eq 7, shape (..., 18), m."""
    a = check_angles(angles)
    k0, g = _coefficients(params)
    flat = _as_batch(a)
    out = np.empty((flat.shape[0], N_CABLES))
    _cable_kernels.cable_lengths_batch(flat, k0, g, out)
    return out.reshape(a.shape[:-2] + (N_CABLES,))


#: rad: the joint bend below which a cable cannot choose a side of its holes to hug (the bend is
#: smoothed there, as the simulator's E_fir is)
BEND_SMOOTHING = 0.01


def hole_play_shortening(angles, params: RobotParams) -> np.ndarray:
    """E_fir: how much shorter (..., 18) m each cable's path is than its hole distances say, from
    the radial play of the holes (``params.disc_geometry.plays``; zero without). A cable turned
    by theta in a hole of play delta hugs the inside of the bend and shortens by 2 delta
    sin(theta / 2); each hole of joint i's gap turns it by about gamma_i / 2, gamma_i =
    arccos(cos alpha_i cos beta_i), so gap i shortens every cable through it by 2 (delta_D +
    delta_P) sin(gamma_s / 4), gamma_s smoothed below :data:`BEND_SMOOTHING`."""
    a = check_angles(angles)
    plays = _joint_plays(params)
    if plays is None:
        return np.zeros(a.shape[:-2] + (N_CABLES,))
    return play_shortening(a, plays)


@per_params
def _joint_plays(params: RobotParams) -> np.ndarray | None:
    """Each joint's hole play (6,) m (its D and P holes' together), None on a robot without."""
    geometry = params.disc_geometry
    if geometry is None or not np.any(geometry.plays):
        return None
    return np.asarray(geometry.plays, dtype=float).sum(axis=1)


def play_shortening(angles: np.ndarray, joint_plays: np.ndarray) -> np.ndarray:
    """The E_fir shortening (..., 18) m of every cable for angles (..., 6, 2) rad and each
    joint's hole play ``joint_plays`` (6,) m (its D and P holes' together); unchecked, for
    callers that evaluate it many times (the calibration's fit). Compiled
    (:func:`model._cable_kernels.play_shortening_batch`)."""
    angles = np.asarray(angles, dtype=float)
    flat = _as_batch(angles)
    out = np.empty((flat.shape[0], N_CABLES))
    _cable_kernels.play_shortening_batch(flat, np.ascontiguousarray(joint_plays, dtype=float), BEND_SMOOTHING, out)
    return out.reshape(angles.shape[:-2] + (N_CABLES,))


def cable_path_lengths(angles, params: RobotParams) -> np.ndarray:
    """The cables' pseudo total lengths (..., 18) m as their paths run: :func:`cable_lengths`
    less the hole play's shortening (:func:`hole_play_shortening`, E_fir); equal to
    :func:`cable_lengths` on a robot without play."""
    lengths = cable_lengths(angles, params)
    plays = _joint_plays(params)
    if plays is None:
        return lengths
    return lengths - play_shortening(check_angles(angles), plays)


def cable_zero_lengths(params: RobotParams) -> np.ndarray:
    """C_s of the straight arm, shape (18,), m: 2d t_j per cable for the nominal design; for an
    as-built robot (``params.disc_geometry``) its discs' hole distances with the arm straight,
    which a calibration's encoder zeros are relative to (a D hole and its P hole off-axis from
    each other make the straight gap longer than 2d)."""
    if params.disc_geometry is None:
        return 2.0 * params.disc_offset * CABLE_JOINT.astype(float)
    return cable_path_lengths(np.zeros((N_JOINTS, 2)), params)


def segment_derivatives(angles, params: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Segment lengths s (..., 6, 18) and ds_ij/d(alpha_i, beta_i), shape (..., 6, 18, 2)."""
    a = check_angles(angles)
    k0, g = _coefficients(params)
    flat = _as_batch(a)
    s = np.empty((flat.shape[0], N_JOINTS, N_CABLES))
    ds = np.empty((flat.shape[0], N_JOINTS, N_CABLES, 2))
    _cable_kernels.segment_derivatives_batch(flat, k0, g, s, ds)
    batch = a.shape[:-2]
    return s.reshape(batch + (N_JOINTS, N_CABLES)), ds.reshape(batch + (N_JOINTS, N_CABLES, 2))


def cable_jacobian(angles, params: RobotParams) -> np.ndarray:
    """Analytic dC_s/dq, shape (..., 18, 12), q ordered alpha_1, beta_1, ..., alpha_6, beta_6."""
    _, ds = segment_derivatives(angles, params)
    ds = ds * CABLE_IN_JOINT[..., None]                      # (..., 6, 18, 2)
    jac = np.swapaxes(ds, -3, -2)                            # (..., 18, 6, 2)
    return jac.reshape(jac.shape[:-2] + (2 * N_JOINTS,))


# ---------------------------------------------------------------------------- inverse
@dataclass(frozen=True)
class CableSolution:
    """Result of :func:`solve_cable_lengths` for one configuration.

    ``angles`` (6, 2) rad; ``slack`` the sorted 0-based indices of cables left out of the
    solve as slack; ``residuals`` (6,) the largest length mismatch of each joint's tensioned
    cables, m; ``iterations`` (6,) Newton steps per joint.
    """

    angles: np.ndarray
    slack: tuple[int, ...]
    residuals: np.ndarray
    iterations: np.ndarray


def _joint_newton(target, cables, x0, k0, g, tol, max_iter):
    x = np.empty(2)
    res, it = _cable_kernels.solve_joint(np.ascontiguousarray(target, dtype=float), np.asarray(cables, dtype=np.int64),
                                np.asarray(x0, dtype=float), k0, g, tol, max_iter, x)
    return x, float(res), int(it)


def _joint_segment_lengths(x, k0, g) -> np.ndarray:
    out = np.empty(N_CABLES)
    _cable_kernels.joint_segment_lengths(np.asarray(x, dtype=float), k0, g, out)
    return out


def solve_cable_lengths(lengths, params: RobotParams, guess=None, slack=None, *,
                        consistency_tol: float = 1e-7, angle_tol: float = 1e-13,
                        max_iter: int = 30) -> CableSolution:
    """Joint angles from pseudo total cable lengths (eqs 8-13), joint by joint from the base.

    ``lengths`` (18,) m are C_s values (see :func:`cable_lengths`). For joint i, eq 8 strips
    the segments of joints 1..i-1 (already solved) off its three cables, then Gauss-Newton
    finds (alpha_i, beta_i); the largest mismatch of the cables used is the consistency check
    of the paper's third equation and must be below ``consistency_tol`` (m).

    Slack cables (section 3.1): ``slack`` names 0-based cable indices known to be slack (from
    the force transducers); a joint with one of them is solved from its other two cables, a
    joint with two or more has no solution. When a joint is inconsistent and ``slack`` does
    not name it, a ``guess`` (6, 2) lets the solver take the consistent one-slack solution
    nearest to the guess: a slack cable is longer than its hole distance, never shorter.
    Raises :class:`NoSolutionError` naming the joint and the residual otherwise.
    """
    c_s = np.asarray(lengths, dtype=float)
    if c_s.shape != (N_CABLES,):
        raise KinematicsError(f"lengths must have shape (18,) in m; got shape {c_s.shape}")
    if not np.all(np.isfinite(c_s)):
        raise KinematicsError(f"lengths contains a non-finite value at cable C{int(np.argmax(~np.isfinite(c_s))) + 1}")
    g = None if guess is None else check_angles(guess, name="guess")
    if g is not None and g.shape != (N_JOINTS, 2):
        raise KinematicsError(f"guess must have shape (6, 2); got {g.shape}")
    slack_set = set() if slack is None else {int(j) for j in slack}
    if any(not 0 <= j < N_CABLES for j in slack_set):
        raise KinematicsError(f"slack must hold 0-based cable indices 0..17; got {sorted(slack_set)}")
    k0, gc = _coefficients(params)
    x0 = np.zeros((N_JOINTS, 2)) if g is None else np.ascontiguousarray(g)
    angles = np.empty((N_JOINTS, 2))
    residuals = np.empty(N_JOINTS)
    iterations = np.empty(N_JOINTS, dtype=np.int64)
    if not slack_set:
        # Regular case, all compiled: every cable tensioned.
        _cable_kernels.solve_all_joints(c_s, x0, k0, gc, angle_tol, max_iter, angles, residuals, iterations)
        if residuals.max() <= consistency_tol:
            return CableSolution(angles, (), residuals, iterations)
    found_slack: list[int] = []
    used = np.zeros(N_CABLES)                 # sum of solved segments of each cable so far
    for i in range(N_JOINTS):
        cables = JOINT_CABLES[i]
        target = c_s[cables] - used[cables]   # eq 8
        known = [j for j in cables if j in slack_set]
        if len(known) >= 2:
            raise NoSolutionError(
                f"joint {i + 1}: cables {', '.join(f'C{j + 1}' for j in known)} are slack; "
                f"with fewer than two tensioned cables the joint angles cannot be found (section 3.1)",
                joint=i + 1, residual=float("nan"))
        if known:
            keep = np.array([k for k, j in enumerate(cables) if j not in slack_set])
            x, res, it = _joint_newton(target[keep], cables[keep], x0[i], k0[i], gc[i], angle_tol, max_iter)
            found_slack.extend(known)
        else:
            x, res, it = _joint_newton(target, cables, x0[i], k0[i], gc[i], angle_tol, max_iter)
            if res > consistency_tol and g is not None:
                best = _nearest_one_slack(target, cables, g[i], k0[i], gc[i], angle_tol, max_iter, consistency_tol)
                if best is not None:
                    x, res, it, omitted = best
                    found_slack.append(omitted)
        if res > consistency_tol:
            raise NoSolutionError(
                f"joint {i + 1}: no joint angles reproduce the lengths of cables "
                f"C{cables[0] + 1}, C{cables[1] + 1}, C{cables[2] + 1}; residual {res:.3e} m exceeds "
                f"{consistency_tol:.1e} m (a slack cable? name it in `slack` or give a `guess`)",
                joint=i + 1, residual=res)
        angles[i] = x
        residuals[i] = res
        iterations[i] = it
        # This joint's segments of every cable that passes it, for the next joints' eq 8.
        used += _joint_segment_lengths(x, k0[i], gc[i]) * (CABLE_JOINT > i + 1)
    return CableSolution(angles, tuple(sorted(found_slack)), residuals, iterations)


def _nearest_one_slack(target, cables, guess_i, k0, g, angle_tol, max_iter, consistency_tol):
    """Try each cable of a joint as the slack one; keep the admissible solution nearest the guess.

    Returns (angles (2,), residual, iterations, slack cable index) or None.
    """
    best = None
    for k in range(3):
        keep = np.array([m for m in range(3) if m != k])
        x, res, it = _joint_newton(target[keep], cables[keep], guess_i, k0, g, angle_tol, max_iter)
        if res > consistency_tol:
            continue
        # A slack cable has more length than its hole distance needs, never less.
        if target[k] < _joint_segment_lengths(x, k0, g)[cables[k]] - consistency_tol:
            continue
        dist = float(np.abs(x - guess_i).sum())
        if best is None or dist < best[0]:
            best = (dist, x, res, it, int(cables[k]))
    return None if best is None else best[1:]


def angles_from_cable_lengths(lengths, params: RobotParams, guess=None, slack=None,
                              **kwargs) -> np.ndarray:
    """Joint angles (6, 2) rad from pseudo total cable lengths (18,) m; see :func:`solve_cable_lengths`.

    A batch (..., 18) is solved configuration by configuration and returns (..., 6, 2).
    """
    c_s = np.asarray(lengths, dtype=float)
    if c_s.ndim > 1:
        flat = c_s.reshape(-1, c_s.shape[-1])
        gflat = None if guess is None else np.broadcast_to(np.asarray(guess, float), c_s.shape[:-1] + (N_JOINTS, 2)).reshape(-1, N_JOINTS, 2)
        out = [solve_cable_lengths(flat[k], params, None if gflat is None else gflat[k], slack, **kwargs).angles
               for k in range(flat.shape[0])]
        return np.asarray(out).reshape(c_s.shape[:-1] + (N_JOINTS, 2))
    return solve_cable_lengths(c_s, params, guess, slack, **kwargs).angles
