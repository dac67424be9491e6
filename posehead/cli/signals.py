"""SIGTERM as Ctrl-C for the command line: a scheduler's time limit or ``timeout`` sends
SIGTERM, whose default kills a process at once, without its ``finally`` blocks: child
processes (training jobs, render workers) would run on orphaned and temporary files stay.
Under :func:`sigterm_as_interrupt` (``posehead.cli.main`` runs every command under it) it
raises :class:`Terminated`, a ``KeyboardInterrupt``, instead, so every command cleans up as it
does for Ctrl-C."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

__all__ = ["Terminated", "exit_code", "interruption_name", "sigterm_as_interrupt"]


class Terminated(KeyboardInterrupt):
    """The ``KeyboardInterrupt`` a SIGTERM raises under :func:`sigterm_as_interrupt`: whoever
    catches ``KeyboardInterrupt`` cleans up alike, and can tell the two apart."""


def interruption_name(interrupt: KeyboardInterrupt) -> str:
    """What stopped the command, for its last line: ``terminated (SIGTERM)`` or ``interrupted``."""
    return "terminated (SIGTERM)" if isinstance(interrupt, Terminated) else "interrupted"


def exit_code(interrupt: KeyboardInterrupt) -> int:
    """A command's exit code after ``interrupt``: 143 (128 + SIGTERM) or 130 (128 + SIGINT)."""
    return 128 + (signal.SIGTERM if isinstance(interrupt, Terminated) else signal.SIGINT)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While inside, SIGTERM raises :class:`Terminated` in the main thread. Outside the main
    thread it installs nothing."""

    def handler(signum: int, frame: Any) -> None:
        raise Terminated

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
