"""The ``csr`` command line: one subcommand per job (``csr --help`` lists them).

Each subcommand is a module of this package with ``NAME``, ``HELP`` and ``configure(parser)``,
which adds its arguments and returns its handler; :data:`SUBCOMMANDS` lists them, in ``--help``
order. This file only builds the parser and dispatches.
"""

from __future__ import annotations

import argparse
import sys

from backend.cli import calibrate, experiment, export, recording, serve, tune

SUBCOMMANDS = (serve, experiment, calibrate, tune, export, recording)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="csr", description="Operator console and tools for the "
                                     "cable-driven snake-like robot (CSR).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in SUBCOMMANDS:
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        p.set_defaults(handler=module.configure(p))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError) as exc:  # bad input: a message, not a traceback
        print(f"csr {args.command}: error: {exc}", file=sys.stderr)
        return 2
