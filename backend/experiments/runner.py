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
from backend.experiments.protocols import MODES, SteadyCase, steady_cases
from model.control import ControlMode
from model.params import RobotParams


@dataclass(frozen=True)
class ExperimentSettings:
    preset: str = "prototype"
    seed: int = 0
    rate_hz: float = 500.0
    gains: str = "tuned"
    start_settle: float = 0.5      # s at the straight pose before moving
    settle: float = 2.5            # s after the move ends
    average: float = 0.5           # s of sensor samples averaged at the end
    max_joint_rate: float = 0.35   # rad/s


@dataclass
class CaseResult:
    reference_deg: np.ndarray
    feedback_deg: dict[str, np.ndarray] = field(default_factory=dict)
    truth_deg: dict[str, np.ndarray] = field(default_factory=dict)
    paper_feedback_deg: dict[str, np.ndarray] = field(default_factory=dict)


def make_loop(mode: str, settings: ExperimentSettings, params: RobotParams | None = None):
    """A fresh simulated robot of the preset, connected, and a lockstep loop around it."""
    from drivers.sim.driver import SimDriver

    params = params or RobotParams()
    driver = SimDriver.from_preset(settings.preset, seed=settings.seed)
    driver.connect(owner="experiment")
    config = LoopConfig(rate_hz=settings.rate_hz, mode=ControlMode(mode), gains=settings.gains,
                        max_joint_rate=settings.max_joint_rate)
    loop = ControlLoop(driver, params, config)
    loop.activate()
    return driver, loop


def run_steady_case(case: SteadyCase, mode: str, settings: ExperimentSettings) -> tuple[np.ndarray, np.ndarray]:
    """Mean sensor angles and mean true angles (6, 2) deg at steady state for one case and mode."""
    driver, loop = make_loop(mode, settings)
    try:
        loop.run_for(settings.start_settle)
        loop.set_joint_target(np.radians(case.reference_deg))
        loop.run_for(loop.period)                       # the move starts at the next tick
        loop.run_until(lambda s: s.reference_done, timeout=30.0)
        loop.run_for(settings.settle - settings.average)
        sensed, truth = [], []

        def collect(snap):
            sensed.append(snap.measured_angles)
            truth.append(driver.truth().angles)

        loop.run_for(settings.average, on_tick=collect)
        return np.degrees(np.mean(sensed, axis=0)), np.degrees(np.mean(truth, axis=0))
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
            res.feedback_deg[mode], res.truth_deg[mode] = run_steady_case(case, mode, settings)
        results.append(res)
    return results


@dataclass
class ContinuousResult:
    times: np.ndarray                    # (N,) s
    desired_deg: np.ndarray              # (N, 6, 2)
    measured_deg: dict[str, np.ndarray]  # mode -> (N, 6, 2)
    ise: dict[str, np.ndarray]           # mode -> (6, 2) deg^2 s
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


def run_continuous(modes: tuple[str, ...], settings: ExperimentSettings,
                   progress: Callable[[str], None] | None = None) -> ContinuousResult:
    params = RobotParams()
    times, angles, table = continuous_trajectory(params)
    measured: dict[str, np.ndarray] = {}
    ise: dict[str, np.ndarray] = {}
    desired_rec = None
    t_rec = None
    for mode in modes:
        if progress:
            progress(f"continuous {mode}-loop ({times[-1]:.1f} s of motion)")
        driver, loop = make_loop(mode, settings, params)
        try:
            loop.run_for(settings.start_settle)
            loop.set_joint_target(angles[0], table=float(table[0]))
            loop.run_for(loop.period)
            loop.run_until(lambda s: s.reference_done, timeout=30.0)
            loop.run_for(0.5)
            loop.run_trajectory(times, angles, table)
            rec_t, rec_d, rec_m = [], [], []

            def collect(snap):
                rec_t.append(snap.time)
                rec_d.append(snap.desired_angles)
                rec_m.append(snap.measured_angles)

            loop.run_for(loop.period, on_tick=None)
            loop.run_for(float(times[-1]) + 1.0, on_tick=collect)
        finally:
            loop.stop()
            driver.close()
        t = np.asarray(rec_t) - rec_t[0]
        d = np.degrees(np.asarray(rec_d))
        m = np.degrees(np.asarray(rec_m))
        measured[mode] = m
        ise[mode] = integral_square_error(t, d, m)
        desired_rec, t_rec = d, t
    return ContinuousResult(t_rec, desired_rec, measured, ise)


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
