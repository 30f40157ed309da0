"""The paper's continuous test path: :func:`paper_continuous_path`.

Waypoints (world frame, m) of a tip path like the continuous tip-following test of the paper
(Figs 11-13), used by the experiments and the tests.
"""

from __future__ import annotations

import numpy as np

from model.params import RobotParams


def paper_continuous_path(params: RobotParams, table_position: float = 0.0, *, feed: float = 0.3,
                          rise: float = 0.08, n_points: int = 13) -> np.ndarray:
    """Waypoints (n_points, 3) m, world frame, of a tip path like the continuous test (Figs 11-13).

    From a straight arm with the table at ``table_position``, the tip path rises by ``rise`` m in
    the vertical X-Z plane and levels off again (a raised-cosine S over ``feed`` m along X), so
    that feeding about ``feed`` m of table travel bends the distal pitch joints alpha_4..alpha_6
    the most (to about 15-20 deg with the defaults; upward is negative alpha).
    """
    tip = float(table_position) + float(params.link_length_array().sum())
    x = np.linspace(0.0, feed, n_points + 1)[1:]
    z = rise * 0.5 * (1.0 - np.cos(np.pi * x / feed))
    return np.stack([tip + x, np.zeros_like(x), z], axis=1)
