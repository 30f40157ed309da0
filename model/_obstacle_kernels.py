"""Compiled kernel of :mod:`model.obstacles`: the exact clearance of the link tubes from spheres.

Arrays in, arrays out: ``centres`` (K, 3) and ``radii`` (K,) the spheres, ``base`` (3,) the
proximal end of Link_0 and ``joints`` (7, 3) O_m1..O_m7; lengths in m.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def _sphere_clearances(centres, radii, base, joints, link_radius, out):
    """``out`` (K, 7): distance from sphere k's centre to link i's segment, less the sphere's
    radius and ``link_radius``."""
    for i in range(joints.shape[0]):
        if i == 0:
            s0, s1, s2 = base[0], base[1], base[2]
        else:
            s0, s1, s2 = joints[i - 1, 0], joints[i - 1, 1], joints[i - 1, 2]
        d0, d1, d2 = joints[i, 0] - s0, joints[i, 1] - s1, joints[i, 2] - s2
        dd = d0 * d0 + d1 * d1 + d2 * d2
        for k in range(centres.shape[0]):
            r0, r1, r2 = centres[k, 0] - s0, centres[k, 1] - s1, centres[k, 2] - s2
            t = (r0 * d0 + r1 * d1 + r2 * d2) / dd if dd > 0.0 else 0.0
            t = min(max(t, 0.0), 1.0)
            g0, g1, g2 = r0 - t * d0, r1 - t * d1, r2 - t * d2
            out[k, i] = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) - radii[k] - link_radius
