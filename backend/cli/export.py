"""``csr export urdf|mjcf [--params FILE]``: print the robot description."""

from __future__ import annotations

import argparse
import sys


NAME = "export"
HELP = "print the robot description as URDF or MJCF"


def configure(parser: argparse.ArgumentParser):
    parser.add_argument("format", choices=["urdf", "mjcf"])
    parser.add_argument("--params", metavar="FILE", help="robot parameters (TOML); defaults otherwise")
    parser.add_argument("--segments", action="store_true", help="MJCF: add one tendon per cable and joint gap")

    def run(args: argparse.Namespace) -> int:
        from model import export
        from model.params import RobotParams

        params = RobotParams.from_toml(args.params) if args.params else RobotParams()
        text = export.to_urdf(params) if args.format == "urdf" else export.to_mjcf(params, segments=args.segments)
        sys.stdout.write(text)
        return 0

    return run
