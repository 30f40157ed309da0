"""What each kind of job does: move-to, tip-following path, retract along it, the section 6 experiments.

Handlers run in a lane thread of the :class:`~backend.jobs.runner.JobRunner`. They talk to the
control loop only through its public command methods and its ``snapshot``. Parameters come
validated by the caller (the HTTP routes' request models) and are stored as JSON.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.control.loop import LoopCommandError
from backend.control.reference import synchronised_duration
from backend.control.snapshot import LoopState
from backend.jobs.runner import JobCancelled, JobContext, JobFailed
from backend.telemetry import jsonable
from backend.tuning.tune import report_dir, report_png_name
from model.gain_files import PRESET_NAME
from model.profiles import PEAK_RATE, min_jerk

POLL = 0.02   # s between looks at the snapshot while a job waits for the robot


@dataclass(frozen=True, eq=False)
class Route:
    """A motion the robot came in by: ``times`` (n,) s, ``angles`` (n, 6, 2) rad, ``table`` (n,) m."""

    kind: str                  # "tip path", "teleoperation path"
    times: np.ndarray
    angles: np.ndarray
    table: np.ndarray

    def reversed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same motion backwards in time (the same poses, rates and speeds: within the same
        limits), from the route's end to its start."""
        return self.times[-1] - self.times[::-1], self.angles[::-1].copy(), self.table[::-1].copy()


# ============================================================================ helpers
def _running_snapshot(ctx: JobContext):
    snap = ctx.runtime.loop.snapshot
    if snap is None or snap.state is not LoopState.RUNNING:
        state = ("not started" if snap is None else
                 "stopped by an e-stop" if snap.state is LoopState.ESTOP else snap.state.value)
        why = "" if snap is None or not snap.trips else ": " + "; ".join(t.message for t in snap.trips)
        raise JobFailed(f"the control loop is {state}{why}")
    return snap


def _wait_tensioned(ctx: JobContext, timeout: float = 10.0) -> None:
    """Wait for the loop's start-up tension ramp to end before moving."""
    end = time.monotonic() + timeout
    while ctx.runtime.loop.tensioning:
        if time.monotonic() > end:
            raise JobFailed("the cables did not tension up at start-up")
        ctx.wait(POLL)


def _check_or_hold(ctx: JobContext) -> None:
    """:meth:`JobContext.check`; a cancelled or aborted job first holds the robot where it is."""
    try:
        ctx.check()
    except (JobCancelled, JobFailed):
        ctx.runtime.loop.hold()
        raise


def _follow(ctx: JobContext, ref_id: int, duration: float, timeout: float, what: str):
    """Wait until the loop's reference ``ref_id`` (or a later one) is done; progress by elapsed time."""
    loop = ctx.runtime.loop
    started = time.monotonic()
    while True:
        _check_or_hold(ctx)
        snap = _running_snapshot(ctx)
        if snap.reference_id >= ref_id and snap.reference_done:
            return snap
        elapsed = time.monotonic() - started
        if elapsed > timeout:
            loop.hold()
            raise JobFailed(f"{what} did not finish within {timeout:g} s")
        if duration > 0:
            ctx.progress(0.95 * min(elapsed / duration, 1.0), what)
        time.sleep(POLL)


def _settle(ctx: JobContext, seconds: float):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ctx.check()
        _running_snapshot(ctx)
        time.sleep(POLL)
    return _running_snapshot(ctx)


def _arrival(snap, target: np.ndarray, table: float | None) -> dict:
    err = np.asarray(snap.measured_angles) - target
    out = {"measured_angles": snap.measured_angles, "desired_angles": snap.desired_angles,
           "max_angle_error": float(np.abs(err).max()), "max_angle_error_deg": float(np.degrees(np.abs(err).max())),
           "table_measured": snap.table_measured, "table_desired": snap.table_desired, "tick": snap.tick}
    if table is not None:
        out["table_error"] = float(snap.table_measured - table)
    return jsonable(out)


