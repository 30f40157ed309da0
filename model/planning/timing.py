"""Time parameterisation of a tip-following plan: the table's speed bounds and time profile.

The table position tau is the path coordinate. On a grid of tau the chain is solved, the
limits (path speed of the tip, table speed, every joint rate) become an upper bound on
d tau/dt (:func:`_speed_bounds`), and a forward-backward pass under the acceleration limits
(table and tip path acceleration) gives the fastest profile that starts and ends at rest
(:func:`_time_profile`). It is then sampled at ``dt`` (the duration rounded up to a whole
number of samples, which only slows it); the planner solves the chain again exactly at every
sample. Units: tau m, d tau/dt m/s, accelerations m/s^2, times s.

Joint-space moves are not timed here: they follow the one minimum-jerk profile of
:mod:`model.profiles` (see :mod:`model.planning.joint_moves`).
"""

from __future__ import annotations

import math

import numpy as np

from model.params import RobotParams
from model.planning.errors import PlanLimits
from model.planning.follow_the_leader import FollowTheLeader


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
