"""A process-wide on/off setting that a ``with`` block can set and restore.

``attnops.triton_launch.cached_launches`` and ``attnops.deformable.call_cache.call_cache`` are
such settings: the fast path is on by default, and benchmarks turn it off to time the plain path
beside it. The setting is one value for the process, not one per thread: autograd runs backwards
on its own device threads, and they must see what the calling thread set.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

__all__ = ["Switch"]


class Switch:
    """``switch.enabled`` is read on the hot path; ``with switch.set(False):`` turns it off
    within the block and restores what it was on exit."""

    __slots__ = ("enabled",)

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled

    @contextlib.contextmanager
    def set(self, enabled: bool) -> Iterator[None]:
        before, self.enabled = self.enabled, enabled
        try:
            yield
        finally:
            self.enabled = before
