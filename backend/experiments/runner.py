"""Run the section 6 experiments on the simulated robot, faster than real time.

Every (case, mode) runs on a fresh plant built from the same preset and seed, so the modes
meet the same as-built robot. The controller uses the nominal model (``RobotParams()``);
the plant is the as-built one of the preset, which is what makes the modes differ.

Steady-state cases (Tables 2-5): start straight and settled, move to the reference by a
synchronised smooth move, settle, and report the mean of the *sensor* angles over the last
``average`` seconds (the paper reports its sensors' feedback angles). The continuous
protocol follows the tip-following trajectory and scores it by the ISE (eqs 35-36) of every
joint angle, in deg^2 s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from backend.control.loop import ControlLoop, LoopConfig
from backend.control.supervisor import SupervisorLimits
from backend.experiments.protocols import MODES, SteadyCase, steady_cases
from model.control import ControlMode
from model.gain_files import GainPreset, resolve_gains
from model.gains import ControlGains
from model.params import RobotParams


@dataclass(frozen=True)
class ExperimentSettings:
    preset: str = "prototype"
    seed: int = 0
    rate_hz: float = 500.0
    #: a preset name (built-in), a gain file's path, or the gains themselves (a schedule is
    #: read at the controller's declared payload)
    gains: "str | ControlGains | GainPreset" = "tuned"
    start_settle: float = 1.5      # s of start-up tensioning and settling before moving
    settle: float = 2.5            # s after the move ends
    average: float = 0.5           # s of sensor samples averaged at the end
    max_joint_rate: float = 0.35   # rad/s
    # The slack trip is off: on the simulated robot a slack cable harms nothing, and the open
    # and single loops' slack cables are one of the findings. Overload and the rest stay armed.
    slack_trip: bool = False
    #: the controller's robot model (a calibrated one); None: the nominal model
    robot: RobotParams | None = None
    #: sections of the simulator's preset to override, e.g. ``{"load": {"tip_mass": 0.1}}``
    sim_updates: dict | None = None


@dataclass
class CaseResult:
    reference_deg: np.ndarray
    feedback_deg: dict[str, np.ndarray] = field(default_factory=dict)
    truth_deg: dict[str, np.ndarray] = field(default_factory=dict)
    paper_feedback_deg: dict[str, np.ndarray] = field(default_factory=dict)
    aborted: dict[str, str] = field(default_factory=dict)      # mode -> why the robot stopped
    min_tension: dict[str, np.ndarray] = field(default_factory=dict)   # mode -> (18,) N


def make_loop(mode: str, settings: ExperimentSettings, params: RobotParams | None = None):
    """A fresh simulated robot of the preset, connected, and a lockstep loop around it."""
    from drivers.sim.driver import SimDriver

    params = params or settings.robot or RobotParams()
    driver = SimDriver.from_preset(settings.preset, seed=settings.seed, **(settings.sim_updates or {}))
    driver.connect(owner="experiment")
    config = LoopConfig(rate_hz=settings.rate_hz, mode=ControlMode(mode),
                        max_joint_rate=settings.max_joint_rate,
                        supervisor=SupervisorLimits(slack_trip=settings.slack_trip))
    loop = ControlLoop(driver, params, config)
    loop.controller.set_gains(gains_for(settings.gains, params))
    loop.activate()
    return driver, loop


def gains_for(spec: "str | ControlGains | GainPreset", params: RobotParams) -> ControlGains:
    """The gains ``spec`` names for a controller with the robot model ``params``: a schedule is
    read at its declared payload (0 kg without one)."""
    if isinstance(spec, ControlGains):
        return spec
    preset = spec if isinstance(spec, GainPreset) else resolve_gains(spec)
    return preset.for_payload(params.payload.mass if params.payload is not None else 0.0)


class ExperimentAborted(RuntimeError):
    """The robot stopped (a supervisor trip) before the experiment ended."""


def move_and_wait(loop, angles, table: float | None = None, timeout: float = 30.0, on_tick=None) -> None:
    """Synchronised move to ``angles`` (6, 2) rad in lockstep; raise if the robot stops."""
    loop.set_joint_target(angles, table=table)
    loop.run_for(loop.period, on_tick=on_tick)          # the move starts at the next tick
    snap = loop.run_until(lambda s: s.reference_done or s.state.value != "running", timeout=timeout,
                          on_tick=on_tick)
    check_running(snap)


def check_running(snap) -> None:
    if snap.state.value != "running":
        reasons = "; ".join(t.message for t in snap.trips) or snap.state.value
        raise ExperimentAborted(f"the robot stopped at t = {snap.time:.2f} s: {reasons}")


def home(loop, settings: ExperimentSettings) -> None:
    """Tension up, straighten the arm, settle: every experiment starts here."""
    check_running(loop.run_for(settings.start_settle))
    move_and_wait(loop, np.zeros((6, 2)))
    check_running(loop.run_for(0.5))


@dataclass(frozen=True)
class SteadyOutcome:
    feedback_deg: np.ndarray      # (6, 2) mean sensor angles at steady state
    truth_deg: np.ndarray         # (6, 2) mean true angles
    min_tension: np.ndarray       # (18,) N, smallest true tension during the move and settle


def run_steady_case(case: SteadyCase, mode: str, settings: ExperimentSettings,
                    params: RobotParams | None = None) -> SteadyOutcome:
    """Steady-state angles of one case in one mode, and the smallest tension of each cable; the
    controller's robot model ``params`` (nominal by default; a calibrated one).

    Raises :class:`ExperimentAborted` when the supervisor stops the robot.
    """
    driver, loop = make_loop(mode, settings, params)
    low = np.full(18, np.inf)

    def track(_snap):
        np.minimum(low, driver.truth().tensions, out=low)

    try:
        home(loop, settings)
        move_and_wait(loop, np.radians(case.reference_deg), on_tick=track)
        check_running(loop.run_for(settings.settle - settings.average, on_tick=track))
        sensed, truth = [], []

        def collect(snap):
            sensed.append(snap.measured_angles)
            truth.append(driver.truth().angles)
            track(snap)

        check_running(loop.run_for(settings.average, on_tick=collect))
        return SteadyOutcome(np.degrees(np.mean(sensed, axis=0)), np.degrees(np.mean(truth, axis=0)), low.copy())
    finally:
        loop.stop()
        driver.close()


def run_steady_protocol(protocol: str, modes: tuple[str, ...], settings: ExperimentSettings,
                        progress: Callable[[str], None] | None = None) -> list[CaseResult]:
    results = []
    cases = steady_cases(protocol)
    for case in cases:
        res = CaseResult(case.reference_deg, paper_feedback_deg=case.paper_feedback_deg)
        for mode in modes:
            if progress:
                progress(f"{protocol} case {case.index + 1}/{len(cases)} {mode}-loop")
            try:
                outcome = run_steady_case(case, mode, settings)
                res.feedback_deg[mode], res.truth_deg[mode] = outcome.feedback_deg, outcome.truth_deg
                res.min_tension[mode] = outcome.min_tension
            except ExperimentAborted as exc:
                res.feedback_deg[mode] = res.truth_deg[mode] = np.full((6, 2), np.nan)
                res.aborted[mode] = str(exc)
                if progress:
                    progress(f"  {mode}-loop aborted: {exc}")
        results.append(res)
    return results


@dataclass
class ContinuousResult:
    times: np.ndarray                    # (N,) s
    desired_deg: np.ndarray              # (N, 6, 2)
    measured_deg: dict[str, np.ndarray]  # mode -> (N, 6, 2), the angle sensors
    ise: dict[str, np.ndarray]           # mode -> (6, 2) deg^2 s, of the sensed angles
    true_deg: dict[str, np.ndarray] = field(default_factory=dict)        # mode -> (N, 6, 2), the plant's
    ise_true: dict[str, np.ndarray] = field(default_factory=dict)        # mode -> (6, 2) deg^2 s, of the true angles
    tension_spread: dict[str, np.ndarray] = field(default_factory=dict)   # mode -> (N, 6) N


def continuous_trajectory(params: RobotParams):
    """The tip-following motion of Figures 11-13: (times, angles, table) from the planner."""
    from model.planning import paper_continuous_path, plan_tip_path

    waypoints, start_angles, start_table = _continuous_setup(params, paper_continuous_path)
    plan = plan_tip_path(waypoints, start_angles, start_table, params)
    return plan.times, plan.angles, plan.table


def _continuous_setup(params, paper_continuous_path):
    out = paper_continuous_path(params)
    if isinstance(out, tuple) and len(out) == 3:
        return out
    return np.asarray(out), np.zeros((6, 2)), 0.0


@dataclass(frozen=True)
class Followed:
    """A trajectory as followed: ``times`` (N,) s from its start; ``desired``, ``measured`` (the
    sensors) and ``true`` (the plant) angles (N, 6, 2) rad; the ``last`` snapshot."""

    times: np.ndarray
    desired: np.ndarray
    measured: np.ndarray
    true: np.ndarray
    last: object


def follow_trajectory(loop, driver, times, angles, table, *, on_truth=None) -> Followed:
    """Move to the trajectory's start, rest 0.5 s, follow it and 1 s beyond, recording every tick
    in lockstep; ``on_truth(driver.truth())`` every tick of it. Raises :class:`ExperimentAborted`
    if the robot stops before the trajectory starts (not after: the caller judges the last
    snapshot)."""
    on_tick = None if on_truth is None else (lambda _snap: on_truth(driver.truth()))
    move_and_wait(loop, angles[0], table=float(table[0]), on_tick=on_tick)
    check_running(loop.run_for(0.5, on_tick=on_tick))
    loop.run_trajectory(times, angles, table)
    rec_t, rec_d, rec_m, rec_q = [], [], [], []

    def collect(snap):
        truth = driver.truth()
        rec_t.append(snap.time)
        rec_d.append(snap.desired_angles)
        rec_m.append(snap.measured_angles)
        rec_q.append(truth.angles)
        if on_truth is not None:
            on_truth(truth)

    loop.run_for(loop.period)
    last = loop.run_for(float(times[-1]) + 1.0, on_tick=collect)
    return Followed(np.asarray(rec_t) - rec_t[0], np.asarray(rec_d), np.asarray(rec_m), np.asarray(rec_q), last)


def settling_time(times: np.ndarray, errors: np.ndarray, band: float, average: float = 0.5) -> tuple[float, np.ndarray]:
    """(settling time s, final errors) of ``errors`` (N, ...) deg sampled at ``times`` (N,) s
    from the end of a move: the final errors are the mean over the last ``average`` s, and the
    robot has settled once every error stays within ``band`` deg of them."""
    t = np.asarray(times) - times[0]
    e = np.asarray(errors).reshape(len(t), -1)
    end = e[t >= t[-1] - average].mean(axis=0)
    outside = np.flatnonzero(np.abs(e - end).max(axis=1) > band)
    if not len(outside):
        return 0.0, end
    return float(t[min(outside[-1] + 1, len(t) - 1)]), end


def run_continuous(modes: tuple[str, ...], settings: ExperimentSettings,
                   progress: Callable[[str], None] | None = None) -> ContinuousResult:
    params = settings.robot or RobotParams()
    times, angles, table = continuous_trajectory(params)
    measured: dict[str, np.ndarray] = {}
    ise: dict[str, np.ndarray] = {}
    true: dict[str, np.ndarray] = {}
    ise_true: dict[str, np.ndarray] = {}
    desired_rec = None
    t_rec = None
    for mode in modes:
        if progress:
            progress(f"continuous {mode}-loop ({times[-1]:.1f} s of motion)")
        driver, loop = make_loop(mode, settings, params)
        try:
            home(loop, settings)
            run = follow_trajectory(loop, driver, times, angles, table)
        finally:
            loop.stop()
            driver.close()
        t, d, m, q = run.times, np.degrees(run.desired), np.degrees(run.measured), np.degrees(run.true)
        measured[mode], true[mode] = m, q
        ise[mode], ise_true[mode] = integral_square_error(t, d, m), integral_square_error(t, d, q)
        desired_rec, t_rec = d, t
    return ContinuousResult(t_rec, desired_rec, measured, ise, true_deg=true, ise_true=ise_true)


def integral_square_error(times: np.ndarray, desired: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """ISE of eqs 35-36: integral of the squared angle error over time, per angle (6, 2)."""
    err2 = (np.asarray(measured) - np.asarray(desired)) ** 2
    return np.trapezoid(err2, np.asarray(times), axis=0)


def modes_for(arg: str) -> tuple[str, ...]:
    if arg == "all":
        return MODES
    if arg not in MODES:
        raise ValueError(f"unknown mode {arg!r}; use open, single, dual or all")
    return (arg,)