# ============================================================================ move-to
def move_to(ctx: JobContext):
    """Synchronised smooth move to ``angles`` (6, 2) rad (and ``table`` m), then settle."""
    rt = ctx.runtime
    loop = rt.loop
    target = np.asarray(ctx.params["angles"], dtype=float)
    table = ctx.params.get("table")
    _wait_tensioned(ctx)
    snap = _running_snapshot(ctx)
    cfg = loop.config
    goal_table = snap.table_desired if table is None else float(table)
    duration = synchronised_duration(np.asarray(snap.desired_angles), target, cfg.max_joint_rate, cfg.max_joint_accel,
                                     snap.table_desired, goal_table, cfg.table_rate, cfg.table_accel)
    timeout = float(ctx.params.get("timeout_s") or rt.settings.move_timeout_s)
    try:
        ref_id = loop.set_joint_target(target, table)
    except LoopCommandError as exc:
        raise JobFailed(str(exc)) from None
    ctx.progress(0.0, f"moving ({duration:.1f} s)", force=True)
    _follow(ctx, ref_id, duration, timeout, "the move")
    ctx.progress(0.95, "settling", force=True)
    final = _settle(ctx, float(ctx.params.get("settle_s", 0.5)))
    return {"duration": duration, **_arrival(final, target, table)}


# ============================================================================ tip path
def _limits(params: dict):
    from model.planning import PlanLimits

    given = {k: v for k, v in (params.get("limits") or {}).items() if v is not None}
    return PlanLimits(**given)


def _obstacles(params: dict):
    from model.obstacles import Sphere

    return [Sphere(tuple(o["center"]), float(o["radius"]), o.get("name", "sphere"))
            for o in params.get("obstacles") or []]


def _report_dict(report) -> dict:
    return jsonable({"feasible": bool(report.ok), "summary": report.summary(),
                     "problems": [p.__dict__ for p in report.problems], "max_deviation": report.max_deviation,
                     "min_clearance": report.min_clearance, "tension_min": report.tension_min,
                     "tension_max": report.tension_max, "peak_joint_rate": report.peak_joint_rate,
                     "peak_table_speed": report.peak_table_speed, "peak_path_speed": report.peak_path_speed,
                     "notes": list(report.notes)})


def _preview(plan, params, samples: int) -> dict:
    from model.kinematics import pose_from_angles

    idx = np.unique(np.linspace(0, len(plan.times) - 1, samples).round().astype(int))
    angles = plan.angles[idx]
    centres = pose_from_angles(angles, params).joint_centers          # (n, 7, 3) arm frame
    centres = centres + plan.table[idx, None, None] * np.array([1.0, 0.0, 0.0])
    return jsonable({"times": plan.times[idx], "angles": angles, "table": plan.table[idx],
                     "tip": centres[:, -1, :], "joint_centers": centres})


def tip_path_lane(params: dict) -> str:
    return "robot" if params.get("action") == "execute" else "compute"


