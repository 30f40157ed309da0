"""``csr calibrate``: identify the simulated robot as built and write a calibrated robot model.

It holds ``--poses`` excitation poses in dual loop on a fresh simulated robot (lockstep, the
controller never reads the truth), or takes the poses held in earlier recordings
(``--from-recording FILE...``: a calibration job's, or any where the robot held poses in dual
loop for 2 s), identifies the as-built parameters
(:mod:`model.calibration`), prints every estimate with its uncertainty and what the data could
not determine, and writes the calibrated ``RobotParams`` TOML (``--output``) that ``csr serve
--robot-params`` and ``csr experiment --robot-params`` load. ``--compare`` then runs the open
loop over Tables 2-5 with the nominal and the calibrated model (true-angle errors, degrees).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from backend.experiments.calibration import DEFAULT_AMPLITUDE_DEG, DEFAULT_POSES

NAME = "calibrate"
HELP = "identify the simulated robot as built from poses held at rest; write a calibrated robot model"


def configure(parser: argparse.ArgumentParser):
    parser.add_argument("--output", "-o", metavar="FILE", required=True, help="the calibrated RobotParams TOML")
    parser.add_argument("--from-recording", nargs="+", metavar="FILE", default=None,
                        help="identify from the poses held in these MCAP recordings instead of a simulated robot")
    parser.add_argument("--poses", type=int, default=DEFAULT_POSES,
                        help=f"excitation poses (8 to 1000; default {DEFAULT_POSES})")
    parser.add_argument("--amplitude-deg", type=float, default=DEFAULT_AMPLITUDE_DEG,
                        help=f"largest angle of the excitation poses, degrees (default {DEFAULT_AMPLITUDE_DEG:g})")
    parser.add_argument("--settle-s", type=float, default=None,
                        help="s a pose is held before its readings are averaged (default 1.5)")
    parser.add_argument("--average-s", type=float, default=None, help="s of readings averaged per pose (default 0.5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated as-built robot")
    parser.add_argument("--preset", default="prototype", help="simulator preset (prototype, ideal)")
    parser.add_argument("--per-hole", action=argparse.BooleanOptionalAction, default=True,
                        help="also fit each hole's own position (252 more parameters, the default; they need "
                             "many poses: --no-per-hole fits per disc only, for fewer than ~100 poses)")
    parser.add_argument("--compare", action="store_true",
                        help="then compare the open loop with the nominal and the calibrated model")

    def run(args: argparse.Namespace) -> int:
        import math

        from backend.experiments import calibration, runner
        from model.calibration import identify
        from model.params import RobotParams

        out = Path(args.output)
        if not out.parent.is_dir():
            raise ValueError(f"--output: the folder {out.parent} does not exist")
        if not 0.0 < args.amplitude_deg <= 30.0:
            raise ValueError(f"--amplitude-deg must be in (0, 30] degrees; got {args.amplitude_deg}")
        started = time.monotonic()

        def progress(text: str) -> None:
            print(f"[{time.monotonic() - started:6.1f} s] {text}", file=sys.stderr, flush=True)

        holds = {"settle_s": calibration.SETTLE_S if args.settle_s is None else args.settle_s,
                 "average_s": calibration.AVERAGE_S if args.average_s is None else args.average_s}
        if not (0.0 <= holds["settle_s"] <= 60.0 and 0.0 < holds["average_s"] <= 60.0):
            raise ValueError(f"--settle-s must be 0 to 60 s and --average-s above 0 up to 60 s; got "
                             f"{holds['settle_s']:g} and {holds['average_s']:g}")
        settings = runner.ExperimentSettings(preset=args.preset, seed=args.seed)
        if args.from_recording:
            try:
                data = calibration.read_recordings(args.from_recording, **holds)
            except ValueError as exc:
                raise ValueError(f"--from-recording: {exc} (--settle-s and --average-s set how long a hold "
                                 f"must be)") from None
            source = "recording" + ("s " if len(args.from_recording) > 1 else " ") + ", ".join(
                Path(f).name for f in args.from_recording)
            progress(f"{len(data.motors)} poses held in {source}")
        else:
            poses = calibration.excitation_poses(RobotParams(), args.poses, math.radians(args.amplitude_deg),
                                                 args.seed)
            try:
                data = calibration.collect(settings, poses, progress, **holds)
            except runner.ExperimentAborted as exc:
                raise ValueError(f"the calibration stopped: {exc} (a smaller --amplitude-deg keeps the poses "
                                 f"further from the limits)") from None
            source = f"the simulated {args.preset} robot, seed {args.seed}"
        result = identify(data, per_hole=args.per_hole)
        print(calibration.report(result))
        calibrated = result.recorded(source)
        calibrated.to_toml(out)
        print(f"calibrated robot model written to {out} ({calibrated.describe()}, from {source})")
        if args.compare and not args.from_recording:
            print(f"against the simulated {args.preset} robot's hidden values (seed {args.seed}): "
                  f"z = (estimate - truth) / reported uncertainty")
            for row in calibration.against_truth(result, args.preset, args.seed):
                print(f"  {row.group:16s} {row.count:4d} estimated  RMS z {row.rms_z:5.2f}  max |z| {row.max_z:5.2f}  "
                      f"{row.within_2:4.0%} within 2")
        if args.compare:
            cmp = calibration.compare_open_loop(settings, result.params, progress)
            print("open loop, largest true error per case (deg): nominal model -> calibrated model")
            for name, a, b in zip(cmp.cases, cmp.nominal_deg, cmp.calibrated_deg):
                print(f"  {name:16s} {a:7.3f} -> {b:7.3f}")
            print(f"  worst            {cmp.nominal_deg.max():7.3f} -> {cmp.calibrated_deg.max():7.3f}")
            dual = calibration.compare_dual_loop(settings, result.params, progress)
            print(f"dual loop, Table 5: settling time (s, within {calibration.SETTLE_BAND_DEG:g} deg of the end) and "
                  f"the final true error (deg): nominal model -> calibrated model")
            for k, name in enumerate(dual.cases):
                print(f"  {name:16s} {dual.settle_s['nominal'][k]:5.2f} s {dual.final_deg['nominal'][k]:6.3f} -> "
                      f"{dual.settle_s['calibrated'][k]:5.2f} s {dual.final_deg['calibrated'][k]:6.3f}")
            print(f"  continuous ISE of the true angles (deg^2 s): {dual.ise_true['nominal']:.3f} -> "
                  f"{dual.ise_true['calibrated']:.3f}")
        return 0

    return run
