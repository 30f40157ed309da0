"""Calibrating the simulated robot: hold excitation poses in dual loop, average the readings,
identify the as-built robot (:mod:`model.calibration`), and compare the open loop with the
nominal and the calibrated model.

Everything runs in lockstep on a fresh simulated robot of the preset and seed
(:func:`backend.experiments.runner.make_loop`); the controller never reads the simulator's
truth, which only the comparison's error figures use. SI units inside; degrees in the report.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from backend.experiments import runner
from backend.experiments.protocols import STEADY_PROTOCOLS, steady_cases
from model.calibration import Calibration, CalibrationData
from model.params import RobotParams

#: s held at each pose before averaging, and s of samples averaged
SETTLE_S = 1.5
AVERAGE_S = 0.5


def excitation_poses(params: RobotParams, count: int = 60, amplitude: float = 0.3, seed: int = 0) -> np.ndarray:
    """``count`` poses (count, 6, 2) rad for the calibration: every angle uniform within
    +-``amplitude`` rad (and within the joint limits), seeded; the straight arm first."""
    if not 8 <= count <= 1000:
        raise ValueError(f"count must be 8 to 1000 poses; got {count}")
    lim = params.joint_limit_array()
    reach = np.minimum(np.minimum(-lim[..., 0], lim[..., 1]), amplitude)
    rng = np.random.default_rng(seed)
    poses = rng.uniform(-1.0, 1.0, (count, 6, 2)) * reach
    poses[0] = 0.0
    return poses


def collect(settings: runner.ExperimentSettings, poses: np.ndarray,
            progress: Callable[[str], None] | None = None) -> CalibrationData:
    """Hold each pose in dual loop on a fresh simulated robot, settle, and average what the
    controller sees: the sensed angles, the transducers and the motor encoders (the nominal
    model in the loop, so the readings are raw)."""
    driver, loop = runner.make_loop("dual", settings, RobotParams())
    angles, forces, motors = [], [], []
    try:
        runner.home(loop, settings)
        for k, pose in enumerate(poses):
            if progress and k % 10 == 0:
                progress(f"calibration pose {k + 1}/{len(poses)}")
            runner.move_and_wait(loop, pose)
            runner.check_running(loop.run_for(SETTLE_S))
            a, f, m = [], [], []

            def take(snap):
                a.append(snap.measured_angles)
                f.append(snap.measured_tensions)
                m.append(snap.motor_positions)

            runner.check_running(loop.run_for(AVERAGE_S, on_tick=take))
            angles.append(np.mean(a, axis=0))
            forces.append(np.mean(f, axis=0))
            motors.append(np.mean(m, axis=0))
    finally:
        loop.stop()
        driver.close()
    return CalibrationData(np.array(angles), np.array(forces), np.array(motors))


@dataclass(frozen=True)
class OpenLoopComparison:
    """The open loop's largest true error (deg) per Tables 2-5 case, nominal against calibrated."""

    cases: list[str]
    nominal_deg: np.ndarray
    calibrated_deg: np.ndarray


def compare_open_loop(settings: runner.ExperimentSettings, calibrated: RobotParams,
                      progress: Callable[[str], None] | None = None) -> OpenLoopComparison:
    names, before, after = [], [], []
    for protocol in STEADY_PROTOCOLS:
        for case in steady_cases(protocol):
            if progress:
                progress(f"open loop, {protocol} case {case.index + 1}")
            names.append(f"{protocol} {case.index + 1}")
            for params, out in ((RobotParams(), before), (calibrated, after)):
                res = runner.run_steady_case(case, "open", settings, params)
                out.append(float(np.abs(res.truth_deg - case.reference_deg).max()))
    return OpenLoopComparison(names, np.array(before), np.array(after))


def report(result: Calibration) -> str:
    """The calibration in words: the fit, then every estimate with its uncertainty (mm, deg, %
    at this edge), then what was not identified and why."""
    lines = [f"calibration from {result.samples} poses: residual RMS {result.residual_rms_nominal * 1e6:.1f} um "
             f"with the nominal model, {result.residual_rms * 1e6:.2f} um calibrated; data Jacobian rank "
             f"{result.rank}, condition {result.condition:.0f}"]
    for e in result.estimates:
        if e.not_identified is not None:
            continue
        scale, unit = {"m": (1e3, "mm"), "rad": (np.degrees(1.0), "deg"), "N": (1.0, "N"), "": (100.0, "%")}[e.unit]
        dev = (e.value - e.nominal) * scale
        lines.append(f"  {e.name:34s} {dev:+10.4f} {unit} from nominal  +- {e.std * scale:.4f}")
    missing = result.not_identified
    if missing:
        lines.append(f"not identified ({len(missing)}), left at nominal:")
        reasons: dict[str, list[str]] = {}
        for e in missing:
            reasons.setdefault(e.not_identified, []).append(e.name)
        for why, names in reasons.items():
            shown = ", ".join(names) if len(names) <= 8 else f"{len(names)} parameters ({', '.join(names[:3])}, ...)"
            lines.append(f"  {shown}: {why}")
    lines += [f"note: {n}" for n in result.notes]
    return "\n".join(lines)