def tip_path(ctx: JobContext):
    """Plan a follow-the-leader path from the current reference; preview it; or execute it."""
    from model.planning import PlanningError, plan_tip_path

    rt = ctx.runtime
    loop = rt.loop
    p = ctx.params
    action = p.get("action", "plan")
    if action == "execute":
        _wait_tensioned(ctx)
    snap = _running_snapshot(ctx) if action == "execute" else loop.snapshot
    if snap is None:
        raise JobFailed("the control loop has not started")
    if action == "execute" and not snap.reference_done:
        raise JobFailed("the robot is moving: wait for the current motion to end")
    ctx.progress(0.0, "planning", force=True)
    directions = p.get("directions")
    try:
        plan = plan_tip_path(np.asarray(p["waypoints"], dtype=float), np.asarray(snap.desired_angles),
                             float(snap.table_desired), rt.params, _limits(p),
                             directions=None if directions is None else [None if d is None else np.asarray(d)
                                                                         for d in directions],
                             obstacles=_obstacles(p), dt=loop.period, check=(action == "execute"))
    except PlanningError as exc:
        detail = {"reason": exc.reason, "waypoint": exc.waypoint, "time": exc.time}
        raise JobFailed(f"{exc} ({', '.join(f'{k}={v}' for k, v in detail.items() if v is not None)})") from None
    except ValueError as exc:
        raise JobFailed(f"cannot plan: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a planner bug on odd input fails the job, with its reason
        raise JobFailed(f"the planner failed on this input: {exc!r}") from None
    ctx.check()
    result = {"duration": plan.duration, "samples": len(plan.times), "start_table": float(plan.table[0]),
              "end_table": float(plan.table[-1]), "report": _report_dict(plan.report)}
    if action == "preview":
        result["preview"] = _preview(plan, rt.params, int(p.get("preview_samples", 200)))
    if action != "execute":
        return result
    # execute: the plan starts at the reference the loop holds now
    now = _running_snapshot(ctx)
    if np.abs(np.asarray(now.desired_angles) - plan.angles[0]).max() > 1e-6 or not now.reference_done:
        raise JobFailed("the robot moved while the path was planned; submit it again")
    timeout = float(p.get("timeout_s") or max(rt.settings.move_timeout_s, 2.0 * plan.duration + 10.0))
    if getattr(rt, "recorder", None) is not None:          # the recording's /csr/scene: path and obstacles
        rt.recorder.set_scene(plan.path.point(np.linspace(0.0, plan.path.length, 200)),
                              [(o.center, o.radius) for o in _obstacles(p)])
    try:
        ref_id = loop.run_trajectory(plan.times, plan.angles, plan.table)
    except LoopCommandError as exc:
        raise JobFailed(str(exc)) from None
    ctx.progress(0.0, f"following the path ({plan.duration:.1f} s)", force=True)
    _follow(ctx, ref_id, plan.duration, timeout, "the path")
    rt.last_route = Route("tip path", plan.times, plan.angles, plan.table)
    final = _settle(ctx, 0.3)
    result.update(_arrival(final, plan.angles[-1], float(plan.table[-1])))
    return result


# ============================================================================ retract
RETRACT_SPEED = 0.02          # m/s, the table's peak speed retracting a teleoperation path


def _retract_route(rt, snap) -> Route:
    """The route the robot came in by and is still at the end of: the last executed tip path, or
    the last follow-the-leader teleoperation path (whichever is the robot's); else JobFailed."""
    angles, table = np.asarray(snap.desired_angles, dtype=float), float(snap.table_desired)
    follow = getattr(rt, "follow_teleop", None)
    steered = None if follow is None else follow.last_path
    routes = []
    if steered is not None and steered.start_table < table <= steered.fed_to + 1e-9:
        try:
            on_path = np.abs(steered.pose_at([table])[0] - angles).max() < 1e-6
        except ValueError:
            on_path = False
        if on_path:
            distance = table - steered.start_table
            duration = max(PEAK_RATE * distance / RETRACT_SPEED, 0.5)
            times = np.arange(0.0, duration + 1e-9, rt.loop.period * 5)
            s, _, _ = min_jerk(times / duration)
            tables = steered.start_table + distance * s           # forward: start -> here
            routes.append(Route("teleoperation path", times, steered.pose_at(tables), tables))
    tip = getattr(rt, "last_route", None)
    if tip is not None and np.abs(tip.angles[-1] - angles).max() < 1e-6 and abs(tip.table[-1] - table) < 1e-6:
        routes.append(tip)
    if not routes:
        raise JobFailed("the robot is not at the end of a path it came in by (the last tip path or "
                        "follow-the-leader session): nothing to retract along")
    return routes[0]


def retract(ctx: JobContext):
    """Back along the path the robot came in by, to its start (the time-reversed motion)."""
    rt = ctx.runtime
    loop = rt.loop
    _wait_tensioned(ctx)
    snap = _running_snapshot(ctx)
    if not snap.reference_done:
        raise JobFailed("the robot is moving: wait for the current motion to end")
    route = _retract_route(rt, snap)
    times, angles, table = route.reversed()
    duration = float(times[-1])
    try:
        ref_id = loop.run_trajectory(times, angles, table)
    except LoopCommandError as exc:
        raise JobFailed(str(exc)) from None
    ctx.progress(0.0, f"retracting along the {route.kind} ({duration:.1f} s)", force=True)
    timeout = float(ctx.params.get("timeout_s") or max(rt.settings.move_timeout_s, 2.0 * duration + 10.0))
    _follow(ctx, ref_id, duration, timeout, f"the retract along the {route.kind}")
    final = _settle(ctx, 0.3)
    result = {"route": route.kind, "duration": duration, "start_table": float(table[0]),
              "end_table": float(table[-1])}
    result.update(_arrival(final, angles[-1], float(table[-1])))
    return result


# ============================================================================ calibration
def _hold_and_sample(ctx: JobContext, seconds: float, readings: list) -> None:
    """Keep every new snapshot for ``seconds`` while the robot holds its pose (a cancel holds)."""
    from backend.experiments.calibration import Reading

    end = time.monotonic() + seconds
    last_tick = -1
    while time.monotonic() < end:
        _check_or_hold(ctx)
        snap = _running_snapshot(ctx)
        if snap.tick != last_tick:
            readings.append(Reading.of(snap))
            last_tick = snap.tick
        time.sleep(CALIBRATION_POLL)


#: s between two samples of the snapshot while a calibration pose is held
CALIBRATION_POLL = 0.004


def _slow_move(start: np.ndarray, goal: np.ndarray, table: float, rate: float, accel: float, period: float):
    """A minimum-jerk move (times (n,) s, angles (n, 6, 2) rad, table (n,) m) from ``start`` to
    ``goal`` at a top joint rate of ``rate`` rad/s, the table still."""
    duration = max(synchronised_duration(start, goal, rate, accel), 5 * period)
    times = np.append(np.arange(0.0, duration, 5 * period), duration)
    s, _, _ = min_jerk(times / duration)
    return times, start + (goal - start) * s[:, None, None], np.full(len(times), table)


def _compute_nice(rt) -> int:
    """The nice value of a job's computing process: ``job_nice`` (it takes every CPU it gets: the
    web side and the robot's processes go first), or the server's own if that is higher (raising
    a value needs no privilege, so setting it is never refused)."""
    return max(rt.settings.job_nice, os.getpriority(os.PRIO_PROCESS, 0))


def _compute_priority(rt, pid: int) -> None:
    """Process ``pid`` at :func:`_compute_nice` (a process already gone is left)."""
    from drivers.realtime import set_nice

    set_nice(_compute_nice(rt), pid)


def _identify_apart(ctx: JobContext, data, per_hole: bool):
    """:func:`model.calibration.identify` in a process of its own (tens of seconds of fitting
    must not hold the service's interpreter); a cancel or a shutdown terminates it."""
    import multiprocessing

    from model.calibration import identify

    from drivers.realtime import set_nice

    context = multiprocessing.get_context("spawn")
    with context.Pool(1, initializer=set_nice, initargs=(_compute_nice(ctx.runtime),)) as pool:
        pending = pool.apply_async(identify, (data,), {"per_hole": per_hole})
        while not pending.ready():
            try:
                ctx.check()
            except (JobCancelled, JobFailed):
                pool.terminate()
                raise
            pending.wait(0.2)
        try:
            return pending.get()
        except Exception as exc:  # noqa: BLE001 - the fit's failure fails the job, with its reason
            raise JobFailed(f"the identification failed: {exc!r}") from None


def calibrate(ctx: JobContext):
    """Identify the live robot as built: hold excitation poses in dual loop, average the raw
    readings, fit (:func:`model.calibration.identify`) and write the calibrated model's TOML
    under the data dir. The robot returns to the pose it started at; a cancel leaves it holding."""
    from backend.experiments import calibration as cal

    rt = ctx.runtime
    loop = rt.loop
    p = ctx.params
    snap = _running_snapshot(ctx)
    if snap.tensioning or loop.tensioning:
        raise JobFailed("the cables are still being tensioned up: calibrate once the robot holds its start pose")
    if snap.mode != "dual":
        raise JobFailed(f"the calibration holds its poses in dual loop (the cables stay taut and the angles "
                        f"are held); the loop is in {snap.mode} mode: switch it to dual first")
    if not snap.reference_done:
        raise JobFailed("the robot is moving: wait for the current motion to end")
    settle, average = float(p.get("settle_s", cal.SETTLE_S)), float(p.get("average_s", cal.AVERAGE_S))
    try:
        poses = cal.excitation_poses(rt.params, int(p.get("poses", cal.DEFAULT_POSES)),
                                     np.radians(float(p.get("amplitude_deg", cal.DEFAULT_AMPLITUDE_DEG))),
                                     int(p.get("seed", 0)))
    except ValueError as exc:
        raise JobFailed(str(exc)) from None
    start, start_table = np.asarray(snap.desired_angles, dtype=float), float(snap.table_desired)
    cfg = loop.config
    timeout = float(rt.settings.move_timeout_s)
    readings: list = []
    here = start
    for k, pose in enumerate(poses):
        what = f"pose {k + 1} of {len(poses)}"
        times, angles, table = _slow_move(here, pose, float(snap.table_desired), cal.MOVE_RATE, cfg.max_joint_accel,
                                          loop.period)
        duration = float(times[-1])
        try:
            ref_id = loop.run_trajectory(times, angles, table)
        except LoopCommandError as exc:
            raise JobFailed(f"{what}: {exc}") from None
        ctx.progress(0.9 * k / len(poses), f"moving to {what}", force=True)
        _follow(ctx, ref_id, 0.0, timeout + duration, f"the move to {what}")
        ctx.progress(0.9 * (k + 0.5) / len(poses), f"holding {what}", force=True)
        _hold_and_sample(ctx, settle + average + 2 * CALIBRATION_POLL, readings)    # each pose its own reference
        here = pose
    ctx.progress(0.9, "returning to the start pose", force=True)
    try:
        ref_id = loop.set_joint_target(start, start_table)
    except LoopCommandError as exc:
        raise JobFailed(f"the return to the start pose: {exc}") from None
    _follow(ctx, ref_id, 0.0, timeout + synchronised_duration(here, start, cfg.max_joint_rate, cfg.max_joint_accel),
            "the return to the start pose")
    try:
        data = cal.holds(readings, rt.params.sensor_calibration, settle_s=settle, average_s=average)
    except ValueError as exc:
        raise JobFailed(f"too few poses were held steady: {exc}") from None
    if len(data.motors) < len(poses):
        raise JobFailed(f"only {len(data.motors)} of {len(poses)} poses were held steady in dual loop for "
                        f"{settle + average:g} s (a trip, a mode change or another command in between?)")
    ctx.progress(0.95, f"identifying the robot from {len(data.motors)} poses", force=True)
    result = _identify_apart(ctx, data, bool(p.get("per_hole", True)))
    out_dir = Path(rt.settings.data_dir) / "calibrations"
    out_dir.mkdir(parents=True, exist_ok=True)
    toml = out_dir / f"{ctx.job.id}.toml"
    robot = {"sim": "simulated", "can": "CAN"}.get(rt.settings.driver, rt.settings.driver)
    source = f"job {ctx.job.id} on the {robot} robot" + (f", recording {ctx.recording}" if ctx.recording else "")
    calibrated = result.recorded(source)
    calibrated.to_toml(toml)
    text = cal.report(result)
    (out_dir / f"{ctx.job.id}.txt").write_text(text + "\n")
    record = calibrated.calibration_record
    return jsonable({"robot_params_file": str(toml), "report_file": str(out_dir / f"{ctx.job.id}.txt"),
                     "report": text, "model": calibrated.describe(), "use": f"csr serve --robot-params {toml}",
                     **record.model_dump(), "rank": result.rank, "condition": result.condition})


# ============================================================================ experiments
_PROGRESS_LINE = re.compile(r"\]\s+(?P<what>.+)$")


def _experiment_steps(protocol: str, mode: str) -> int:
    from backend.experiments.protocols import MODES, PROTOCOLS, STEADY_PROTOCOLS, steady_cases

    n_modes = len(MODES) if mode == "all" else 1
    protocols = PROTOCOLS if protocol == "all" else (protocol,)
    return sum((len(steady_cases(p)) if p in STEADY_PROTOCOLS else 1) * n_modes for p in protocols)


def experiment(ctx: JobContext):
    """Run ``csr experiment`` in a subprocess (the GIL stays free for the loop); progress from stderr."""
    rt = ctx.runtime
    p = ctx.params
    out_dir = Path(rt.settings.data_dir) / "experiments"
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"{ctx.job.id}.json"
    cmd = [sys.executable, "-m", "backend.cli", "experiment", p["protocol"], "--mode", p.get("mode", "all"),
           "--seed", str(p.get("seed", 0)), "--preset", p.get("preset", "prototype"),
           "--gains", p.get("gains_file") or p.get("gains", "tuned"), "--json", str(out)]
    if rt.settings.robot_params is not None:            # the service's robot model, calibrated or not
        cmd += ["--robot-params", str(rt.settings.robot_params)]
    total = max(1, _experiment_steps(p["protocol"], p.get("mode", "all")))
    timeout = float(p.get("timeout_s") or 6 * 3600)
    log = out_dir / f"{ctx.job.id}.log"
    with open(log, "w") as stdout:
        proc = subprocess.Popen(cmd, stdout=stdout, stderr=subprocess.PIPE, text=True, bufsize=1,
                                cwd=str(Path(__file__).resolve().parents[2]))
    _compute_priority(rt, proc.pid)
    started = time.monotonic()
    steps = 0
    tail: list[str] = []
    import threading

    def read_stderr():
        nonlocal steps
        for line in proc.stderr:
            line = line.rstrip()
            tail.append(line)
            del tail[:-20]
            m = _PROGRESS_LINE.search(line)
            if m and ("case" in line or "continuous" in line) and "written" not in line:
                steps += 1
                ctx.progress((steps - 1) / total, m.group("what"), force=True)

    reader = threading.Thread(target=read_stderr, name=f"experiment-{ctx.job.id}", daemon=True)
    reader.start()
    try:
        while proc.poll() is None:
            if ctx.cancelled.is_set() or time.monotonic() - started > timeout:
                proc.terminate()
                try:
                    proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                if ctx.cancelled.is_set():
                    ctx.check()
                raise JobFailed(f"the experiment did not finish within {timeout:g} s")
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=2.0)
    if proc.returncode != 0:
        raise JobFailed(f"csr experiment exited with {proc.returncode}: " + " | ".join(tail[-3:]))
    try:
        text = out.read_text()
        data = json.loads(text)
    except (OSError, ValueError) as exc:
        raise JobFailed(f"the experiment wrote no readable results: {exc}") from None
    result = {"results_file": str(out), "report_file": str(log), "report": log.read_text()[-20000:]}
    if len(text) <= 1_000_000:                  # larger results stay in their file only
        result["results"] = data
    return result


