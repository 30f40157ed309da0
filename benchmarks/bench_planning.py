"""Benchmark of follow-the-leader planning and tip inverse kinematics.

Run: ``.venv/bin/python -m benchmarks.bench_planning``. Prints median and p99 of
- one follow-the-leader step (six sphere-path intersections, eq 2 frames, eqs 14-15 angles):
  compiled, as the planner runs it (per step, timed in batches of 100), and one call of the
  Python API ``follow_the_leader_step``; target <= 100 us, the published geometric method
  reports < 500 us per step for 10 sections;
- planning a 0.5 m tip path at 1 ms resolution, end to end (path, chain, time profile,
  feasibility report with inverse dynamics every 10 ms), and without the tension check;
- one tip-IK solve: a drag event (target 1 mm from the last solution, warm-started) and a
  jump to a random reachable target; target <= 1000 us;
- one steered follow-the-leader update (``SteeredPath.advance``: the path's C2 extension at the
  tip, the chain solved on it, the joint-limit and table checks), 0.5 mm a step with changing
  steering, and one retract step; target <= 200 us; and the same update with every limit the
  console's follow-the-leader checks at each look-ahead step (the cables' lengths for their
  speed, the tensions by inverse dynamics within [T_min, T_max], the exact clearance of the link
  tubes to the 48 spheres of the ``rings-bent`` course).
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks._timing import per_call, row
from model import planning as pl
from model._path_kernels import _follow_batch
from model.dynamics import inverse_dynamics
from model.kinematics import cable_lengths, pose_from_angles
from model.obstacles import sphere_clearances
from model.params import RobotParams
from model.planning import feasibility
from model.planning.steering import SteeredPath
from model.tip_ik import solve_tip_ik


def half_metre_path(params: RobotParams) -> np.ndarray:
    """Waypoints of a 0.5 m 3D tip path ahead of the straight arm (table at 0)."""
    tip = params.link_length_array().sum()
    x = np.linspace(0.0, 0.48, 17)[1:]
    return np.stack([tip + x, 0.04 * np.sin(np.pi * x / 0.48), 0.05 * 0.5 * (1 - np.cos(np.pi * x / 0.24))], axis=1)


def main() -> None:
    params = RobotParams()
    straight = np.zeros((6, 2))
    waypoints = half_metre_path(params)
    path = pl.tip_path(waypoints, straight, 0.0, params)
    print(f"planning benchmark: path of {path.length - path.start_tip_arc:.3f} m beyond the tip")

    # Follow-the-leader step, compiled: batches of 100 consecutive steps of 0.05 mm.
    lengths = params.link_length_array()
    n = 100
    taus = np.ascontiguousarray(np.linspace(0.0, 0.4, 200 * n))
    u = np.empty((n, 7))
    pts = np.empty((n, 7, 3))
    ang = np.empty((n, 6, 2))
    dev = np.empty(n)
    st = np.empty(n, dtype=np.int64)
    batch = [0]

    def hundred_steps():
        k = batch[0] % 200
        batch[0] += 1
        _follow_batch(path.breaks, path.coeffs, path.line_start, path.straight_length,
                      taus[k * n:(k + 1) * n] + lengths[0], lengths, u, pts, ang, dev, st)

    per_step = per_call(hundred_steps, repeat=2000) / n
    print(row("follow-the-leader step (compiled, per step)", per_step, target_us=100))
    tau = [0.0]

    def one_step():
        tau[0] = (tau[0] + 1e-4) % 0.4
        pl.follow_the_leader_step(path, tau[0], params)

    print(row("follow-the-leader step (Python API call)", per_call(one_step, repeat=2000), target_us=100))

    # Plan a 0.5 m path at 1 ms.
    pl.plan_tip_path(waypoints, straight, 0.0, params)
    full, quick = [], []
    for _ in range(7):
        t0 = time.perf_counter()
        plan = pl.plan_tip_path(waypoints, straight, 0.0, params)
        full.append(time.perf_counter() - t0)
    no_dyn = feasibility._inverse_dynamics
    try:
        feasibility._inverse_dynamics = None
        for _ in range(7):
            t0 = time.perf_counter()
            pl.plan_tip_path(waypoints, straight, 0.0, params)
            quick.append(time.perf_counter() - t0)
    finally:
        feasibility._inverse_dynamics = no_dyn
    print(f"plan 0.5 m path at 1 ms ({len(plan.times)} samples, {plan.duration:.2f} s of motion, "
          f"feasible: {plan.report.ok})")
    print(f"  {'end to end':<40} median {np.median(full) * 1e3:8.1f} ms   max {np.max(full) * 1e3:8.1f} ms")
    print(f"  {'without the tension check':<40} median {np.median(quick) * 1e3:8.1f} ms   max {np.max(quick) * 1e3:8.1f} ms")

    # Tip IK.
    rng = np.random.default_rng(0)
    lim = params.joint_limit_array() * 0.5
    current = rng.uniform(lim[..., 0], lim[..., 1])
    state = {"q": current, "target": pose_from_angles(current, params).tip, "dir": np.array([0.0, 1.0, 0.0])}

    def drag():
        t = state["target"] + 1e-3 * state["dir"]
        if np.linalg.norm(t - [lengths[0], 0, 0]) > 0.5:          # bounce inside the workspace
            state["dir"] = -state["dir"]
            t = state["target"] + 1e-3 * state["dir"]
        state["q"] = solve_tip_ik(t, state["q"], params)
        state["target"] = t

    print(row("tip IK, drag event (1 mm, warm start)", per_call(drag, repeat=2000), target_us=1000))
    starts = rng.uniform(lim[..., 0], lim[..., 1], size=(2000, 6, 2))
    goals = pose_from_angles(rng.uniform(lim[..., 0], lim[..., 1], size=(2000, 6, 2)), params).tip
    k = [0]

    def jump():
        i = k[0] % 2000
        k[0] += 1
        solve_tip_ik(goals[i], starts[i], params)

    print(row("tip IK, random reachable target", per_call(jump, repeat=2000), target_us=1000))

    # Steered follow-the-leader: 0.5 mm steps, the steering turning (a path of ~0.5 m at the end)
    steered = SteeredPath(straight, 0.02, params)
    step = [0]

    def advance():
        k = step[0]
        step[0] += 1
        steered.advance(0.0005, [4.0 * np.sin(k / 80.0), 2.0 * np.cos(k / 50.0)])

    print(row("steered follow-the-leader update (advance 0.5 mm)", per_call(advance, repeat=900, warmup=20),
              target_us=200))
    print(row("steered follow-the-leader retract (0.5 mm)", per_call(lambda: steered.retract(0.0005), repeat=800),
              target_us=200))

    # the same update with the console's look-ahead checks, among the rings-bent course's spheres
    from backend.courses import load_course

    spheres = load_course("rings-bent").obstacles
    centres = np.array([o["center"] for o in spheres])
    radii = np.array([o["radius"] for o in spheres])
    checked = SteeredPath(straight, 0.02, params)
    zero = np.zeros((6, 2))

    def checked_update():
        k = step[0]
        step[0] += 1
        angles = checked.advance(0.0005, [2.0 * np.sin(k / 80.0), 1.0 * np.cos(k / 50.0)])
        cable_lengths(angles, params)
        inverse_dynamics(angles, zero, zero, params)
        sphere_clearances(centres, radii, checked.centres, np.array([checked.table, 0.0, 0.0]), params.disc_radius)

    print(row(f"steered update with every look-ahead check ({len(spheres)} spheres)",
              per_call(checked_update, repeat=600, warmup=20), target_us=200))


if __name__ == "__main__":
    main()
