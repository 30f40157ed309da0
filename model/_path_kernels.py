"""Compiled kernels of the tip-path planner (:mod:`model.planning`): the path spline's
evaluation, its arc length (8-point Gauss-Legendre per piece), projection of points onto it,
and the follow-the-leader chain (sphere-path intersections, link directions to angles).

Arrays in, arrays out, no Python objects: ``breaks`` (n+1,) and ``coeffs`` (4, n, 3) are the
spline's pieces (scipy's PPoly layout), ``u`` its parameter; lengths in m, angles in rad.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


@njit(cache=True)
def _segment(breaks, u):
    n = breaks.shape[0] - 1
    if u <= breaks[1]:
        return 0
    if u >= breaks[n - 1]:
        return n - 1
    lo, hi = 1, n - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if breaks[mid] <= u:
            lo = mid
        else:
            hi = mid
    return lo


@njit(cache=True)
def _eval1(breaks, coeffs, u, p, dp):
    """The spline's point ``p`` and first derivative ``dp`` (3,) at ``u``; returns the segment
    and ``u``'s offset in it."""
    k = _segment(breaks, u)
    x = u - breaks[k]
    for d in range(3):
        c0, c1, c2, c3 = coeffs[k, 0, d], coeffs[k, 1, d], coeffs[k, 2, d], coeffs[k, 3, d]
        p[d] = c0 + x * (c1 + x * (c2 + x * c3))
        dp[d] = c1 + x * (2.0 * c2 + 3.0 * x * c3)
    return k, x


@njit(cache=True)
def _eval2(breaks, coeffs, u, p, dp, ddp):
    """:func:`_eval1` and the second derivative ``ddp`` (3,)."""
    k, x = _eval1(breaks, coeffs, u, p, dp)
    for d in range(3):
        ddp[d] = 2.0 * coeffs[k, 2, d] + 6.0 * x * coeffs[k, 3, d]


@njit(cache=True)
def _speed_integral(coeffs, k, a, b):
    """int_a^b |P'(u)| du on piece k (local coordinates a, b), 8-point Gauss-Legendre."""
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    acc = 0.0
    for g in range(8):
        x = mid + half * _GL_X[g]
        s2 = 0.0
        for d in range(3):
            v = coeffs[k, 1, d] + x * (2.0 * coeffs[k, 2, d] + 3.0 * x * coeffs[k, 3, d])
            s2 += v * v
        acc += _GL_W[g] * math.sqrt(s2)
    return half * acc


@njit(cache=True)
def _piece_arcs(breaks, coeffs, out):
    for k in range(breaks.shape[0] - 1):
        h = breaks[k + 1] - breaks[k]
        out[k] = _speed_integral(coeffs, k, 0.0, 0.5 * h) + _speed_integral(coeffs, k, 0.5 * h, h)


@njit(cache=True)
def _arc(breaks, coeffs, arc_breaks, u):
    k = _segment(breaks, u)
    return arc_breaks[k] + _speed_integral(coeffs, k, 0.0, u - breaks[k])


@njit(cache=True)
def _arcs_from_params(breaks, coeffs, arc_breaks, us, out):
    for i in range(us.shape[0]):
        out[i] = _arc(breaks, coeffs, arc_breaks, us[i])


@njit(cache=True)
def _params_from_arcs(breaks, coeffs, arc_breaks, ss, out):
    p = np.empty(3)
    dp = np.empty(3)
    n = breaks.shape[0] - 1
    for i in range(ss.shape[0]):
        s = ss[i]
        k = _segment(arc_breaks, s)
        if k < 0:
            k = 0
        if k > n - 1:
            k = n - 1
        _eval1(breaks, coeffs, breaks[k], p, dp)
        u = breaks[k] + (s - arc_breaks[k]) / math.sqrt(dp[0] ** 2 + dp[1] ** 2 + dp[2] ** 2)
        for _ in range(20):
            _eval1(breaks, coeffs, u, p, dp)
            step = (_arc(breaks, coeffs, arc_breaks, u) - s) / math.sqrt(dp[0] ** 2 + dp[1] ** 2 + dp[2] ** 2)
            u -= step
            if abs(step) < 1e-15:
                break
        out[i] = u