# ============================================================================ tune
#: s a cancelled tune gets after SIGINT to cancel its trials, store its study and stop its Ray
#: (2-4 s here), then after SIGTERM (which interrupts it at once)
TUNE_GRACE_S, TUNE_TERM_S = 20.0, 5.0
#: history entries kept per job: the console plots them (each trial is a few seconds at least)
TUNE_HISTORY_MAX = 2500


def tune_command(p: dict) -> list[str]:
    """``csr tune --json-progress`` for the job's parameters (a :class:`TuneJobRequest`'s)."""
    numbers = lambda values: ",".join(str(v) for v in values)  # noqa: E731
    cpus = os.cpu_count() or 1
    # by default a CPU is left to the control loop; never more workers than CPUs (they would only queue)
    workers = min(int(p.get("workers") or max(1, cpus - 1)), cpus)
    cmd = [sys.executable, "-m", "backend.cli", "tune", "--json-progress", "--name", p["name"],
           "--trials", str(int(p.get("trials", 60))), "--seeds=" + numbers(p.get("seeds", [1, 2, 3])),
           "--loads=" + numbers(float(m) for m in p.get("loads", [0.0])),
           "--held-out=" + numbers(p.get("held_out", [21, 22, 23])), "--sampler", p.get("sampler", "cmaes"),
           "--seed", str(int(p.get("seed", 0))), "--workers", str(int(workers))]
    if not p.get("ideal", True):
        cmd.append("--no-ideal")
    if not p.get("compare", True):
        cmd.append("--no-compare")
    if p.get("short"):
        cmd.append("--short")
    return cmd


