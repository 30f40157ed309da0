"""Tip inverse kinematics for teleoperation: a tip target (and optionally a direction) to joint angles.

Method: Levenberg-Marquardt damped least squares on the 12 joint angles, warm-started from
the current angles and kept inside the joint limits (a bound that the step pushes against
is frozen for that step; the step is clipped to the box). Each step is the minimum-norm
damped step ``dq = J^T (J J^T + lambda^2 I)^-1 e``, so the solution stays near the start and
moves continuously with the target; the damping grows when a step does not reduce the error
and shrinks when it does. The straight arm is singular for motion along X: if the iteration
stalls there it bends the arm by a fixed, tiny pitch before going on (deterministic).

The Jacobian is analytic: joint i's pitch axis is u_(i-1)y, its yaw axis the ring's v_iz,
both through O_mi; d(tip)/dq = axis x (O_m7 - O_mi) and d(u_6x)/dq = axis x u_6x.

Frames: the kinematics' global frame (on the sliding table). For a world-frame target
subtract ``table_position * X`` first. Never returns an approximation: when the target is
not met within ``tolerance`` it raises :class:`UnreachableError` with the remaining distance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from model._kinematics_kernels import forward_chain as _forward
from model.kinematics import check_angles
from model.params import N_JOINTS, RobotParams

#: Length that weighs a direction error (rad) against a position error (m).
DIRECTION_WEIGHT = 0.1


class UnreachableError(ValueError):
    """The tip target cannot be reached within tolerance from the current pose.

    ``distance`` m remaining between tip and target; ``direction_error`` rad (NaN when no
    direction was asked); ``target`` (3,) m; ``closest`` (6, 2) the best angles found (not a
    solution: for display only).
    """

    def __init__(self, message: str, *, target, distance: float, direction_error: float = float("nan"),
                 closest=None):
        super().__init__(message)
        self.target = np.asarray(target, dtype=float)
        self.distance = float(distance)
        self.direction_error = float(direction_error)
        self.closest = closest


@njit(cache=True)
def _residual(q, target, direction, use_dir, w, lengths, rot, centres, axes, e):
    _forward(q, lengths, rot, centres, axes)
    cost = 0.0
    for r in range(3):
        e[r] = target[r] - centres[6, r]
        cost += e[r] * e[r]
    if use_dir:
        for r in range(3):
            e[3 + r] = w * (direction[r] - rot[6, r, 0])
            cost += e[3 + r] * e[3 + r]
    return cost


@njit(cache=True)
def _jacobian(centres, rot, axes, use_dir, w, jac):
    for i in range(N_JOINTS):
        lx = centres[6, 0] - centres[i, 0]
        ly = centres[6, 1] - centres[i, 1]
        lz = centres[6, 2] - centres[i, 2]
        for k in range(2):
            ax, ay, az = axes[i, k, 0], axes[i, k, 1], axes[i, k, 2]
            col = 2 * i + k
            jac[0, col] = ay * lz - az * ly
            jac[1, col] = az * lx - ax * lz
            jac[2, col] = ax * ly - ay * lx
            if use_dir:
                ux, uy, uz = rot[6, 0, 0], rot[6, 1, 0], rot[6, 2, 0]
                jac[3, col] = w * (ay * uz - az * uy)
                jac[4, col] = w * (az * ux - ax * uz)
                jac[5, col] = w * (ax * uy - ay * ux)


@njit(cache=True)
def _solve(q0, target, direction, use_dir, w, lo, hi, lengths, pos_tol, dir_tol, max_iter, q_out):
    """Returns (position error m, direction error rad, iterations)."""
    m = 6 if use_dir else 3
    rot = np.empty((7, 3, 3))
    centres = np.empty((7, 3))
    axes = np.empty((6, 2, 3))
    e = np.zeros(6)
    e_try = np.zeros(6)
    jac = np.zeros((6, 12))
    q = np.empty((6, 2))
    q_try = np.empty((6, 2))
    for i in range(6):
        for k in range(2):
            q[i, k] = min(max(q0[i, k], lo[i, k]), hi[i, k])
    cost = _residual(q, target, direction, use_dir, w, lengths, rot, centres, axes, e)
    lam = 1e-2
    nudged = False
    it = 0
    free = np.ones(12, dtype=np.bool_)
    dq = np.zeros(12)
    a = np.zeros((m, m))
    for it in range(max_iter):
        pos_err = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
        dir_err = 0.0
        if use_dir:
            dir_err = math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2) / w
        if pos_err <= pos_tol and dir_err <= dir_tol:
            break
        _jacobian(centres, rot, axes, use_dir, w, jac)
        for c in range(12):
            free[c] = True
        for _pass in range(4):
            for r in range(m):
                for s in range(m):
                    acc = lam * lam if r == s else 0.0
                    for c in range(12):
                        if free[c]:
                            acc += jac[r, c] * jac[s, c]
                    a[r, s] = acc
            y = np.linalg.solve(a, e[:m])
            changed = False
            for c in range(12):
                if free[c]:
                    acc = 0.0
                    for r in range(m):
                        acc += jac[r, c] * y[r]
                    dq[c] = acc
                else:
                    dq[c] = 0.0
                i, k = c // 2, c % 2
                if free[c] and ((q[i, k] >= hi[i, k] and dq[c] > 0.0) or (q[i, k] <= lo[i, k] and dq[c] < 0.0)):
                    free[c] = False
                    changed = True
            if not changed:
                break
        big = 0.0
        for c in range(12):
            big = max(big, abs(dq[c]))
        if big < 1e-14:
            if not nudged:
                # Stalled on a singular pose (e.g. the straight arm pulled along X): bend slightly.
                nudged = True
                for i in range(6):
                    q[i, 0] = min(max(q[i, 0] + 1e-3, lo[i, 0]), hi[i, 0])
                cost = _residual(q, target, direction, use_dir, w, lengths, rot, centres, axes, e)
                continue
            break
        scale = 0.25 / big if big > 0.25 else 1.0
        for c in range(12):
            i, k = c // 2, c % 2
            q_try[i, k] = min(max(q[i, k] + scale * dq[c], lo[i, k]), hi[i, k])
        cost_try = _residual(q_try, target, direction, use_dir, w, lengths, rot, centres, axes, e_try)
        if cost_try < cost:
            for i in range(6):
                for k in range(2):
                    q[i, k] = q_try[i, k]
            for r in range(6):
                e[r] = e_try[r]
            cost = cost_try
            lam = max(lam * 0.3, 1e-7)
        else:
            lam *= 5.0
            if lam > 1e3:
                break
            _forward(q, lengths, rot, centres, axes)        # restore the frames of q
    _forward(q, lengths, rot, centres, axes)
    pos_err = math.sqrt((target[0] - centres[6, 0]) ** 2 + (target[1] - centres[6, 1]) ** 2
                        + (target[2] - centres[6, 2]) ** 2)
    dir_err = 0.0
    if use_dir:
        dot = direction[0] * rot[6, 0, 0] + direction[1] * rot[6, 1, 0] + direction[2] * rot[6, 2, 0]
        dir_err = math.acos(min(1.0, max(-1.0, dot)))
    for i in range(6):
        for k in range(2):
            q_out[i, k] = q[i, k]
    return pos_err, dir_err, it


def tip_jacobian(angles, params: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Tip position (3,) m and its Jacobian d(O_m7)/dq (3, 12) m/rad, q ordered alpha_1, beta_1, ..."""
    q = np.ascontiguousarray(check_angles(angles), dtype=float)
    rot = np.empty((7, 3, 3))
    centres = np.empty((7, 3))
    axes = np.empty((6, 2, 3))
    _forward(q, params.link_length_array(), rot, centres, axes)
    jac = np.zeros((6, 12))
    _jacobian(centres, rot, axes, False, 1.0, jac)
    return centres[6].copy(), jac[:3].copy()