@njit(cache=True)
def _project(breaks, coeffs, x, guess, p, dp, ddp):
    """Local closest point of the path to x from parameter ``guess``: (u, distance)."""
    u = guess
    for _ in range(30):
        _eval2(breaks, coeffs, u, p, dp, ddp)
        g = 0.0
        gp = 0.0
        for d in range(3):
            r = p[d] - x[d]
            g += r * dp[d]
            gp += dp[d] * dp[d] + r * ddp[d]
        if gp <= 0.0:
            gp = dp[0] ** 2 + dp[1] ** 2 + dp[2] ** 2
        step = g / gp
        u -= step
        if abs(step) < 1e-15:
            break
    _eval1(breaks, coeffs, u, p, dp)
    return u, math.sqrt((p[0] - x[0]) ** 2 + (p[1] - x[1]) ** 2 + (p[2] - x[2]) ** 2)


@njit(cache=True)
def _project_batch(breaks, coeffs, points, guesses, u_out, d_out):
    p = np.empty(3)
    dp = np.empty(3)
    ddp = np.empty(3)
    for i in range(points.shape[0]):
        u_out[i], d_out[i] = _project(breaks, coeffs, points[i], guesses[i], p, dp, ddp)


@njit(cache=True)
def _sphere_root(breaks, coeffs, c, radius, u_lo, guess, u_max, p, dp):
    """First u > u_lo with |P(u) - c| = radius, f(u_lo) < 0 assumed. Returns (u, status):
    0 ok, 1 the path ends first, 2 the distance is not increasing there (the path folds back)."""
    r2 = radius * radius
    a = u_lo
    b = u_max
    have_b = False
    fp = 0.0
    x = guess
    if x <= a:
        x = a + radius
    for _ in range(80):
        if x > u_max:
            x = u_max
        _eval1(breaks, coeffs, x, p, dp)
        f = -r2
        fp = 0.0
        for d in range(3):
            r = p[d] - c[d]
            f += r * r
            fp += 2.0 * r * dp[d]
        if abs(f) <= 1e-15 * r2:
            return x, 0 if fp > 0.0 else 2
        if f < 0.0:
            if x >= u_max:
                return x, 1
            a = x
        else:
            b = x
            have_b = True
        xn = x - f / fp if fp > 0.0 else -1.0
        if have_b:
            if not (a < xn < b):
                xn = 0.5 * (a + b)
        elif xn <= a:
            xn = a + radius
        if have_b and b - a <= 1e-15 * (1.0 + abs(b)):
            return xn, 0 if fp > 0.0 else 2
        x = xn
    return x, 0 if fp > 0.0 else 2


@njit(cache=True)
def _angles_from_centres(pts, out):
    """Eq 2 frames from the link directions (O_m(i+1) - O_mi), then eqs 14-15 angles (6, 2)."""
    fx0, fx1, fx2 = 1.0, 0.0, 0.0
    fy0, fy1, fy2 = 0.0, 1.0, 0.0
    fz0, fz1, fz2 = 0.0, 0.0, 1.0
    for i in range(6):
        ux0 = pts[i + 1, 0] - pts[i, 0]
        ux1 = pts[i + 1, 1] - pts[i, 1]
        ux2 = pts[i + 1, 2] - pts[i, 2]
        n = math.sqrt(ux0 * ux0 + ux1 * ux1 + ux2 * ux2)
        ux0 /= n
        ux1 /= n
        ux2 /= n
        px = fx0 * ux0 + fx1 * ux1 + fx2 * ux2
        py = fy0 * ux0 + fy1 * ux1 + fy2 * ux2
        pz = fz0 * ux0 + fz1 * ux1 + fz2 * ux2
        out[i, 0] = -math.atan2(pz, px)
        out[i, 1] = math.atan2(py, math.sqrt(px * px + pz * pz))
        # u_iz = u_ix x u_(i-1)y / |.|, u_iy = u_iz x u_ix (eq 2)
        z0 = ux1 * fy2 - ux2 * fy1
        z1 = ux2 * fy0 - ux0 * fy2
        z2 = ux0 * fy1 - ux1 * fy0
        n = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
        z0 /= n
        z1 /= n
        z2 /= n
        fy0, fy1, fy2 = z1 * ux2 - z2 * ux1, z2 * ux0 - z0 * ux2, z0 * ux1 - z1 * ux0
        fx0, fx1, fx2 = ux0, ux1, ux2
        fz0, fz1, fz2 = z0, z1, z2


