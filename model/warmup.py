"""Compile the numba kernels once, so that no command waits for a compiler.

The kernels are compiled on first use and cached next to their sources (``cache=True``).
Cold, the tip IK alone takes seconds to compile: the first drag in the console or the first
``POST /api/commands/tip-target`` would wait for it. ``python -m model.warmup`` (run by the
set-up script) fills the cache; :func:`compile_kernels` (run at service start) is then a
few milliseconds.
"""

from __future__ import annotations

import time

import numpy as np

from model.params import RobotParams


def compile_kernels(params: RobotParams | None = None) -> float:
    """Run every kernel family once on a small problem; the seconds it took."""
    from model import dynamics, kinematics
    from model.obstacles import sphere_clearances
    from model.planning import SteeredPath, plan_tip_path
    from model.tip_ik import solve_tip_ik

    start = time.perf_counter()
    p = RobotParams() if params is None else params
    straight = np.zeros((6, 2))
    kinematics.angles_from_cable_lengths(kinematics.cable_lengths(straight, p), p)
    tip = kinematics.pose_from_angles(straight, p).joint_centers[-1]
    table = p.table_travel[0] + 0.05
    # the loop's sensor frames and snapshots are read-only arrays, which numba types apart
    frozen = straight.copy()
    frozen.setflags(write=False)
    for angles in (straight, frozen):
        kinematics.cable_lengths(angles, p)
        kinematics.play_shortening(angles, np.zeros(6))             # E_fir of an as-built robot
        kinematics.world_joint_centres(angles, table, p)
        dynamics.inverse_dynamics(angles, angles, angles, p)
        dynamics.static_tensions(angles, p)                          # a (read-only) pose with zero rates
        solve_tip_ik(tip + np.array([-0.004, 0.0, 0.004]), angles, p)
        plan_tip_path([tip + np.array([table + 0.03, 0.0, 0.0])], angles, table, p)
    steered = SteeredPath(straight, table, p)                         # follow-the-leader teleoperation
    steered.advance(0.001, [1.0, 0.0])
    sphere_clearances(np.ones((1, 3)), np.ones(1), steered.centres, np.zeros(3), p.disc_radius)
    return time.perf_counter() - start


if __name__ == "__main__":
    print(f"numba kernels compiled and cached in {compile_kernels():.1f} s")
