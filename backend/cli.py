"""The ``csr`` command line: one subcommand per job (``csr --help`` lists them).

Each subcommand lives in the module that owns its work and registers itself here through
``add_parser``; this file only builds the parser and dispatches.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable

# (name, help, configure(parser) -> handler) for every subcommand, in --help order.
_COMMANDS: list[tuple[str, str, Callable[[argparse.ArgumentParser], Callable[[argparse.Namespace], int]]]] = []


def command(name: str, help: str):
    """Register ``configure(parser) -> handler`` as the subcommand ``name``."""
    def register(configure):
        _COMMANDS.append((name, help, configure))
        return configure
    return register


def build_parser() -> argparse.ArgumentParser:
    # Importing the command modules registers their subcommands.
    from backend import commands  # noqa: F401

    parser = argparse.ArgumentParser(prog="csr", description="Operator console and tools for the "
                                     "cable-driven snake-like robot (CSR).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text, configure in _COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(handler=configure(p))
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


if __name__ == "__main__":
    # ``python -m backend.cli``: the subcommands register on the importable module, so run that one.
    from backend.cli import main as _main

    sys.exit(_main())