def _kernel_array(a) -> np.ndarray:
    """A writable, C-contiguous float64 copy: the one array type the kernels are compiled for."""
    return np.array(a, dtype=np.float64, order="C")


def solve_tip_ik(target, current, params: RobotParams, direction=None, *, tolerance: float = 5e-4,
                 direction_tolerance: float = math.radians(0.5), max_iter: int = 200,
                 converge: float = 1e-7) -> np.ndarray:
    """Joint angles (6, 2) rad, near ``current`` (6, 2), that put the tip O_m7 on ``target`` (3,) m.

    ``target`` and ``direction`` (the tip link's axis u_6x, any length) are in the kinematics'
    frame on the sliding table. The iteration runs to ``converge`` m (and rad); the result is
    returned only if it is within ``tolerance`` m and ``direction_tolerance`` rad, else
    :class:`UnreachableError` is raised with the remaining distance. The result is always
    within the joint limits.
    """
    x = np.asarray(target, dtype=float)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise ValueError(f"target must be 3 finite numbers (m); got {target!r}")
    q0 = check_angles(current, name="current")
    if q0.shape != (N_JOINTS, 2):
        raise ValueError(f"current must have shape (6, 2); got {q0.shape}")
    use_dir = direction is not None
    d = np.zeros(3)
    if use_dir:
        d = np.asarray(direction, dtype=float)
        norm = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
        if not (np.all(np.isfinite(d)) and norm > 1e-12):
            raise ValueError(f"direction must be a finite non-zero 3-vector; got {direction!r}")
        d = d / norm
    lengths = params.link_length_array()
    reach = float(lengths[1:].sum())
    from_base = float(np.linalg.norm(x - np.array([lengths[0], 0.0, 0.0])))
    if from_base > reach + tolerance:
        raise UnreachableError(
            f"tip target {np.round(x, 4).tolist()} m is {from_base - reach:.4f} m beyond the arm's reach "
            f"({reach:.4f} m from O_m1); move the table or the target", target=x, distance=from_base - reach)
    lim = params.joint_limit_array()
    out = np.empty((N_JOINTS, 2))
    # fresh writable C arrays: numba types read-only arrays (the loop's snapshots) differently and
    # would compile _solve again, for seconds, on the first call from the service
    pos_err, dir_err, _ = _solve(_kernel_array(q0), _kernel_array(x), _kernel_array(d), use_dir, DIRECTION_WEIGHT,
                                 _kernel_array(lim[..., 0]), _kernel_array(lim[..., 1]), _kernel_array(lengths),
                                 converge, converge, int(max_iter), out)
    if pos_err > tolerance or (use_dir and dir_err > direction_tolerance):
        what = f"{pos_err * 1e3:.2f} mm from the target"
        if use_dir:
            what += f" and {math.degrees(dir_err):.2f} deg off the direction"
        raise UnreachableError(
            f"tip target {np.round(x, 4).tolist()} m{' with that direction' if use_dir else ''} is not reachable "
            f"within the joint limits from the current pose: the closest tip found is {what} (tolerance "
            f"{tolerance * 1e3:.2f} mm{f', {math.degrees(direction_tolerance):.2f} deg' if use_dir else ''})",
            target=x, distance=pos_err, direction_error=dir_err if use_dir else float("nan"), closest=out)
    return out
