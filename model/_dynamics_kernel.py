"""Compiled Newton-Euler inverse dynamics with capstan friction (section 4).

:func:`model.dynamics.inverse_dynamics` validates its input and calls :func:`solve`; read
that module's docstring for the method. Bodies are indexed b = 0..11 in chain order
(ring_1, link_1, ring_2, ..., link_6) and joint coordinate b moves body b and all beyond it.
All vectors are in the global frame.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from model._cable_kernels import _T, features_with_derivatives, hole_distance_and_gradient
from model.params import HOLE_ANGLES, N_CABLES, N_JOINTS

_COS = np.cos(HOLE_ANGLES)
_SIN = np.sin(HOLE_ANGLES)


@njit(cache=True, nogil=True, inline="always")
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, nogil=True, inline="always")
def _hole(o, rot, axial, r, c, sn):
    """A hole of a disc (m): ``o + axial x_rot + r (cos y_rot + sin z_rot)``, the disc's frame
    ``rot`` (3, 3) (its axes as columns), ``axial`` m along its axis from the joint centre ``o``."""
    return (o[0] + axial * rot[0, 0] + r * (c * rot[0, 1] + sn * rot[0, 2]),
            o[1] + axial * rot[1, 0] + r * (c * rot[1, 1] + sn * rot[1, 2]),
            o[2] + axial * rot[2, 0] + r * (c * rot[2, 1] + sn * rot[2, 2]))


@njit(cache=True, nogil=True, inline="always")
def _pull(force, moment, b, ax, ay, az, tx, ty, tz, tension_per_length):
    """A cable segment at ``a`` on body ``b`` pulling towards ``t`` (m) with ``tension_per_length``
    (N/m, the tension over the segment's length): adds its force (N) and its moment about the
    origin (N m) to ``force[b]`` and ``moment[b]``."""
    gx, gy, gz = tension_per_length * (tx - ax), tension_per_length * (ty - ay), tension_per_length * (tz - az)
    force[b, 0] += gx
    force[b, 1] += gy
    force[b, 2] += gz
    mx, my, mz = _cross(ax, ay, az, gx, gy, gz)
    moment[b, 0] += mx
    moment[b, 1] += my
    moment[b, 2] += mz


@njit(cache=True, nogil=True)
def _cross_v(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True, nogil=True)
def _body_wrench(mass, rot, com_body, inertia_body, origin, a_origin, w, dw, gz,
                 c_out, f_out, n_out):
    """COM position, force m (a_c - g) and moment I dw + w x I w of one body (about its COM)."""
    rel = rot @ com_body
    for k in range(3):
        c_out[k] = origin[k] + rel[k]
    t = np.empty(3)
    u = np.empty(3)
    _cross_v(dw, rel, t)
    _cross_v(w, rel, u)
    v = np.empty(3)
    _cross_v(w, u, v)
    for k in range(3):
        f_out[k] = mass * (a_origin[k] + t[k] + v[k])
    f_out[2] += mass * gz
    inertia = rot @ inertia_body @ rot.T
    iw = inertia @ w
    idw = inertia @ dw
    _cross_v(w, iw, u)
    for k in range(3):
        n_out[k] = idw[k] + u[k]


@njit(cache=True, nogil=True)
def solve(q, qd, qdd, lengths, link_mass, link_com, link_inertia, ring_mass, ring_com, ring_inertia,
          d, r, mu, gravity, k0, g, tip_wrench, cable_vel, use_cable_vel, slide_eps, t_pre,
          tau_out, seg_tension_out, motor_tension_out, anchor_out, reaction_f_out, reaction_m_out,
          holdable_out):
    """Newton-Euler over rings and links, then the tension recursion from the tip inward.

    q, qd, qdd: (6, 2) rad, rad/s, rad/s^2. tip_wrench (6,): force (N) and moment (N m, about
    the tip) that the environment applies to the tip. cable_vel (18,) m/s haul-in speeds, used
    for the sliding direction when ``use_cable_vel``. Outputs are written in place.
    """
    nb = 2 * N_JOINTS
    link_rot = np.empty((N_JOINTS + 1, 3, 3))
    ring_rot = np.empty((N_JOINTS, 3, 3))
    centers = np.empty((N_JOINTS + 1, 3))      # O_m1..O_m7
    link_rot[0] = np.eye(3)
    centers[0, 0] = lengths[0]
    centers[0, 1] = 0.0
    centers[0, 2] = 0.0
    ry = np.zeros((3, 3))
    rz = np.zeros((3, 3))
    ry[1, 1] = 1.0
    rz[2, 2] = 1.0
    for i in range(N_JOINTS):
        ca, sa = math.cos(q[i, 0]), math.sin(q[i, 0])
        cb, sb = math.cos(q[i, 1]), math.sin(q[i, 1])
        ry[0, 0] = ca; ry[0, 2] = sa; ry[2, 0] = -sa; ry[2, 2] = ca
        rz[0, 0] = cb; rz[0, 1] = -sb; rz[1, 0] = sb; rz[1, 1] = cb
        ring_rot[i] = link_rot[i] @ ry
        link_rot[i + 1] = ring_rot[i] @ rz
        for k in range(3):
            centers[i + 1, k] = centers[i, k] + lengths[i + 1] * link_rot[i + 1, k, 0]

    # ---- forward pass: velocities, accelerations, body wrenches
    axes = np.empty((nb, 3))
    com = np.empty((nb, 3))
    force = np.empty((nb, 3))
    moment = np.empty((nb, 3))
    w = np.zeros(3)
    dw = np.zeros(3)
    a_o = np.zeros(3)
    tmp = np.empty(3)
    tmp2 = np.empty(3)
    for i in range(N_JOINTS):
        for half in range(2):
            b = 2 * i + half
            if half == 0:
                for k in range(3):
                    axes[b, k] = link_rot[i, k, 1]          # pitch axis u_(i-1)y
            else:
                for k in range(3):
                    axes[b, k] = ring_rot[i, k, 2]          # yaw axis v_iz
            rate, acc = qd[i, half], qdd[i, half]
            _cross_v(w, axes[b], tmp)                        # w_prev x z
            for k in range(3):
                dw[k] += acc * axes[b, k] + rate * tmp[k]
                w[k] += rate * axes[b, k]
            if half == 0:
                _body_wrench(ring_mass[i], ring_rot[i], ring_com[i], ring_inertia[i], centers[i], a_o,
                             w, dw, gravity, com[b], force[b], moment[b])
            else:
                _body_wrench(link_mass[i], link_rot[i + 1], link_com[i], link_inertia[i], centers[i], a_o,
                             w, dw, gravity, com[b], force[b], moment[b])
        # acceleration of the next joint centre
        for k in range(3):
            tmp2[k] = centers[i + 1, k] - centers[i, k]
        _cross_v(dw, tmp2, tmp)
        u = np.empty(3)
        _cross_v(w, tmp2, u)
        v = np.empty(3)
        _cross_v(w, u, v)
        for k in range(3):
            a_o[k] += tmp[k] + v[k]

    # ---- backward pass: accumulated wrench about the global origin, generalised forces
    f_acc = np.empty((nb, 3))
    n_acc = np.empty((nb, 3))
    fx, fy, fz = -tip_wrench[0], -tip_wrench[1], -tip_wrench[2]
    tip = centers[N_JOINTS]
    cx, cy, cz = _cross(tip[0], tip[1], tip[2], tip_wrench[0], tip_wrench[1], tip_wrench[2])
    nx, ny, nz = -(tip_wrench[3] + cx), -(tip_wrench[4] + cy), -(tip_wrench[5] + cz)
    for b in range(nb - 1, -1, -1):
        fx += force[b, 0]; fy += force[b, 1]; fz += force[b, 2]
        cx, cy, cz = _cross(com[b, 0], com[b, 1], com[b, 2], force[b, 0], force[b, 1], force[b, 2])
        nx += moment[b, 0] + cx; ny += moment[b, 1] + cy; nz += moment[b, 2] + cz
        f_acc[b, 0] = fx; f_acc[b, 1] = fy; f_acc[b, 2] = fz
        n_acc[b, 0] = nx; n_acc[b, 1] = ny; n_acc[b, 2] = nz
        o = centers[b // 2]
        ox, oy, oz = _cross(o[0], o[1], o[2], fx, fy, fz)
        tau_out[b] = axes[b, 0] * (nx - ox) + axes[b, 1] * (ny - oy) + axes[b, 2] * (nz - oz)

    # ---- cable geometry per joint gap: ds/dq, turning angles at the two holes, sliding
    s = np.empty((N_JOINTS, N_CABLES))
    ds = np.empty((N_JOINTS, N_CABLES, 2))
    theta_d = np.empty((N_JOINTS, N_CABLES))   # at D_ij (distal disc of Link_(i-1))
    theta_p = np.empty((N_JOINTS, N_CABLES))   # at P_ij (proximal disc of Link_i)
    f = np.empty(8)
    fa = np.empty(8)
    fb = np.empty(8)
    for i in range(N_JOINTS):
        features_with_derivatives(q[i, 0], q[i, 1], f, fa, fb)
        ca, sa = f[7], f[2]
        cacb, sb, sacb = f[0], f[3], f[5]
        casb = f[1]
        for j in range(N_CABLES):
            sl, ds[i, j, 0], ds[i, j, 1] = hole_distance_and_gradient(k0[i], g[i], j, f, fa, fb)
            s[i, j] = sl
            c, sn = _COS[j], _SIN[j]
            wx = d * (cacb + 1.0) + r * (sn * sa - c * casb)
            wq = d + d * cacb - r * c * sb + r * sn * sacb
            theta_d[i, j] = math.acos(min(1.0, max(-1.0, wx / sl)))
            theta_p[i, j] = math.acos(min(1.0, max(-1.0, wq / sl)))

    # friction factor across the pass through Link_k (k = 0..5) between gap k and gap k+1:
    # tension on the proximal side = tension on the distal side * phi[k, j]
    phi = np.ones((N_JOINTS, N_CABLES))
    for j in range(N_CABLES):
        t = _T[j]
        distal_rate = 0.0                      # d/dt of the gap lengths distal of the pass
        for k in range(t - 1, -1, -1):
            distal_rate += ds[k, j, 0] * qd[k, 0] + ds[k, j, 1] * qd[k, 1]
            v = cable_vel[j] if use_cable_vel else -distal_rate   # + : sliding towards the base
            sigma = math.tanh(v / slide_eps)
            turn = theta_d[k, j] + (theta_p[k - 1, j] if k >= 1 else 0.0)
            phi[k, j] = math.exp(sigma * mu * turn)

    # cumulative factor from the anchor gap t to gap k (k <= t); motor side via Link_0's pass
    cum = np.zeros((N_JOINTS, N_CABLES))
    motor_factor = np.empty(N_CABLES)
    for j in range(N_CABLES):
        t = _T[j]
        cum[t - 1, j] = 1.0
        for k in range(t - 2, -1, -1):
            cum[k, j] = cum[k + 1, j] * phi[k + 1, j]
        motor_factor[j] = cum[0, j] * phi[0, j]

    # ---- tension recursion, distal joint first (three unknowns, two equations, T_pre rule)
    anchor = np.zeros(N_CABLES)
    for i in range(N_JOINTS - 1, -1, -1):
        b0 = -tau_out[2 * i]
        b1 = -tau_out[2 * i + 1]
        for j in range(N_CABLES):
            if _T[j] > i + 1:
                tj = anchor[j] * cum[i, j]
                b0 -= tj * ds[i, j, 0]
                b1 -= tj * ds[i, j, 1]
        c0, c1, c2 = i, i + 6, i + 12
        a00, a01, a02 = ds[i, c0, 0], ds[i, c1, 0], ds[i, c2, 0]
        a10, a11, a12 = ds[i, c0, 1], ds[i, c1, 1], ds[i, c2, 1]
        n0, n1, n2 = _cross(a00, a01, a02, a10, a11, a12)
        if n0 + n1 + n2 < 0.0:
            n0, n1, n2 = -n0, -n1, -n2
        m00 = a00 * a00 + a01 * a01 + a02 * a02
        m01 = a00 * a10 + a01 * a11 + a02 * a12
        m11 = a10 * a10 + a11 * a11 + a12 * a12
        det = m00 * m11 - m01 * m01
        y0 = (m11 * b0 - m01 * b1) / det
        y1 = (m00 * b1 - m01 * b0) / det
        p0 = a00 * y0 + a10 * y1
        p1 = a01 * y0 + a11 * y1
        p2 = a02 * y0 + a12 * y1
        norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        closed = min(n0, min(n1, n2)) > 1e-9 * norm
        holdable_out[i] = closed
        if closed:
            lam = max((t_pre - p0) / n0, max((t_pre - p1) / n1, (t_pre - p2) / n2))
        else:
            # Not force-closed: take the lambda that maximises the smallest tension.
            pp = (p0, p1, p2)
            nn = (n0, n1, n2)
            lam = 0.0
            best = -1e300
            for x in range(3):
                for y in range(x + 1, 3):
                    if nn[x] != nn[y]:
                        cand = (pp[y] - pp[x]) / (nn[x] - nn[y])
                        low = min(pp[0] + cand * nn[0], min(pp[1] + cand * nn[1], pp[2] + cand * nn[2]))
                        if low > best:
                            best = low
                            lam = cand
        anchor[c0] = p0 + lam * n0
        anchor[c1] = p1 + lam * n1
        anchor[c2] = p2 + lam * n2

    for j in range(N_CABLES):
        anchor_out[j] = anchor[j]
        motor_tension_out[j] = anchor[j] * motor_factor[j]
        for i in range(N_JOINTS):
            seg_tension_out[i, j] = anchor[j] * cum[i, j]

    # ---- joint reactions: cable forces on the links, then the cut at every revolute pair
    cable_f = np.zeros((nb, 3))
    cable_m = np.zeros((nb, 3))               # about the global origin
    for k in range(1, N_JOINTS + 1):          # Link_k is body 2k - 1
        b = 2 * k - 1
        rk = link_rot[k]
        rp = link_rot[k - 1]
        o = centers[k - 1]
        for j in range(N_CABLES):
            t = _T[j]
            if t < k:
                continue
            c, sn = _COS[j], _SIN[j]
            # gap k: P_kj on Link_k pulled towards D_kj
            px, py, pz = _hole(o, rk, d, r, c, sn)
            dx, dy, dz = _hole(o, rp, -d, r, c, sn)
            _pull(cable_f, cable_m, b, px, py, pz, dx, dy, dz, seg_tension_out[k - 1, j] / s[k - 1, j])
            if t > k:
                # gap k+1: D_(k+1)j on Link_k pulled towards P_(k+1)j
                on = centers[k]
                px, py, pz = _hole(on, link_rot[k + 1], d, r, c, sn)
                dx, dy, dz = _hole(on, rk, -d, r, c, sn)
                _pull(cable_f, cable_m, b, dx, dy, dz, px, py, pz, seg_tension_out[k, j] / s[k, j])
    sfx = sfy = sfz = smx = smy = smz = 0.0
    for b in range(nb - 1, -1, -1):
        sfx += cable_f[b, 0]; sfy += cable_f[b, 1]; sfz += cable_f[b, 2]
        smx += cable_m[b, 0]; smy += cable_m[b, 1]; smz += cable_m[b, 2]
        i, half = b // 2, b % 2
        o = centers[i]
        rfx, rfy, rfz = f_acc[b, 0] - sfx, f_acc[b, 1] - sfy, f_acc[b, 2] - sfz
        ox, oy, oz = _cross(o[0], o[1], o[2], rfx, rfy, rfz)
        reaction_f_out[i, half, 0] = rfx
        reaction_f_out[i, half, 1] = rfy
        reaction_f_out[i, half, 2] = rfz
        reaction_m_out[i, half, 0] = n_acc[b, 0] - smx - ox
        reaction_m_out[i, half, 1] = n_acc[b, 1] - smy - oy
        reaction_m_out[i, half, 2] = n_acc[b, 2] - smz - oz