@njit(cache=True)
def _chain(breaks, coeffs, line_start, straight, x1, lengths, u7, pts, angles, p, dp, ddp):
    """Joint centres O_m1..O_m7 (pts (7, 3), parameters u7) and angles (6, 2) for O_m1 = (x1, 0, 0).

    Returns (status, distance of O_m1 from the path)."""
    pts[0, 0] = x1
    pts[0, 1] = 0.0
    pts[0, 2] = 0.0
    dev = 0.0
    if x1 - line_start <= straight:
        u7[0] = x1 - line_start
    else:
        u7[0], dev = _project(breaks, coeffs, pts[0], x1 - line_start, p, dp, ddp)
    u_max = breaks[breaks.shape[0] - 1]
    status = 0
    for i in range(1, 7):
        u, st = _sphere_root(breaks, coeffs, pts[i - 1], lengths[i], u7[i - 1], u7[i - 1] + lengths[i], u_max, p, dp)
        if st != 0 and status == 0:
            status = st * 10 + i          # which centre (O_m(i+1)) failed
        _eval1(breaks, coeffs, u, p, dp)
        u7[i] = u
        pts[i, 0] = p[0]
        pts[i, 1] = p[1]
        pts[i, 2] = p[2]
    _angles_from_centres(pts, angles)
    return status, dev


@njit(cache=True)
def _follow_batch(breaks, coeffs, line_start, straight, x1s, lengths, u_out, pts_out, angles_out, dev_out, st_out):
    p = np.empty(3)
    dp = np.empty(3)
    ddp = np.empty(3)
    for k in range(x1s.shape[0]):
        st, dev = _chain(breaks, coeffs, line_start, straight, x1s[k], lengths, u_out[k], pts_out[k],
                         angles_out[k], p, dp, ddp)
        st_out[k] = st
        dev_out[k] = dev


# ---------------------------------------------------------------- steered extension (model/planning/steering.py)
@njit(cache=True, inline="always")
def _carry(old, new, n_in, n_out):
    """Rows of ``n_in`` (2, 3) rotated by the smallest rotation taking unit ``old`` to unit
    ``new`` (no twist), then made orthonormal to ``new`` (y, and z = new x y): ``n_out``."""
    ax0 = old[1] * new[2] - old[2] * new[1]
    ax1 = old[2] * new[0] - old[0] * new[2]
    ax2 = old[0] * new[1] - old[1] * new[0]
    s = math.sqrt(ax0 * ax0 + ax1 * ax1 + ax2 * ax2)
    c = old[0] * new[0] + old[1] * new[1] + old[2] * new[2]
    y0, y1, y2 = n_in[0, 0], n_in[0, 1], n_in[0, 2]
    if s >= 1e-15:
        k0, k1, k2 = ax0 / s, ax1 / s, ax2 / s
        kn = k0 * y0 + k1 * y1 + k2 * y2
        cx0, cx1, cx2 = k1 * y2 - k2 * y1, k2 * y0 - k0 * y2, k0 * y1 - k1 * y0
        y0 = y0 * c + cx0 * s + k0 * kn * (1.0 - c)
        y1 = y1 * c + cx1 * s + k1 * kn * (1.0 - c)
        y2 = y2 * c + cx2 * s + k2 * kn * (1.0 - c)
    along = y0 * new[0] + y1 * new[1] + y2 * new[2]
    y0, y1, y2 = y0 - along * new[0], y1 - along * new[1], y2 - along * new[2]
    n = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    y0, y1, y2 = y0 / n, y1 / n, y2 / n
    n_out[0, 0], n_out[0, 1], n_out[0, 2] = y0, y1, y2
    n_out[1, 0] = new[1] * y2 - new[2] * y1
    n_out[1, 1] = new[2] * y0 - new[0] * y2
    n_out[1, 2] = new[0] * y1 - new[1] * y0


