"""Cable physics of the plant, one physics step at a time (compiled with numba).

Each cable j (0-based, anchored on Link_t, t = j % 6 + 1) is an elastic, one-sided member.
Going from the motor to the anchor it consists of ``2 t`` pieces:

    piece 0       motor -> P_0j (base length) and the run inside Link_0 up to D_1j
    piece 2i-1    the gap of joint i, D_ij -> P_ij (i = 1..t), geometric length s_ij
    piece 2i      the run inside Link_i, P_ij -> D_(i+1)j (i = 1..t-1), constant

and it turns at the holes D_1, P_1, D_2, ..., P_(t-1), D_t (P_t is the anchor). The pass of
the cable through Link_k (k = 0..t-1) holds the holes P_k (k >= 1) and D_(k+1).

Path length, with the error sources of section 5.1 as corrections of each gap piece:

    s'_ij = s_ij  - 2 (play_D + play_P) sin(gamma_s / 4)            (E_fir)
                  - delta_i (e . u_(i-1)x + e . u_ix)                 (E_sec)

``gamma`` = arccos(cos alpha_i cos beta_i) is the bend of joint i; each hole of the gap turns
the cable by ~gamma/2, and a cable with radial play delta_h in a hole that turns it by theta
hugs the inside of the bend and shortens its path by 2 delta_h sin(theta/2). ``gamma_s`` is
gamma smoothed below ``gamma0`` (the cable cannot choose a side when the joint is straight).
``delta_i`` = F_axial,i / k_axial is the shortening of each joint-to-disc distance under the
axial cable forces, taken from the previous step (explicit; the joint is validated to be much
stiffer than the cables). E_thi is the elasticity itself; E_fou emerges.

Tension: free length l = l0 + L_motor. Capstan friction multiplies the tension by
exp(-sigma_k mu theta) across each hole of pass k, going towards the anchor, where sigma_k in
[-1, 1] is a Dahl friction state driven by the cable's slip x relative to Link_k (positive
towards the motor): d sigma / dx = (1 - sigma sgn x) / x_c, integrated exactly per step, so it
is smooth near zero speed and keeps its value (hysteresis) when the cable stops. With F_p the
factor of piece p and g_p its geometric length, the pieces' free lengths are g_p l / path and

    T_motor = EA (path - l) / ((l / path) sum_p F_p g_p)   if path > l, else 0 (slack).

Generalised forces: qfrc = -sum_ij T_ij (ds'_ij/dq) with T_ij = T_motor F_(2i-1); the in-link
runs are rigid and exert none. The E_fir term's gradient is included; E_sec's is dropped (its
q-derivative is delta sin(gamma/2) ~ 1e-6 m/rad against a moment arm of r_d ~ 2e-2 m).
Material damping T_d = b (d path/dt - d l/dt), b = beta EA / l_eff, acts while the cable is
taut; MuJoCo integrates its -b (d path/dt) part implicitly as the damping of the tendon
``cable_j`` (implicitfast), which also gives the stiff cables a backward-Euler-like margin.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from model.params import CABLE_JOINT, N_CABLES, N_JOINTS

_T = CABLE_JOINT.astype(np.int64)


@njit(cache=True, nogil=True)
def bend_terms(qpos, gamma0, out):
    """Per joint i: gamma_s, d gamma_s/d alpha, d gamma_s/d beta -> out (6, 3)."""
    for i in range(N_JOINTS):
        a = qpos[1 + 2 * i]
        b = qpos[2 + 2 * i]
        sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
        c = ca * cb
        if c > 1.0:
            c = 1.0
        elif c < -1.0:
            c = -1.0
        g = math.acos(c)
        sg = math.sqrt(max(0.0, 1.0 - c * c))
        ratio = 1.0 if sg < 1e-12 else g / sg          # gamma / sin(gamma)
        root = math.sqrt(g * g + gamma0 * gamma0)
        out[i, 0] = root - gamma0
        # d gamma_s/dq = (gamma / root) * d gamma/dq, d gamma/d alpha = sa cb / sin(gamma)
        out[i, 1] = sa * cb * ratio / root
        out[i, 2] = ca * sb * ratio / root


@njit(cache=True, nogil=True)
def _dot_axis(xmat, body, e0, e1, e2):
    # x axis of the body frame = first column of its row-major rotation matrix
    return xmat[body, 0] * e0 + xmat[body, 3] * e1 + xmat[body, 6] * e2


@njit(cache=True, nogil=True)
def _acos(c):
    if c >= 1.0:
        return 0.0
    if c <= -1.0:
        return math.pi
    return math.acos(c)


@njit(cache=True, nogil=True)
def gap_geometry(ten_length, site_xpos, xmat, seg_tid, d_site, p_site, link_body, bend, play_d, play_p,
                 delta_ax, s_eff, th_d, th_p, cos_sum, dcorr):
    """Effective gap lengths s'_ij (6, 18), turning angles at D_ij / P_ij, cos sums and dE_fir/dgamma_s."""
    for i in range(N_JOINTS):
        gs = bend[i, 0]
        sin4 = math.sin(0.25 * gs)
        cos4 = math.cos(0.25 * gs)
        for j in range(N_CABLES):
            tid = seg_tid[i, j]
            if tid < 0:
                continue
            s = ten_length[tid]
            dsid = d_site[i, j]
            psid = p_site[i + 1, j]
            e0 = site_xpos[psid, 0] - site_xpos[dsid, 0]
            e1 = site_xpos[psid, 1] - site_xpos[dsid, 1]
            e2 = site_xpos[psid, 2] - site_xpos[dsid, 2]
            inv = 1.0 / s if s > 0.0 else 0.0
            e0 *= inv
            e1 *= inv
            e2 *= inv
            cd = _dot_axis(xmat, link_body[i], e0, e1, e2)
            cp = _dot_axis(xmat, link_body[i + 1], e0, e1, e2)
            th_d[i, j] = _acos(cd)
            th_p[i, j] = _acos(cp)
            cos_sum[i, j] = cd + cp
            play = play_d[i, j] + play_p[i, j]
            dcorr[i, j] = -0.5 * play * cos4               # d(-2 play sin(gs/4))/d gs
            s_eff[i, j] = s - 2.0 * play * sin4 - delta_ax[i] * (cd + cp)


