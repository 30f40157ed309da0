"""Compiled kernels of the cable geometry (numba, ``nopython``): hole distances, segment and cable
lengths and their derivatives for joint angles, and the joint angles for measured cable lengths.

The public, validated functions live in :mod:`model.kinematics` and :mod:`model.dynamics`;
these kernels take plain arrays and trust their shapes.

Hole-distance form used here: for joint i's angles (alpha, beta) and hole j,
``s_ij^2 = K_ij + G_ij . f(alpha, beta)`` where ``f`` holds the eight distinct
entries of ``Q = Ry(alpha) Rz(beta)``::

    f = [ca cb, ca sb, sa, sb, cb, sa cb, sa sb, ca]

and, for the nominal design, ``K_ij = 2 (d^2 + r^2)`` and ``G_ij = 2 [d^2, -d r c, d r s, -d r c,
-r^2 c^2, d r s, -r^2 s c, -r^2 s^2]`` with ``c, s = cos psi_j, sin psi_j``. It follows from
``w = Q (d e_x + r h) + (d e_x - r h)``, so ``|w|^2 = |p|^2 + |m|^2 + 2 m^T Q p``: linear in
Q. Any as-built hole positions keep the form, with K and G per joint and hole
(:func:`hole_coefficients_from_holes`): the kernels take K (6, 18) and G (6, 18, 8), and the
per-joint inner functions one joint's rows, K (18,) and G (18, 8). ``tests/model`` checks it
against the literal eqs 4-6 (global hole positions from ``pose_from_angles``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from model.params import CABLE_JOINT, HOLE_ANGLES, N_CABLES, N_JOINTS


def hole_coefficients(d: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, G) of the nominal design: s_ij^2 = K[i, j] + G[i, j] . f(alpha_i, beta_i); K has shape
    (6, 18), G (6, 18, 8), the same for every joint."""
    c, s = np.cos(HOLE_ANGLES), np.sin(HOLE_ANGLES)
    g = 2.0 * np.stack([np.full_like(c, d * d), -d * r * c, d * r * s, -d * r * c,
                        -r * r * c * c, d * r * s, -r * r * s * c, -r * r * s * s], axis=-1)
    return (np.full((N_JOINTS, N_CABLES), 2.0 * (d * d + r * r)),
            np.ascontiguousarray(np.broadcast_to(g, (N_JOINTS, N_CABLES, 8))))


def hole_coefficients_from_holes(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, G) for any hole positions: ``a`` (6, 18, 3) the D-side holes in the parent link's frame,
    ``b`` (6, 18, 3) the P-side holes in the child link's frame, both from the joint centre, m.

    ``s^2 = |Q b - a|^2 = |a|^2 + |b|^2 - 2 a^T Q b`` is linear in the entries of Q, whose
    entry (1, 2) is zero; with ``Q = [[f0, -f1, f2], [f3, f4, 0], [-f5, f6, f7]]`` the
    coefficients of f are those below. The nominal design gives :func:`hole_coefficients`.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    g = np.empty(a.shape[:-1] + (8,))
    g[..., 0] = -2.0 * a[..., 0] * b[..., 0]
    g[..., 1] = 2.0 * a[..., 0] * b[..., 1]
    g[..., 2] = -2.0 * a[..., 0] * b[..., 2]
    g[..., 3] = -2.0 * a[..., 1] * b[..., 0]
    g[..., 4] = -2.0 * a[..., 1] * b[..., 1]
    g[..., 5] = 2.0 * a[..., 2] * b[..., 0]
    g[..., 6] = -2.0 * a[..., 2] * b[..., 1]
    g[..., 7] = -2.0 * a[..., 2] * b[..., 2]
    return np.ascontiguousarray((a * a).sum(-1) + (b * b).sum(-1)), np.ascontiguousarray(g)


#: 1-based joint each cable ends on, as int64 for the kernels.
_T = CABLE_JOINT.astype(np.int64)


@njit(cache=True, nogil=True)
def features(alpha: float, beta: float, f: np.ndarray) -> None:
    ca, sa, cb, sb = math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta)
    f[0] = ca * cb
    f[1] = ca * sb
    f[2] = sa
    f[3] = sb
    f[4] = cb
    f[5] = sa * cb
    f[6] = sa * sb
    f[7] = ca


