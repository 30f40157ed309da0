"""Follow-the-leader: the chain's joint angles that keep its joint centres on a :class:`TipPath`.

Link_0 is fixed to the table and the table slides along X, so O_m1 =
(table + l_0, 0, 0) is dictated by the table. Every further joint centre is placed on the path,
base first: O_m(i+1) is the first intersection ahead of O_mi of the sphere |x - O_mi| = l_i
with the path (the geometric method of Xie et al. 2019, run from the base: the only point the
mechanism fixes is O_m1). O_m2..O_m7 are thus on the path to round-off by construction; O_m1
is on it as long as it stays on the straight part. The link directions u_ix = (O_m(i+1) -
O_mi) / l_i give the link frames by eq 2 and the angles by eqs 14-15; a universal-joint chain
realises any such directions exactly (tests check ``pose_from_angles`` reproduces the centres).
On a straight path the tip advances exactly as far as the table; where the path bends, chords
are shorter than arcs and the tip's arc length advances slightly faster or slower than the
table (``Plan.tip_arc`` records it).

If the arm is bent at joint 1 when the plan starts, the path leaves the X axis at O_m1 and O_m1
(fixed to the table) leaves the path as soon as the table feeds; the report measures that
deviation and refuses the plan once it exceeds ``PlanLimits.max_deviation``. Straighten the
proximal joints first (:func:`~model.planning.plan_joint_move`) to feed further.

The chain itself is solved by the compiled kernel ``_follow_batch`` of :mod:`model._path_kernels`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model._path_kernels import _follow_batch
from model.params import N_JOINTS, N_LINKS, RobotParams
from model.planning.errors import PlanningError
from model.planning.path import TipPath


@dataclass(frozen=True, eq=False)
class FollowTheLeader:
    """The chain on the path for a sequence of table positions.

    angles (N, 6, 2) rad; centres (N, 7, 3) O_m1..O_m7 world m; centre_arcs (N, 7) their arc
    lengths on the path, m; base_deviation (N,) m, distance of O_m1 from the path (the others
    are on it by construction); status (N,) 0 when every centre was placed.
    """

    angles: np.ndarray
    centres: np.ndarray
    centre_arcs: np.ndarray
    base_deviation: np.ndarray
    status: np.ndarray
    centre_params: np.ndarray


def follow_the_leader(path: TipPath, table_positions, params: RobotParams) -> FollowTheLeader:
    """Joint angles that keep every joint centre on ``path`` at each of ``table_positions`` (N,) m."""
    tau = np.ascontiguousarray(np.atleast_1d(np.asarray(table_positions, dtype=float)))
    n = len(tau)
    lengths = params.link_length_array()
    u = np.empty((n, N_LINKS))
    pts = np.empty((n, N_LINKS, 3))
    ang = np.empty((n, N_JOINTS, 2))
    dev = np.empty(n)
    st = np.empty(n, dtype=np.int64)
    _follow_batch(path.breaks, path.coeffs, path.line_start, path.straight_length, tau + lengths[0], lengths,
                  u, pts, ang, dev, st)
    return FollowTheLeader(ang, pts, path.arc_from_param(u), dev, st, u)


def follow_the_leader_step(path: TipPath, table_position: float, params: RobotParams) -> np.ndarray:
    """Joint angles (6, 2) rad keeping the joint centres on ``path`` at one table position (m)."""
    res = follow_the_leader(path, [table_position], params)
    if res.status[0]:
        raise PlanningError(_status_message(int(res.status[0]), path, res.centre_arcs[0]), reason="path")
    return res.angles[0]


def _status_message(status: int, path: TipPath, arcs) -> str:
    kind, centre = divmod(status, 10)
    where = int(path.nearest_waypoint(arcs[min(centre, N_LINKS - 1)]))
    if kind == 1:
        return f"joint centre O_m{centre + 1} runs past the end of the path"
    return (f"the path folds back within a link length near waypoint {where}: joint centre O_m{centre + 1} "
            f"has no nearest intersection on it")
