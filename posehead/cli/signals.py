"""SIGTERM as Ctrl-C for the command line: a scheduler's time limit or ``timeout`` sends
SIGTERM, whose default kills a process at once, without its ``finally`` blocks: child
processes (training jobs, render workers) would run on orphaned and temporary files stay.
Under :func:`sigterm_as_interrupt` it raises ``KeyboardInterrupt`` instead, so every command
cleans up as it does for Ctrl-C."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

__all__ = ["sigterm_as_interrupt"]


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[list[int]]:
    """While inside, SIGTERM raises ``KeyboardInterrupt`` in the main thread. Yields a list
    that holds the signal once it came (empty for a Ctrl-C). Outside the main thread it
    installs nothing."""
    came: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        came.append(signum)
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield came
        return
    try:
        yield came
    finally:
        signal.signal(signal.SIGTERM, old)