@njit(cache=True, nogil=True)
def features_with_derivatives(alpha: float, beta: float, f, fa, fb) -> None:
    ca, sa, cb, sb = math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta)
    f[0] = ca * cb;  fa[0] = -sa * cb;  fb[0] = -ca * sb
    f[1] = ca * sb;  fa[1] = -sa * sb;  fb[1] = ca * cb
    f[2] = sa;       fa[2] = ca;        fb[2] = 0.0
    f[3] = sb;       fa[3] = 0.0;       fb[3] = cb
    f[4] = cb;       fa[4] = 0.0;       fb[4] = -sb
    f[5] = sa * cb;  fa[5] = ca * cb;   fb[5] = -sa * sb
    f[6] = sa * sb;  fa[6] = ca * sb;   fb[6] = sa * cb
    f[7] = ca;       fa[7] = -sa;       fb[7] = 0.0


@njit(cache=True, nogil=True)
def segment_lengths_batch(angles: np.ndarray, k0: np.ndarray, g: np.ndarray, out: np.ndarray) -> None:
    """angles (n, 6, 2) -> out (n, 6, 18): every hole distance s_ij."""
    f = np.empty(8)
    for b in range(angles.shape[0]):
        for i in range(N_JOINTS):
            features(angles[b, i, 0], angles[b, i, 1], f)
            for j in range(N_CABLES):
                acc = k0[i, j]
                for m in range(8):
                    acc += g[i, j, m] * f[m]
                out[b, i, j] = math.sqrt(acc)


@njit(cache=True, nogil=True)
def cable_lengths_batch(angles: np.ndarray, k0: np.ndarray, g: np.ndarray, out: np.ndarray) -> None:
    """angles (n, 6, 2) -> out (n, 18): pseudo total lengths C_s (eq 7), present segments only."""
    f = np.empty(8)
    for b in range(angles.shape[0]):
        for j in range(N_CABLES):
            out[b, j] = 0.0
        for i in range(N_JOINTS):
            features(angles[b, i, 0], angles[b, i, 1], f)
            for j in range(N_CABLES):
                if _T[j] >= i + 1:
                    acc = k0[i, j]
                    for m in range(8):
                        acc += g[i, j, m] * f[m]
                    out[b, j] += math.sqrt(acc)


@njit(cache=True, nogil=True)
def play_shortening_batch(angles: np.ndarray, plays: np.ndarray, smoothing: float, out: np.ndarray) -> None:
    """angles (n, 6, 2), each joint's hole play ``plays`` (6,) m -> out (n, 18): E_fir, every
    cable through joint i shortened by 2 plays_i sin(gamma_s / 4) (see
    :func:`model.kinematics.hole_play_shortening`)."""
    for b in range(angles.shape[0]):
        for j in range(N_CABLES):
            out[b, j] = 0.0
        for i in range(N_JOINTS):
            c = math.cos(angles[b, i, 0]) * math.cos(angles[b, i, 1])
            gamma = math.acos(min(max(c, -1.0), 1.0))
            smooth = math.sqrt(gamma * gamma + smoothing * smoothing) - smoothing
            short = 2.0 * plays[i] * math.sin(0.25 * smooth)
            for j in range(N_CABLES):
                if _T[j] >= i + 1:
                    out[b, j] += short


@njit(cache=True, nogil=True)
def hole_distance_and_gradient(k0, g, j: int, f, fa, fb) -> tuple:
    """(s, ds/dalpha, ds/dbeta) of hole ``j`` for the features ``f`` of a joint's rotation and their
    derivatives ``fa``, ``fb`` (:func:`features_with_derivatives`): s = sqrt(k0[j] + g[j] . f),
    ``k0`` (18,) and ``g`` (18, 8) that joint's rows. The inner step of the segment derivatives,
    the joint solve and the inverse dynamics."""
    acc = k0[j]
    da = 0.0
    db = 0.0
    for m in range(8):
        acc += g[j, m] * f[m]
        da += g[j, m] * fa[m]
        db += g[j, m] * fb[m]
    s = math.sqrt(acc)
    return s, 0.5 * da / s, 0.5 * db / s


