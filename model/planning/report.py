"""The feasibility report of a trajectory: :class:`Problem` and :class:`FeasibilityReport`.

Plain records; :mod:`model.planning.feasibility` fills them in. Times are s from the start of
the trajectory, lengths m, tensions N, rates rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Problem:
    """One reason a trajectory is infeasible, at its first occurrence.

    ``kind``: joint_limit, joint_rate, table_travel, table_speed, table_accel, path_speed,
    path_accel, deviation, collision, tension, unholdable. ``time`` s from the start;
    ``waypoint`` 0-based index of the nearest waypoint (None for joint-space moves); ``joint``
    1-based joint (or joint centre O_m<joint> for ``deviation``, link for ``collision``);
    ``cable`` 1-based; ``value`` the worst value over the motion and ``limit`` what it broke.
    """

    kind: str
    message: str
    time: float | None = None
    waypoint: int | None = None
    joint: int | None = None
    cable: int | None = None
    obstacle: str | None = None
    value: float | None = None
    limit: float | None = None


@dataclass(frozen=True, eq=False)
class FeasibilityReport:
    """What a trajectory does against its limits, before anything moves.

    problems          tuple of :class:`Problem`, ordered by time
    max_deviation     (7,) m, largest distance of O_m1..O_m7 from the path (zeros for joint moves)
    min_clearance     m, least conservative clearance of any link tube to any obstacle (inf if none)
    tension_min/max   (18,) N, extreme motor-side tension of each cable (NaN if not checked)
    peak_joint_rate   rad/s, peak_table_speed m/s, peak_path_speed m/s (finite differences)
    notes             things the report did not check, and why
    """

    problems: tuple[Problem, ...]
    max_deviation: np.ndarray
    min_clearance: float
    tension_min: np.ndarray
    tension_max: np.ndarray
    peak_joint_rate: float
    peak_table_speed: float
    peak_path_speed: float
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when nothing is in the way of running the trajectory."""
        return not self.problems

    def summary(self) -> str:
        """One line per problem, or 'feasible'."""
        if self.ok:
            return "feasible"
        return "\n".join(p.message for p in self.problems)