def _process_group(pgid: int) -> list[int]:
    """Pids of the processes still in process group ``pgid`` (Linux /proc; [] elsewhere)."""
    out = []
    for entry in Path("/proc").iterdir() if Path("/proc").is_dir() else ():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if len(fields) > 2 and int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def _exited(proc: subprocess.Popen, timeout: float) -> bool:
    """Whether ``proc`` ends within ``timeout`` s."""
    try:
        proc.wait(timeout)
        return True
    except subprocess.TimeoutExpired:
        return False


def _stop_tune(proc: subprocess.Popen, grace: float, *, term: float = TUNE_TERM_S, linger: float = 5.0) -> None:
    """SIGINT (csr tune stops at its next check: the study stays resumable, Ray stops); after
    ``grace`` s SIGTERM (a second signal interrupts it at once), after ``term`` s more SIGKILL;
    what is left of its process group (its Ray) ``linger`` s later, SIGKILL."""
    proc.send_signal(signal.SIGINT)
    if not _exited(proc, grace):
        proc.terminate()
        if not _exited(proc, term):
            proc.kill()
            proc.wait()
    # its Ray (gcs_server, raylet) runs in its process group: nothing of it may stay behind
    deadline = time.monotonic() + linger
    while _process_group(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    if _process_group(proc.pid):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


class _TuneProgress:
    """The job's view of ``csr tune``'s JSON lines: trials finished, best so far, the history."""

    def __init__(self, ctx: JobContext):
        p = ctx.params
        self.ctx = ctx
        self.loads = [float(m) for m in p.get("loads", [0.0])]
        self.per_load = int(p.get("trials", 60))
        self.total = self.per_load * len(self.loads)
        self.compare = bool(p.get("compare", True))
        self.finished: dict[float, int] = {}
        self.best: dict[str, dict] = {}          # load (kg, as text) -> best value and trial
        self.history: list[dict] = []
        self.last: dict | None = None
        self.done: dict | None = None
        self.stage = "starting Ray"
        self.lock = threading.Lock()

    def fraction(self) -> float:
        k = sum(min(n, self.per_load) for n in self.finished.values())
        return (0.85 if self.compare else 0.98) * k / max(1, self.total)

    def live(self) -> dict:
        """What the console shows while the tune runs (the job's result until it ends)."""
        k = sum(min(n, self.per_load) for n in self.finished.values())
        return {"running": True, "trials": self.total, "trials_per_load": self.per_load, "finished": k,
                "loads_kg": self.loads, "best": self.best, "last": self.last, "history": self.history,
                "stage": self.stage}

    def trial(self, event: dict) -> None:
        load = float(event.get("load_kg") or 0.0)
        value, best = event.get("value"), event.get("best")
        entry = {"load_kg": load, "number": event.get("number"), "state": event.get("state"), "value": value,
                 "best": best}
        with self.lock:
            self.finished[load] = int(event.get("finished") or 0)
            if best is not None:
                self.best[f"{load:g}"] = {"value": best, "number": event.get("best_number")}
            self.last = {**entry, "reason": str(event.get("reason") or "")[:300]}
            self.history.append(entry)
            del self.history[:-TUNE_HISTORY_MAX]
            k = sum(min(n, self.per_load) for n in self.finished.values())
            where = f" at {load:g} kg" if len(self.loads) > 1 else ""
            text = f"trial {k} of {self.total}{where}: {entry['state']}"
            text += f"; best {best:.4g} (trial {event.get('best_number')})" if best is not None else "; none feasible yet"
            self.stage = "searching"
            self.write(text)

    def note(self, text: str) -> None:
        """A human progress line of ``csr tune`` (stderr): what it does between trials."""
        with self.lock:
            if text.startswith("held-out comparison") or text.startswith("with "):
                self.stage = "comparing"
                self.write(text, 0.85 if text.startswith("held-out") else 0.92)
            elif text.startswith("Ray ready") or text.startswith("study "):
                self.stage = "searching"
                self.write(text)
            elif text.startswith("gains written"):
                self.stage = "writing the report"
                self.write(text + "; writing the report")

    def write(self, message: str, fraction: float | None = None) -> None:
        self.ctx.runner.store.update(self.ctx.job.id, message=message[:300], result=self.live(),
                                     progress=max(self.fraction(), fraction or 0.0))


def tune(ctx: JobContext):
    """Run ``csr tune --json-progress`` in a subprocess on simulated robots (never the live one),
    with the service's data dir, so the preset lands in the console's list. A cancel sends it
    SIGINT: it stops its Ray and leaves the study resumable (the same name resumes it)."""
    rt = ctx.runtime
    p = ctx.params
    if not PRESET_NAME.match(str(p.get("name", ""))):
        raise JobFailed(f"not a tune name: {p.get('name')!r}")
    data_dir = Path(rt.settings.data_dir).resolve()
    directory = report_dir(data_dir, p["name"])
    directory.mkdir(parents=True, exist_ok=True)
    log = directory / f"job-{ctx.job.id}.log"
    state = _TuneProgress(ctx)
    state.write("starting Ray")
    env = {**os.environ, "CSR_DATA_DIR": str(data_dir)}
    tail: list[str] = []
    with open(log, "w") as log_file:
        # a session of its own: its Ray is in its process group, and a Ctrl-C at the server's
        # terminal reaches the server (which cancels the job) and not the tune directly
        proc = subprocess.Popen(tune_command(p), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
                                cwd=str(Path(__file__).resolve().parents[2]), env=env, start_new_session=True)
        _compute_priority(rt, proc.pid)       # before it starts its Ray (seconds of imports away): inherited

        def read_stdout():
            for line in proc.stdout:
                try:
                    event = json.loads(line)
                except ValueError:
                    continue
                if not isinstance(event, dict):
                    continue
                if event.get("event") == "trial":
                    state.trial(event)
                elif event.get("event") == "done":
                    state.done = event

        def read_stderr():
            for line in proc.stderr:
                log_file.write(line)
                log_file.flush()
                line = line.rstrip()
                tail.append(line)
                del tail[:-20]
                m = _PROGRESS_LINE.search(line)
                if m:
                    state.note(m.group("what").strip())

        readers = [threading.Thread(target=f, name=f"tune-{ctx.job.id}-{f.__name__}", daemon=True)
                   for f in (read_stdout, read_stderr)]
        for t in readers:
            t.start()
        try:
            while proc.poll() is None:
                if ctx.cancelled.is_set():
                    if ctx.abort_reason:         # the server shuts down: its lanes get 10 s
                        _stop_tune(proc, 5.0, term=2.0, linger=1.0)
                    else:
                        _stop_tune(proc, TUNE_GRACE_S)
                    break
                time.sleep(0.1)
        finally:
            if proc.poll() is None:
                _stop_tune(proc, 2.0, term=2.0, linger=1.0)
            for t in readers:
                t.join(timeout=5.0)
    with state.lock:
        live = state.live()
    live["running"] = False
    if ctx.cancelled.is_set() and not (proc.returncode == 0 and state.done is not None):
        resumable = proc.returncode == 130
        live.update(resumable=resumable, exit_code=proc.returncode,
                    resume=(f"the study is stored: submit a tune named {p['name']} again to resume it" if resumable
                            else f"csr tune did not stop on SIGINT (exit {proc.returncode}): its last trials may "
                                 f"be lost; the same name still resumes the stored ones"))
        ctx.runner.store.update(ctx.job.id, result=live)
        ctx.check()
    if proc.returncode != 0 or state.done is None:
        live["exit_code"] = proc.returncode
        ctx.runner.store.update(ctx.job.id, result=live)
        errors = [line.split("error:", 1)[1].strip() for line in tail if line.startswith("csr tune: error:")]
        if errors:
            raise JobFailed(errors[-1])
        if proc.returncode == 130:
            raise JobFailed(f"csr tune was interrupted; the same name resumes it (log: {log})")
        raise JobFailed(f"csr tune exited with {proc.returncode}: " + " | ".join(tail[-3:]))
    done = state.done
    loads = live["loads_kg"]
    url = f"/api/jobs/{ctx.job.id}/report.png"
    result = {**live, "preset": done.get("preset", p["name"]), "preset_file": done.get("preset_file"),
              "report_dir": done.get("report_dir"), "table": done.get("table") or "",
              "comparison": done.get("comparison") or {}, "report_png": url, "log_file": str(log),
              "report_pngs": ({f"{m:g}": f"{url}?load_kg={m:g}" for m in loads} if len(loads) > 1 else {"": url}),
              "stage": "done", "use": f"the Control panel's gain presets list {p['name']}; or "
                                      f"csr experiment all --gains {p['name']}"}
    return jsonable(result)


def tune_report_png(data_dir: Path, name: str, loads: list[float], load_kg: float | None) -> Path | None:
    """The report plot of tune ``name`` (of ``load_kg``'s study when it had several loads), or None."""
    if not PRESET_NAME.match(name or ""):
        return None                                 # never a path: no separators, no '..'
    directory = report_dir(data_dir, name).resolve()
    path = (directory / report_png_name(max(loads) if load_kg is None and loads else load_kg, loads)).resolve()
    return path if path.parent == directory and path.is_file() else None


# kind -> (lane or lane(params), handler)
HANDLERS = {
    "move_to": ("robot", move_to),
    "tip_path": (tip_path_lane, tip_path),
    "experiment": ("compute", experiment),
    "retract": ("robot", retract),
    "calibrate": ("robot", calibrate),
    "tune": ("compute", tune),
}
