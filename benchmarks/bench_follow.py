"""Benchmark of follow-the-leader teleoperation on the simulated robot in real time.

Run: ``.venv/bin/python -m benchmarks.bench_follow [--seconds S] [--feed MM_PER_S]``. A service
runtime (the loop in its real-time process, the prototype robot in dual loop) is driven the way
the console drives it, a command every 100 ms: feed straight in, then steer left and up, right,
down, for ``--seconds``; then it retracts all the way. Prints, side by side:

- the true joint centres' (the simulator's ground truth) largest distance from the path the tip
  traced (the recorded steered path), median and max over the feed, mm; target <= 1 mm;
- the commanded joint centres' distance from it (the follow-the-leader solution itself), mm;
- the retract's return error at the tip, commanded and true, mm; target <= 0.5 mm;
- protective stops (none expected).

With ``--course NAME`` (``backend/courses/``) the course's spheres are the obstacles and the
tip is steered through its rings by pursuit of their centres (as an operator would), and the
true link tubes' least clearance to the spheres is printed too.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from backend.config import Settings
from backend.runtime import Runtime
from model.kinematics import world_joint_centres
from model.planning import pursuit_rates

PHASES = [  # (fraction of the feed time, yaw rate, pitch rate) rad/s
    (0.15, 0.0, 0.0), (0.3, 0.08, 0.04), (0.3, -0.08, 0.0), (0.25, 0.0, -0.06)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=12.0, help="s of feeding in")
    parser.add_argument("--feed", type=float, default=20.0, help="feed speed, mm/s")
    parser.add_argument("--course", help="a confined-space course (backend/courses/): feed straight through it "
                                         "and report the least clearance of the true link tubes")
    args = parser.parse_args()
    settings = Settings(data_dir=Path(tempfile.mkdtemp()) / "var", viser=False, foxglove_port=None,
                        token="bench-follow-token-0123", record_motion=False)
    rt = Runtime(settings).start()
    try:
        run(rt, args.seconds, args.feed / 1000.0, args.course)
    finally:
        rt.stop()


def _wait_running(rt, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        snap = rt.loop.snapshot
        if snap is not None and snap.state.value == "running" and not rt.loop.tensioning:
            return
        if snap is not None and snap.state.value == "protective_stop":
            rt.loop.reset()
        time.sleep(0.1)
    raise SystemExit("the loop did not start running")


def _pursuit(rt, targets: list, feed: float) -> tuple[float, float]:
    """Heading rates (yaw, pitch) rad/s towards the next ring centre ahead, as an operator steers."""
    path = rt.follow_teleop.current_path
    snap = rt.loop.snapshot
    tip = world_joint_centres(snap.desired_angles, snap.table_desired, rt.params)[-1]
    return pursuit_rates(tip, path.tip_frame if path is not None else np.eye(3), targets, feed)


def run(rt, seconds: float, feed: float, course: str | None = None) -> None:
    params = rt.params
    phases = PHASES
    obstacles = []
    if course is not None:
        from backend.courses import load_course
        from model.obstacles import Sphere

        loaded = load_course(course)
        rt.console.set_obstacles(loaded.obstacles)
        obstacles = [Sphere(o["center"], o["radius"], o["name"]) for o in loaded.obstacles]
        targets = loaded.gates
        phases = [(1.0, None, None)]                    # steered by pursuit of the ring centres
    _wait_running(rt)
    rt.loop.set_joint_target(np.zeros((6, 2)), 0.05)
    time.sleep(0.2)                                # (the move starts at a later tick)
    while not rt.loop.snapshot.reference_done:
        time.sleep(0.1)
    time.sleep(0.5)
    start = rt.loop.snapshot
    start_truth = rt.loop.truth()
    start_tip = world_joint_centres(start.desired_angles, start.table_desired, params)[-1]
    follow = rt.follow_teleop
    samples = []                                   # (true centres, commanded centres)
    stops = 0
    for fraction, yaw, pitch in phases:
        end = time.monotonic() + fraction * seconds
        while time.monotonic() < end:
            if yaw is None:
                yaw, pitch = _pursuit(rt, targets, feed)
            try:
                in_status = follow.steer(feed=feed, yaw_rate=yaw, pitch_rate=pitch, owner="bench")
            except Exception as exc:
                raise SystemExit(f"refused: {exc}; the last session ended: {follow.last_end}") from None
            if course is not None:
                yaw = pitch = None
            time.sleep(0.1)
            truth = rt.loop.truth()
            snap = rt.loop.snapshot
            if snap.state.value != "running":
                stops += 1
                break
            if truth is not None:
                samples.append((world_joint_centres(truth.angles, truth.table_position, params),
                                world_joint_centres(snap.desired_angles, snap.table_desired, params)))
    plan = in_status.get("plan_time") or {}
    follow.end("bench: fed in")
    time.sleep(1.0)
    path = follow.last_path.path
    fed = follow.last_path.fed_to - follow.last_path.start_table
    true_dev = np.array([path.closest(t[1:])[1].max() for t, _ in samples[5:]])
    if obstacles:
        from model.obstacles import backbone_clearance

        least = min(float(backbone_clearance(ob, t, np.array([t[0, 0] - params.link_length_array()[0], 0, 0]),
                                             params.disc_radius).min()) for t, _ in samples for ob in obstacles)
    cmd_dev = np.array([path.closest(c[1:])[1].max() for _, c in samples[5:]])
    bent = np.degrees(np.abs(rt.loop.snapshot.desired_angles).max())
    # retract all the way
    end = time.monotonic() + fed / feed + 3.0
    while time.monotonic() < end:
        status = follow.steer(feed=-feed, owner="bench")
        if status.get("stopped_by") and "start" in status["stopped_by"] and rt.loop.snapshot.reference_done:
            break
        time.sleep(0.1)
    follow.end("bench: retracted")
    time.sleep(1.5)
    back = rt.loop.snapshot
    truth = rt.loop.truth()
    cmd_err = np.linalg.norm(world_joint_centres(back.desired_angles, back.table_desired, params)[-1] - start_tip)
    true_err = (np.nan if truth is None or start_truth is None else
                np.linalg.norm(world_joint_centres(truth.angles, truth.table_position, params)[-1]
                               - world_joint_centres(start_truth.angles, start_truth.table_position, params)[-1]))
    print(f"follow-the-leader benchmark: prototype robot, dual loop, {feed * 1e3:.0f} mm/s, "
          f"{fed * 1e3:.0f} mm fed, largest joint angle {bent:.1f} deg, path {path.length * 1e3:.0f} mm")
    print(f"true joint centres off the traced path       median {np.median(true_dev) * 1e3:6.3f} mm   "
          f"max {true_dev.max() * 1e3:6.3f} mm   target <= 1 mm: {'met' if true_dev.max() <= 1e-3 else 'NOT met'}")
    print(f"commanded joint centres off the traced path  median {np.median(cmd_dev) * 1e3:6.3f} mm   "
          f"max {cmd_dev.max() * 1e3:6.3f} mm")
    print(f"retract to the start: tip error commanded {cmd_err * 1e3:.4f} mm, true {true_err * 1e3:.4f} mm "
          f"(true against the true start)   target <= 0.5 mm: {'met' if max(cmd_err, true_err) <= 5e-4 else 'NOT met'}")
    if obstacles:
        print(f"course {course}: least clearance of the true link tubes {least * 1e3:.1f} mm "
              f"(the feed stops 2 mm short of an obstacle); feed stopped by: {in_status.get('stopped_by')}")
    if plan:
        print(f"planning one trajectory (look-ahead with every limit check), the last 100: median "
              f"{plan['median'] * 1e3:.1f} ms, max {plan['max'] * 1e3:.1f} ms, posted every {plan['period'] * 1e3:.0f} ms")
    print(f"protective stops: {stops}; state at the end: {back.state.value}")


if __name__ == "__main__":
    main()
