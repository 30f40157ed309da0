"""Subcommands of ``csr``; each module registers itself with :func:`backend.cli.command`."""

from backend.commands import experiment, export, serve  # noqa: F401
