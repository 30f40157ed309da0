"""Calibration data and their identification: excitation poses held at rest in dual loop, the
readings averaged, the as-built robot identified (:mod:`model.calibration`), and the open loop
compared with the nominal and the calibrated model.

The data come from one of three places, all through :func:`holds`:

- a fresh simulated robot of a preset and seed, in lockstep (:func:`collect`; ``csr calibrate``);
- the live robot, by the calibration job (:func:`backend.jobs.kinds.calibrate`);
- earlier recordings (:func:`read_recordings`; ``csr calibrate --from-recording``): every
  stretch of a recording where the robot held a pose in dual loop long enough is a pose.

The controller never reads the simulator's truth, which only the comparison's error figures use.
The readings identified are the raw ones: a loop that ran a calibrated model corrected its
sensors' readings, and :func:`holds` turns them back with that model's sensor calibration. SI
units inside; degrees in the report.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from backend.experiments import runner
from backend.experiments.protocols import STEADY_PROTOCOLS, steady_cases
from model.calibration import Calibration, CalibrationData
from model.dynamics import inverse_dynamics
from model.kinematics import CABLE_IN_JOINT
from model.params import N_CABLES, N_JOINTS, N_LINKS, RobotParams, SensorCalibration

#: the excitation the identification is measured with (README): per-hole needs many poses, and
#: poses out toward the cases the robot is used at (else the model extrapolates), but not so far
#: that a cable goes slack: on the simulated prototype in dual loop one did within 20 poses at
#: +-25 deg and +-30 deg, even moving slowly (the slack check trips, as on the live robot)
DEFAULT_POSES = 150
DEFAULT_AMPLITUDE_DEG = 15.0
#: s held at each pose before averaging, and s of samples averaged
SETTLE_S = 1.5
AVERAGE_S = 0.5
#: rad/s, the joints' top rate between two excitation poses: at the operators' 0.35 rad/s a cable
#: of the simulated prototype fell to 0.5 N on the way between +-25 deg poses (and tripped the
#: slack check), at 0.1 rad/s it stayed above 2 N
MOVE_RATE = 0.1
#: the largest static tension of an excitation pose, as a share of T_max
TENSION_MARGIN = 0.6
#: s a hold may fall short of settle + average and still count (a few samples of any recording rate)
HOLD_SLACK_S = 0.05


def excitation_poses(params: RobotParams, count: int = 60, amplitude: float = 0.3, seed: int = 0) -> np.ndarray:
    """``count`` poses (count, 6, 2) rad for the calibration: every angle uniform within
    +-``amplitude`` rad (and within the joint limits), seeded, the straight arm first; a pose
    whose static tensions the inverse dynamics cannot keep at or above the pretension and within
    :data:`TENSION_MARGIN` of T_max is drawn again (the loop's corrections and the moves need
    the rest)."""
    if not 8 <= count <= 1000:
        raise ValueError(f"count must be 8 to 1000 poses; got {count}")
    lim = params.joint_limit_array()
    reach = np.minimum(np.minimum(-lim[..., 0], lim[..., 1]), amplitude)
    rng = np.random.default_rng(seed)
    poses = [np.zeros((N_JOINTS, 2))]
    still = np.zeros((N_JOINTS, 2))
    for _ in range(100 * count):
        if len(poses) == count:
            break
        pose = rng.uniform(-1.0, 1.0, (N_JOINTS, 2)) * reach
        statics = inverse_dynamics(pose, still, still, params)
        if not statics.problems and statics.tensions.max() <= TENSION_MARGIN * params.max_tension:
            poses.append(pose)
    else:
        raise ValueError(f"only {len(poses)} of {count} poses within +-{np.degrees(amplitude):.1f} deg keep the "
                         f"tensions within {TENSION_MARGIN:.0%} of T_max: lower the amplitude")
    return _nearest_first(np.array(poses))


def _nearest_first(poses: np.ndarray) -> np.ndarray:
    """The poses reordered so that each is the nearest (by the largest joint angle change) of those left
    to the one before, from the first: short moves, which keep the cables taut on the way."""
    left = list(range(1, len(poses)))
    order = [0]
    while left:
        here = poses[order[-1]]
        k = min(left, key=lambda i: float(np.abs(poses[i] - here).max()))
        order.append(k)
        left.remove(k)
    return poses[order]


@dataclass(frozen=True)
class Reading:
    """One sample of what the controller saw: ``time`` s; ``steady``: running in dual loop,
    tensioned, the reference ``reference_id`` at rest at ``desired`` (6, 2) rad; the sensed
    ``angles`` (6, 2) rad, the transducers' ``forces`` (18,) N and the ``motors`` (18,) m, as the
    loop saw them (corrected by its model's sensor calibration, if any)."""

    time: float
    reference_id: int
    steady: bool
    desired: np.ndarray
    angles: np.ndarray
    forces: np.ndarray
    motors: np.ndarray

    @classmethod
    def of(cls, snap) -> "Reading":
        """From a loop snapshot (:class:`backend.control.snapshot.LoopSnapshot`)."""
        return cls(float(snap.time), int(snap.reference_id),
                   snap.state.value == "running" and snap.mode == "dual" and bool(snap.reference_done)
                   and not snap.tensioning, np.asarray(snap.desired_angles, dtype=float),
                   np.asarray(snap.measured_angles, dtype=float), np.asarray(snap.measured_tensions, dtype=float),
                   np.asarray(snap.motor_positions, dtype=float))

    @classmethod
    def of_message(cls, msg: dict) -> "Reading":
        """From a recorded snapshot message (:class:`backend.wire.Snapshot` as JSON)."""
        return cls(float(msg["time"]), int(msg.get("reference_id", 0)),
                   msg["state"] == "running" and msg["mode"] == "dual" and bool(msg["reference_done"])
                   and not msg.get("tensioning", False), np.asarray(msg["desired_angles"], dtype=float),
                   np.asarray(msg["measured_angles"], dtype=float), np.asarray(msg["measured_tensions"], dtype=float),
                   np.asarray(msg["motor_positions"], dtype=float))


def holds(readings: Iterable[Reading], sensors: SensorCalibration | None = None, *, settle_s: float = SETTLE_S,
          average_s: float = AVERAGE_S) -> CalibrationData:
    """The poses held in ``readings`` (in time order), one per stretch of steady readings at one
    reference and one desired pose that lasts ``settle_s + average_s``: its last ``average_s``
    averaged. ``sensors``: the sensor calibration the loop corrected its readings by, undone
    here (the identification starts from the raw readings). ValueError when fewer than 8."""
    angles, forces, motors = _held(readings, sensors, settle_s, average_s)
    if len(motors) < MIN_POSES:
        raise ValueError(f"{len(motors)} poses held in dual loop for {settle_s + average_s:g} s found; at least "
                         f"{MIN_POSES} are needed")
    return CalibrationData(angles, forces, motors)


#: the fewest poses a calibration takes
MIN_POSES = 8


def _held(readings, sensors, settle_s: float, average_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`holds`' poses as arrays (n, 6, 2) rad, (n, 18) N and (n, 18) m, any n."""
    angles, forces, motors = [], [], []
    run: list[Reading] = []

    def close() -> None:
        if run and run[-1].time - run[0].time >= settle_s + average_s - HOLD_SLACK_S:
            last = [r for r in run if r.time >= run[-1].time - average_s]
            a = np.mean([r.angles for r in last], axis=0)
            f = np.mean([r.forces for r in last], axis=0)
            if sensors is not None:
                a, f = sensors.sensed_angles(a), sensors.sensed_forces(f)
            angles.append(a)
            forces.append(f)
            motors.append(np.mean([r.motors for r in last], axis=0))
        run.clear()

    for r in readings:
        if not r.steady:
            close()
            continue
        if run and (r.reference_id != run[0].reference_id or np.abs(r.desired - run[0].desired).max() > 1e-9
                    or r.time < run[-1].time):
            close()
        run.append(r)
    close()
    return (np.reshape(angles, (-1, N_JOINTS, 2)), np.reshape(forces, (-1, N_CABLES)),
            np.reshape(motors, (-1, N_CABLES)))


def read_recordings(paths: Iterable[str | Path], *, settle_s: float = SETTLE_S,
                    average_s: float = AVERAGE_S) -> CalibrationData:
    """The poses held in MCAP recordings (:func:`holds` on each file's snapshots), together.
    A truncated recording is read up to its last complete chunk. ValueError, naming the file,
    for a file that is not a readable recording of this console, and when fewer than 8 poses
    are found."""
    from mcap.reader import make_reader

    from backend.recording.channels import SNAPSHOT_TOPIC
    from backend.recording.recorder import ROBOT_MODEL_METADATA

    parts = []
    for path in paths:
        path = Path(path)
        try:
            with open(path, "rb") as f:
                reader = make_reader(f)
                sensors = None
                for meta in reader.iter_metadata():
                    if meta.name == ROBOT_MODEL_METADATA and "params" in meta.metadata:
                        sensors = RobotParams.model_validate_json(meta.metadata["params"]).sensor_calibration
            with open(path, "rb") as f:
                messages = (json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[SNAPSHOT_TOPIC]))
                parts.append(_held((Reading.of_message(m) for m in messages), sensors, settle_s, average_s))
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: not a readable recording of this console ({exc})") from None
    if not parts:
        raise ValueError("no recordings given")
    n = sum(len(m) for _, _, m in parts)
    if n < MIN_POSES:
        raise ValueError(f"{n} poses held in dual loop for {settle_s + average_s:g} s found in the recording"
                         f"{'s' if len(parts) > 1 else ''}; at least {MIN_POSES} are needed (a hold counts from "
                         f"the end of a move, at rest, tensioned)")
    return CalibrationData(*(np.concatenate([p[k] for p in parts]) for k in range(3)))


def collect(settings: runner.ExperimentSettings, poses: np.ndarray,
            progress: Callable[[str], None] | None = None, *, settle_s: float = SETTLE_S,
            average_s: float = AVERAGE_S) -> CalibrationData:
    """Hold each pose in dual loop on a fresh simulated robot, settle ``settle_s``, and average
    over ``average_s`` what the controller sees: the sensed angles, the transducers and the motor
    encoders (the nominal model in the loop, so the readings are raw). The supervisor trips on a
    slack cable, as on the live robot (the experiments' studies turn that off), and the moves
    go at :data:`MOVE_RATE`."""
    driver, loop = runner.make_loop("dual", replace(settings, slack_trip=True, max_joint_rate=MOVE_RATE), RobotParams())
    readings: list[Reading] = []
    try:
        runner.home(loop, settings)
        for k, pose in enumerate(poses):
            if progress and k % 10 == 0:
                progress(f"calibration pose {k + 1}/{len(poses)}")
            runner.move_and_wait(loop, pose)
            # each pose is its own reference: holds() tells them apart by its id
            runner.check_running(loop.run_for(settle_s + average_s, on_tick=lambda s: readings.append(Reading.of(s))))
    finally:
        loop.stop()
        driver.close()
    return holds(readings, settle_s=settle_s, average_s=average_s)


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


@dataclass(frozen=True)
class DualLoopComparison:
    """The dual loop with the nominal and the calibrated model, per Table 5 case: ``settle_s``
    (model -> (3,) s after the move ends until the true angles stay within
    :data:`SETTLE_BAND_DEG` of where they end), ``final_deg`` (model -> (3,) largest true error
    at the end, deg) and ``ise_true`` (model -> the continuous motion's ISE of the true angles,
    summed over the 12 angles, deg^2 s)."""

    cases: list[str]
    settle_s: dict[str, np.ndarray]
    final_deg: dict[str, np.ndarray]
    ise_true: dict[str, float]


#: deg: a case has settled once every true angle stays this close to its final value
SETTLE_BAND_DEG = 0.02
#: s watched after a move ends (the final value: the mean of its last 0.5 s)
SETTLE_WINDOW_S = 5.0


def compare_dual_loop(settings: runner.ExperimentSettings, calibrated: RobotParams,
                      progress: Callable[[str], None] | None = None) -> DualLoopComparison:
    """Table 5's cases and the continuous motion in dual loop, nominal against calibrated model."""
    cases = steady_cases("composite")
    settle: dict[str, list] = {"nominal": [], "calibrated": []}
    final: dict[str, list] = {"nominal": [], "calibrated": []}
    ise: dict[str, float] = {}
    for name, params in (("nominal", RobotParams()), ("calibrated", calibrated)):
        for case in cases:
            if progress:
                progress(f"dual loop, {name} model, composite case {case.index + 1}")
            driver, loop = runner.make_loop("dual", settings, params)
            times, errors = [], []
            try:
                runner.home(loop, settings)
                runner.move_and_wait(loop, np.radians(case.reference_deg))

                def watch(snap):
                    times.append(snap.time)
                    errors.append(np.degrees(driver.truth().angles) - case.reference_deg)

                runner.check_running(loop.run_for(SETTLE_WINDOW_S, on_tick=watch))
            finally:
                loop.stop()
                driver.close()
            settled, end = runner.settling_time(np.asarray(times), np.asarray(errors), SETTLE_BAND_DEG)
            settle[name].append(settled)
            final[name].append(float(np.abs(end).max()))
        if progress:
            progress(f"dual loop, {name} model, continuous motion")
        out = runner.run_continuous(("dual",), replace(settings, robot=params))
        ise[name] = float(np.sum(out.ise_true["dual"]))
    return DualLoopComparison([f"composite {c.index + 1}" for c in cases],
                              {k: np.array(v) for k, v in settle.items()},
                              {k: np.array(v) for k, v in final.items()}, ise)


#: the groups :func:`against_truth` compares: those the simulator draws as the controller's model
#: parametrises them
TRUTH_GROUPS = ("disc_radii", "disc_clockings", "axial_stiffness", "zero_offsets", "angle_offsets", "angle_scales",
                "hole_plays", "hole_radii", "hole_angles")


def hidden_values(preset: str, seed: int) -> dict[str, np.ndarray]:
    """The simulated robot's hidden as-built values in the controller's parametrisation
    (:data:`model.calibration.GROUPS`, SI): what a calibration should find. The EA is the
    effective one, EA (1 + transducer gain error), as only T / EA enters the data."""
    from drivers.sim.asbuilt import build_asbuilt
    from drivers.sim.config import load_config
    from drivers.sim.sensors import SensorModel

    config = load_config(preset, seed=seed)
    built = build_asbuilt(config)
    sensors = SensorModel(config.sensors, config.physics.timestep, seed)
    circle, clock, dpsi, dr = built.disc_circle, built.disc_clocking, built.hole_angle_errors, built.hole_radius_errors
    d_side, p_side = N_LINKS + np.arange(N_JOINTS), 1 + np.arange(N_JOINTS)     # joint i's two discs
    r = config.robot.hole_circle_radius
    play = built.radial_play_d + built.radial_play_p
    return {"disc_radii": r + np.stack([circle[d_side], circle[p_side]], axis=1),
            "disc_clockings": np.stack([clock[d_side], clock[p_side]], axis=1),
            "axial_stiffness": built.axial_stiffness * (1.0 + sensors.force_gains),
            "zero_offsets": built.zero_offsets,
            "angle_offsets": sensors.angle_offsets, "angle_scales": sensors.angle_scales,
            "hole_plays": np.array([play[i][CABLE_IN_JOINT[i]].mean() for i in range(N_JOINTS)]),
            "hole_radii": np.stack([dr[d_side], dr[p_side]], axis=1),
            "hole_angles": np.stack([dpsi[d_side], dpsi[p_side]], axis=1)}


@dataclass(frozen=True)
class TruthRow:
    """One group's estimates against the hidden values: how many were estimated, the RMS and
    largest of (estimate - truth) / reported uncertainty, and the share within two."""

    group: str
    count: int
    rms_z: float
    max_z: float
    within_2: float


def against_truth(result: Calibration, preset: str, seed: int) -> list[TruthRow]:
    """The calibration's estimates (identified and weakly determined) against the simulated
    robot's hidden values (:func:`hidden_values`), per group."""
    from model.calibration import SLICES

    hidden = hidden_values(preset, seed)
    rows = []
    for group in TRUTH_GROUPS:
        truth = np.ravel(hidden[group])
        est = result.estimates[SLICES[group]]
        z = np.array([(e.value - t) / e.std for e, t in zip(est, truth) if e.std])
        if len(z):
            rows.append(TruthRow(group, len(z), float(np.sqrt(np.mean(z ** 2))), float(np.abs(z).max()),
                                 float(np.mean(np.abs(z) <= 2.0))))
    return rows


def report(result: Calibration) -> str:
    """The calibration in words: the fit, then every estimate with its uncertainty (mm, deg, %
    at this edge), then what was not identified and why."""
    lines = [f"calibration from {result.samples} poses: residual RMS {result.residual_rms_nominal * 1e6:.1f} um "
             f"with the nominal model, {result.residual_rms * 1e6:.2f} um calibrated; data Jacobian rank "
             f"{result.rank}, condition {result.condition:.0f}"]
    weak = result.weakly_determined
    for e in result.estimates:
        if e.not_identified is not None:
            continue
        scale, unit = {"m": (1e3, "mm"), "rad": (np.degrees(1.0), "deg"), "N": (1.0, "N"), "": (100.0, "%")}[e.unit]
        dev = (e.value - e.nominal) * scale
        mark = "  (weakly determined)" if e.weakly_determined else ""
        lines.append(f"  {e.name:34s} {dev:+10.4f} {unit} from nominal  +- {e.std * scale:.4f}{mark}")
    if weak:
        lines.append(f"weakly determined ({len(weak)}): the data fix them only in combination with others; "
                     f"each keeps its prior-weighted estimate")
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