@njit(cache=True, nogil=True)
def segment_derivatives_batch(angles, k0, g, s_out, ds_out) -> None:
    """angles (n, 6, 2) -> s (n, 6, 18) and ds/d(alpha_i, beta_i) (n, 6, 18, 2)."""
    f = np.empty(8)
    fa = np.empty(8)
    fb = np.empty(8)
    for b in range(angles.shape[0]):
        for i in range(N_JOINTS):
            features_with_derivatives(angles[b, i, 0], angles[b, i, 1], f, fa, fb)
            for j in range(N_CABLES):
                s_out[b, i, j], ds_out[b, i, j, 0], ds_out[b, i, j, 1] = hole_distance_and_gradient(k0[i], g[i], j, f,
                                                                                                   fa, fb)


@njit(cache=True, nogil=True)
def solve_joint(target: np.ndarray, cables: np.ndarray, x0: np.ndarray, k0: np.ndarray, g: np.ndarray,
                tol: float, max_iter: int, x_out: np.ndarray) -> tuple:
    """Gauss-Newton for one joint: (alpha, beta) whose hole distances of ``cables`` equal ``target``;
    ``k0`` (18,) and ``g`` (18, 8) are the joint's rows.

    Returns (largest |residual| in m, iterations); the solution is written to ``x_out`` (2,).
    """
    f = np.empty(8)
    fa = np.empty(8)
    fb = np.empty(8)
    a = x0[0]
    b = x0[1]
    n = cables.shape[0]
    it = 0
    for it in range(1, max_iter + 1):
        features_with_derivatives(a, b, f, fa, fb)
        h00 = 0.0
        h01 = 0.0
        h11 = 0.0
        r0 = 0.0
        r1 = 0.0
        for c in range(n):
            s, ja, jb = hole_distance_and_gradient(k0, g, cables[c], f, fa, fb)
            res = target[c] - s
            h00 += ja * ja
            h01 += ja * jb
            h11 += jb * jb
            r0 += ja * res
            r1 += jb * res
        det = h00 * h11 - h01 * h01
        if det == 0.0 or not math.isfinite(det):
            break
        step_a = (h11 * r0 - h01 * r1) / det
        step_b = (h00 * r1 - h01 * r0) / det
        # Keep a step from leaving the physical range (|angle| < pi/2).
        scale = 1.0
        big = max(abs(step_a), abs(step_b))
        if big > 0.3:
            scale = 0.3 / big
        a += scale * step_a
        b += scale * step_b
        if big < tol:
            break
    features(a, b, f)
    worst = 0.0
    for c in range(n):
        j = cables[c]
        acc = k0[j]
        for m in range(8):
            acc += g[j, m] * f[m]
        res = abs(target[c] - math.sqrt(acc))
        if res > worst:
            worst = res
    x_out[0] = a
    x_out[1] = b
    return worst, it


@njit(cache=True, nogil=True)
def joint_segment_lengths(x: np.ndarray, k0: np.ndarray, g: np.ndarray, out: np.ndarray) -> None:
    """Hole distances of all 18 holes across one joint at angles x (2,) -> out (18,); ``k0`` (18,)
    and ``g`` (18, 8) the joint's rows."""
    f = np.empty(8)
    features(x[0], x[1], f)
    for j in range(N_CABLES):
        acc = k0[j]
        for m in range(8):
            acc += g[j, m] * f[m]
        out[j] = math.sqrt(acc)


@njit(cache=True, nogil=True)
def solve_all_joints(lengths: np.ndarray, x0: np.ndarray, k0: np.ndarray, g: np.ndarray,
                     tol: float, max_iter: int, angles_out: np.ndarray,
                     residuals_out: np.ndarray, iterations_out: np.ndarray) -> None:
    """The regular case of eqs 8-13 (all cables tensioned), joint by joint from the base."""
    used = np.zeros(N_CABLES)
    seg = np.empty(N_CABLES)
    target = np.empty(3)
    cables = np.empty(3, dtype=np.int64)
    x = np.empty(2)
    for i in range(N_JOINTS):
        for c in range(3):
            cables[c] = i + 6 * c
            target[c] = lengths[i + 6 * c] - used[i + 6 * c]
        res, it = solve_joint(target, cables, x0[i], k0[i], g[i], tol, max_iter, x)
        angles_out[i, 0] = x[0]
        angles_out[i, 1] = x[1]
        residuals_out[i] = res
        iterations_out[i] = it
        joint_segment_lengths(x, k0[i], g[i], seg)
        for j in range(N_CABLES):
            if _T[j] > i + 1:
                used[j] += seg[j]