@njit(cache=True, nogil=True)
def cable_tensions(s_eff, th_d, th_p, sigma, mu, base_run, runs, ell, ea, factors, t_el, path_out,
                   denom_out):
    """Elastic motor-side tensions (18,), per-gap friction factors (6, 18), path lengths (18,).

    ``base_run`` (18,) is piece 0; ``runs`` (6, 18) the in-link runs of Link_1..Link_5 in rows
    1..5 (row 0 unused); ``ell`` (18,) the free lengths; ``sigma`` (6, 18) the Dahl states of
    the passes through Link_0..Link_5. ``denom_out`` (18,) gets (l / path) sum F_p g_p.
    """
    for j in range(N_CABLES):
        t = _T[j]
        f = 1.0
        path = base_run[j]
        weighted = base_run[j]
        for i in range(1, t + 1):
            k = i - 1                              # the pass whose distal hole is D_ij
            f *= math.exp(-sigma[k, j] * mu * th_d[k, j])
            factors[k, j] = f
            g = s_eff[k, j]
            path += g
            weighted += f * g
            if i < t:                              # hole P_ij, then the run inside Link_i
                f *= math.exp(-sigma[i, j] * mu * th_p[k, j])
                path += runs[i, j]
                weighted += f * runs[i, j]
        path_out[j] = path
        d = weighted * ell[j] / path
        denom_out[j] = d
        ext = path - ell[j]
        t_el[j] = ea[j] * ext / d if ext > 0.0 else 0.0


@njit(cache=True, nogil=True)
def dahl_update(s_eff, runs, factors, t_el, ea, slip, sigma, u_prev, initialise):
    """Advance the friction state of every (cable, link) pass from the cable's slip there.

    The slip is the change of the free length of cable distal of the pass's distal hole
    (material leaving the distal part moves towards the motor: positive).
    """
    for j in range(N_CABLES):
        t = _T[j]
        u = 0.0
        for i in range(t, 0, -1):                  # from the anchor back to gap 1
            strain = t_el[j] * factors[i - 1, j] / ea[j]
            u += s_eff[i - 1, j] * (1.0 - strain)
            k = i - 1                              # the pass through Link_k ends at D_ij
            if initialise:
                u_prev[k, j] = u
            else:
                x = u_prev[k, j] - u
                u_prev[k, j] = u
                if x > 0.0:
                    sigma[k, j] = 1.0 - (1.0 - sigma[k, j]) * math.exp(-x / slip)
                elif x < 0.0:
                    sigma[k, j] = -1.0 + (1.0 + sigma[k, j]) * math.exp(x / slip)
            if i > 1:                              # the run inside Link_(i-1), between P and D_ij
                u += runs[i - 1, j] * (1.0 - strain)


@njit(cache=True, nogil=True)
def apply_cable_forces(ten_J, ten_rowadr, ten_rownnz, ten_colind, seg_tid, cable_tid, t_el, factors,
                       bend, dcorr, damp, v_motor, qfrc, t_seg):
    """qfrc (nv,) += generalised forces of the cables; t_seg (6, 18) gets the gap tensions."""
    for i in range(N_JOINTS):
        for j in range(N_CABLES):
            tid = seg_tid[i, j]
            if tid < 0:
                t_seg[i, j] = 0.0
                continue
            tij = t_el[j] * factors[i, j]
            t_seg[i, j] = tij
            if tij == 0.0:
                continue
            adr = ten_rowadr[tid]
            for k in range(ten_rownnz[tid]):
                dof = ten_colind[adr + k]
                if dof > 0:                        # dof 0 is the table: cables are internal to it
                    qfrc[dof] -= tij * ten_J[adr + k]
            g = tij * dcorr[i, j]
            qfrc[1 + 2 * i] -= g * bend[i, 1]
            qfrc[2 + 2 * i] -= g * bend[i, 2]
    # Explicit part of the material damping, b * (-dl/dt); MuJoCo adds -b * d(path)/dt.
    for j in range(N_CABLES):
        b = damp[j]
        if b == 0.0 or v_motor[j] == 0.0:
            continue
        tid = cable_tid[j]
        adr = ten_rowadr[tid]
        for k in range(ten_rownnz[tid]):
            dof = ten_colind[adr + k]
            if dof > 0:
                qfrc[dof] += b * v_motor[j] * ten_J[adr + k]


@njit(cache=True, nogil=True)
def axial_forces(t_seg, cos_sum, k_ax, f_ax, delta_ax):
    """Axial cable force across each joint and the resulting disc-distance shortening (E_sec)."""
    for i in range(N_JOINTS):
        f = 0.0
        for j in range(N_CABLES):
            f += t_seg[i, j] * 0.5 * cos_sum[i, j]
        f_ax[i] = f
        delta_ax[i] = f / k_ax[i] if math.isfinite(k_ax[i]) else 0.0
