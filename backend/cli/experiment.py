"""``csr experiment PROTOCOL``: the paper's section 6 experiments on the simulated robot."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


NAME = "experiment"
HELP = "run the paper's experiments (Tables 2-5, the continuous motion) on the simulated robot"


def configure(parser: argparse.ArgumentParser):
    from backend.experiments.protocols import PROTOCOLS

    parser.add_argument("protocol", choices=PROTOCOLS + ("all",))
    parser.add_argument("--mode", default="all", choices=["open", "single", "dual", "all"])
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--plots", metavar="DIR", help="write PNG plots into DIR")
    parser.add_argument("--seed", type=int, default=0, help="seed of the as-built robot and its sensors")
    parser.add_argument("--preset", default="prototype", help="simulator preset (prototype, ideal)")
    parser.add_argument("--gains", default="tuned", help="controller gains: a preset (tuned, paper, or a gain "
                        "file's name in the data dir's gains/) or a gain file (.toml, e.g. csr tune's)")
    parser.add_argument("--robot-params", metavar="FILE",
                        help="the controller's robot model (RobotParams TOML, e.g. a calibration's); default nominal")

    def run(args: argparse.Namespace) -> int:
        from backend.experiments import report, runner
        from backend.experiments.protocols import STEADY_PROTOCOLS

        from model.params import RobotParams

        from backend.config import default_data_dir
        from model.gain_files import resolve_gains

        robot = RobotParams.from_toml(args.robot_params) if args.robot_params else None
        gains = resolve_gains(args.gains, default_data_dir() / "gains")
        settings = runner.ExperimentSettings(preset=args.preset, seed=args.seed, gains=gains, robot=robot)
        modes = runner.modes_for(args.mode)
        protocols = PROTOCOLS if args.protocol == "all" else (args.protocol,)
        started = time.monotonic()
        sim_seconds = [0.0]

        def progress(text: str) -> None:
            print(f"[{time.monotonic() - started:6.1f} s] {text}", file=sys.stderr, flush=True)

        out: dict = {"preset": args.preset, "seed": args.seed, "gains": args.gains,
                     "robot_model": (robot or RobotParams()).describe(), "robot_params": args.robot_params,
                     "protocols": {}}
        plots = Path(args.plots) if args.plots else None
        for protocol in protocols:
            if protocol in STEADY_PROTOCOLS:
                results = runner.run_steady_protocol(protocol, modes, settings, progress)
                print(report.steady_table(protocol, results, modes), flush=True)
                print()
                out["protocols"][protocol] = report.steady_json(results)
                if plots:
                    report.plot_steady(protocol, results, plots)
            else:
                cmodes = tuple(m for m in modes)
                result = runner.run_continuous(cmodes, settings, progress)
                sim_seconds[0] += float(result.times[-1]) * len(cmodes)
                print(report.ise_table(result, cmodes), flush=True)
                print()
                out["protocols"][protocol] = report.continuous_json(result)
                if plots:
                    report.plot_continuous(result, plots)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
            progress(f"results written to {args.json}")
        progress("done")
        return 0

    return run
