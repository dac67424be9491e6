"""Command line: ``posehead synth | train | evaluate | report | export`` (``python -m posehead`` too).

Each subcommand is one module of this package, named after the command, declaring ``HELP``
(its line in ``posehead --help``), ``DESCRIPTION`` (the top of its own ``--help``),
``add_arguments(parser)`` and ``run(args)`` (called with the parsed args, returns an exit
code); ``build_parser`` makes their parsers. The arguments several commands share are defined
once, in ``posehead.cli.args``. To add a command, write the module and list it in ``COMMANDS``
below — nothing else changes.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from . import evaluate, export, report, synth, train
from .signals import exit_code, interruption_name, sigterm_as_interrupt

__all__ = ["COMMANDS", "build_parser", "main"]

#: The subcommand modules, in --help order.
COMMANDS = (synth, train, evaluate, report, export)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posehead",
        description="posehead: multi-object 6D pose estimation with swappable attention operators.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        name = command.__name__.rpartition(".")[2]
        p = subparsers.add_parser(name, help=command.HELP, description=command.DESCRIPTION)
        command.add_arguments(p)
        p.set_defaults(func=command.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; Ctrl-C or SIGTERM (:mod:`.signals`) ends it with a line, not a traceback,
    and exit code 130 or 143, after it has cleaned up (a command may say more itself)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = "posehead " + shlex.join(sys.argv[1:] if argv is None else argv)  # for provenance records
    with sigterm_as_interrupt():
        try:
            return int(args.func(args) or 0)
        except KeyboardInterrupt as e:
            print(f"\nposehead {args.command}: {interruption_name(e)}", file=sys.stderr)
            return exit_code(e)
