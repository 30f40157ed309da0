"""Tip-following (follow-the-leader) path planning with the sliding table, and joint-space moves.

Frames. The kinematics' global frame rides on the sliding table (origin at the proximal end
of Link_0). Planning uses a *world* frame fixed to the ground: ``x_world = x_arm +
table_position * X``. Waypoints, paths and obstacles are in the world frame.

The package, in dependency order (each module imports only those before it):

- :mod:`~model.planning.errors`: :class:`PlanningError`, :class:`PlanLimits`;
- :mod:`~model.planning.report`: :class:`Problem`, :class:`FeasibilityReport`;
- :mod:`~model.planning.path`: the C2 tip path, :class:`TipPath`, :func:`tip_path`;
- :mod:`~model.planning.follow_the_leader`: the chain on the path, :class:`FollowTheLeader`,
  :func:`follow_the_leader`, :func:`follow_the_leader_step`;
- :mod:`~model.planning.timing`: the table's speed bounds and time profile along the path;
- :mod:`~model.planning.feasibility`: every limit checked on a sampled trajectory;
- :mod:`~model.planning.tip_plan`: :func:`plan_tip_path`, :class:`Plan`;
- :mod:`~model.planning.joint_moves`: :func:`plan_joint_move`, :class:`JointTrajectory`;
- :mod:`~model.planning.continuous`: :func:`paper_continuous_path`, the paper's test path;
- :mod:`~model.planning.steering`: :class:`SteeredPath`, the path that grows where the tip is
  steered (follow-the-leader teleoperation), :func:`min_bend_radius`,
  :func:`curvature_from_steering`, :func:`pursuit_rates`.

The public names are all importable from ``model.planning``.
"""

from __future__ import annotations

from model.planning.continuous import paper_continuous_path
from model.planning.errors import PlanLimits, PlanningError
from model.planning.follow_the_leader import FollowTheLeader, follow_the_leader, follow_the_leader_step
from model.planning.joint_moves import JointTrajectory, plan_joint_move
from model.planning.path import TipPath, tip_path
from model.planning.report import FeasibilityReport, Problem
from model.planning.steering import SteeredPath, curvature_from_steering, min_bend_radius, pursuit_rates
from model.planning.tip_plan import Plan, plan_tip_path

__all__ = [
    "FeasibilityReport",
    "FollowTheLeader",
    "JointTrajectory",
    "Plan",
    "PlanLimits",
    "PlanningError",
    "Problem",
    "SteeredPath",
    "TipPath",
    "curvature_from_steering",
    "follow_the_leader",
    "follow_the_leader_step",
    "min_bend_radius",
    "paper_continuous_path",
    "plan_joint_move",
    "plan_tip_path",
    "pursuit_rates",
    "tip_path",
]
