"""Compiled kernel of the forward chain of one pose: link frames, joint centres, joint axes.

The batch functions of :mod:`model.kinematics` are NumPy over any leading shape; for the one
pose a telemetry frame, a status, a look-ahead step or a tip-IK iteration needs, NumPy's
per-call overhead is most of the cost (about 50 us), and this loop is a microsecond.
"""

from __future__ import annotations

import math

from numba import njit

from model.params import N_JOINTS


@njit(cache=True)
def forward_chain(q, lengths, rot, centres, axes):
    """The chain of pose ``q`` (6, 2) rad, links ``lengths`` (7,) m, in the arm's frame: link
    frames ``rot`` (7, 3, 3), joint centres ``centres`` (7, 3) O_m1..O_m7 m, and the joint
    axes ``axes`` (6, 2, 3) (pitch, yaw) in the global frame; all written in place. The tip IK
    uses the axes; :func:`model.kinematics.world_joint_centres` the centres."""
    for r in range(3):
        for c in range(3):
            rot[0, r, c] = 1.0 if r == c else 0.0
    centres[0, 0] = lengths[0]
    centres[0, 1] = 0.0
    centres[0, 2] = 0.0
    for i in range(N_JOINTS):
        ca, sa = math.cos(q[i, 0]), math.sin(q[i, 0])
        cb, sb = math.cos(q[i, 1]), math.sin(q[i, 1])
        # Q = Ry(alpha) Rz(beta)
        q00, q01, q02 = ca * cb, -ca * sb, sa
        q10, q11, q12 = sb, cb, 0.0
        q20, q21, q22 = -sa * cb, sa * sb, ca
        for r in range(3):
            p0, p1, p2 = rot[i, r, 0], rot[i, r, 1], rot[i, r, 2]
            axes[i, 0, r] = p1                                   # pitch about u_(i-1)y
            axes[i, 1, r] = p0 * sa + p2 * ca                     # yaw about v_iz = R_(i-1) Ry(alpha) e_z
            rot[i + 1, r, 0] = p0 * q00 + p1 * q10 + p2 * q20
            rot[i + 1, r, 1] = p0 * q01 + p1 * q11 + p2 * q21
            rot[i + 1, r, 2] = p0 * q02 + p1 * q12 + p2 * q22
        for r in range(3):
            centres[i + 1, r] = centres[i, r] + lengths[i + 1] * rot[i + 1, r, 0]
