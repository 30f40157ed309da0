"""Compiled kernel of :mod:`model.kinematics`: the joint centres of one pose.

The batch functions of :mod:`model.kinematics` are NumPy over any leading shape; for the one
pose a telemetry frame, a status or a look-ahead step needs, NumPy's per-call overhead is most
of the cost (about 50 us), and this loop is a microsecond.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _world_centres(angles, lengths, table, out):
    """``out`` (7, 3): O_m1..O_m7 in the world frame of the pose ``angles`` (6, 2) rad, links of
    ``lengths`` (7,) m, the table at ``table`` m along X."""
    r = np.eye(3)
    nxt = np.empty((3, 3))
    x, y, z = table, 0.0, 0.0
    for k in range(7):
        x += lengths[k] * r[0, 0]
        y += lengths[k] * r[1, 0]
        z += lengths[k] * r[2, 0]
        out[k, 0], out[k, 1], out[k, 2] = x, y, z
        if k == 6:
            break
        ca, sa = math.cos(angles[k, 0]), math.sin(angles[k, 0])
        cb, sb = math.cos(angles[k, 1]), math.sin(angles[k, 1])
        # Ry(alpha) Rz(beta), the link's rotation relative to its parent (local_rotations' q)
        q00, q01, q02 = ca * cb, -ca * sb, sa
        q10, q11, q12 = sb, cb, 0.0
        q20, q21, q22 = -sa * cb, sa * sb, ca
        for i in range(3):
            a0, a1, a2 = r[i, 0], r[i, 1], r[i, 2]
            nxt[i, 0] = a0 * q00 + a1 * q10 + a2 * q20
            nxt[i, 1] = a0 * q01 + a1 * q11 + a2 * q21
            nxt[i, 2] = a0 * q02 + a1 * q12 + a2 * q22
        r[:, :] = nxt