@njit(cache=True)
def _steer_piece(p, d, dd, normals, target, ds, kmax, krate, c_out, normals_out):
    """One cubic piece (``c_out`` (4, 3), power basis, parameter length ``ds``) continuing a path
    whose end has position ``p``, derivatives ``d``, ``dd`` (3,) and tip-frame normals ``normals``
    (2, 3): its curvature (tip frame y, z) moves from the end's towards ``target`` (2,) by at most
    ``krate * ds`` and stays within ``kmax``; its speed returns to 1 at its end. ``normals_out``
    (2, 3): the normals carried to its end. Returns the curvature (y, z) it ends with, 1/m."""
    speed2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    along = (dd[0] * d[0] + dd[1] * d[1] + dd[2] * d[2]) / speed2
    now = np.empty(2)
    for i in range(2):
        acc = 0.0
        for k in range(3):
            acc += normals[i, k] * (dd[k] - d[k] * along)
        now[i] = acc / speed2
    t0, t1 = target[0], target[1]
    norm = math.sqrt(t0 * t0 + t1 * t1)
    if norm > kmax:
        t0, t1 = t0 * kmax / norm, t1 * kmax / norm
    s0, s1 = t0 - now[0], t1 - now[1]
    step = math.sqrt(s0 * s0 + s1 * s1)
    largest = krate * ds
    if step > largest:
        s0, s1 = s0 * largest / step, s1 * largest / step
    k0, k1 = now[0] + s0, now[1] + s1
    speed = math.sqrt(speed2)
    tangent = np.empty(3)
    for k in range(3):
        tangent[k] = d[k] / speed
    normal = np.empty(3)
    for k in range(3):
        normal[k] = k0 * normals[0, k] + k1 * normals[1, k]
    a = np.empty(3)
    end = np.empty(3)
    carried = np.empty((2, 3))
    t = 0.0
    for _ in range(2):
        for k in range(3):
            a[k] = d[k] + 0.5 * ds * (dd[k] + normal[k])
        at = a[0] * tangent[0] + a[1] * tangent[1] + a[2] * tangent[2]
        aa = a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
        t = -at + math.sqrt(max(at * at - aa + 1.0, 0.0))
        for k in range(3):
            end[k] = a[k] + t * tangent[k]
        n = math.sqrt(end[0] * end[0] + end[1] * end[1] + end[2] * end[2])
        for k in range(3):
            end[k] /= n
        _carry(tangent, end, normals, carried)
        for k in range(3):
            normal[k] = k0 * carried[0, k] + k1 * carried[1, k]
    for k in range(3):
        dd_new = normal[k] + (2.0 * t / ds) * tangent[k]
        c_out[0, k] = p[k]
        c_out[1, k] = d[k]
        c_out[2, k] = 0.5 * dd[k]
        c_out[3, k] = (dd_new - dd[k]) / (6.0 * ds)
        end[k] = d[k] + ds * (dd[k] + dd_new) * 0.5          # the end's derivative
    n = math.sqrt(end[0] * end[0] + end[1] * end[1] + end[2] * end[2])
    for k in range(3):
        end[k] /= n
    _carry(tangent, end, normals, normals_out)
    return k0, k1
