"""Command line: ``posehead synth | train | evaluate | report`` (``python -m posehead`` too).

Each subcommand is one module of this package exposing ``add_subparser(subparsers)``: it adds
one parser to the argparse ``subparsers`` and sets ``func`` (``run``: called with the parsed
args, returns an exit code) with ``parser.set_defaults(func=run)``. The argument parsers they
share are in ``posehead.cli.args``. To add a command, write the module and list it in
``COMMANDS`` below — nothing else changes.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from . import evaluate, report, synth, train

__all__ = ["COMMANDS", "build_parser", "main"]

#: The subcommand modules, in --help order.
COMMANDS = (synth, train, evaluate, report)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posehead",
        description="posehead: multi-object 6D pose estimation with swappable attention operators.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add_subparser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = "posehead " + shlex.join(sys.argv[1:] if argv is None else argv)  # for provenance records
    return int(args.func(args) or 0)
