"""A cheaper ``kernel[grid](*args, **meta)`` for small, repeated launches.

``@triton.jit`` functions bind, specialise and look up their compiled kernel on every call
(``JITFunction.run``): tens of microseconds of Python, paid again by each small attention call.
:class:`CachedKernel` keeps the compiled kernel of each argument signature it has launched
and calls its runner directly on the next launch with the same signature.

The signature is what ``JITFunction`` specialises on, or finer: each tensor's dtype and whether
its data pointer is 16-byte aligned, every other argument's value (ints whole, so divisibility
and the value 1 are covered), the constexprs and launch options, and the current device. The
first launch of a signature goes through ``kernel[grid]`` (compiling if needed), so a cache miss
costs what a plain launch does. Under the Triton interpreter, or where the compiled kernel has
no runner (another Triton version), every launch goes through ``kernel[grid]``; so does every
launch inside ``with cached_launches(False):`` (benchmarks time the two side by side).
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch

from .switch import Switch

__all__ = ["CachedKernel", "cached_launches"]

_MAX_SIGNATURES = 256  # distinct shapes of one program; cleared (not evicted) past it


_CACHED = Switch()  # process-wide, not per thread: autograd's device threads launch backwards


def cached_launches(enabled: bool = True) -> contextlib.AbstractContextManager[None]:
    """Within the block, :class:`CachedKernel` launches take the cached path only if ``enabled``
    (with ``False``, every launch is a plain ``kernel[grid](...)``); restored on exit."""
    return _CACHED.set(enabled)


class CachedKernel:
    """Wraps a ``@triton.jit`` function ``kernel``; ``CachedKernel(kernel)[grid](*args, **meta)``
    launches like ``kernel[grid](*args, **meta)`` (module docstring). ``args`` are the kernel's
    leading positional arguments, ``meta`` its constexprs (by name) and launch options
    (``num_warps``, ``num_stages``)."""

    def __init__(self, kernel: Any) -> None:
        self.kernel = kernel
        self._compiled: dict[tuple, tuple[Any, tuple]] = {}
        self._direct = type(kernel).__name__ != "InterpretedFunction"

    def __getitem__(self, grid: tuple[int, ...]):
        return lambda *args, **meta: self.launch(grid, args, meta)

    def launch(self, grid: tuple[int, ...], args: tuple, meta: dict[str, Any]) -> None:
        if not (self._direct and _CACHED.enabled):
            self.kernel[grid](*args, **meta)
            return
        # ints (most arguments) as they are, tensors as (dtype, 16-byte aligned), anything else as
        # it is; inline, not a function per argument: this key is most of the cached launch's cost
        sig = [
            a if type(a) is int else (a.dtype, a.data_ptr() % 16 == 0) if isinstance(a, torch.Tensor) else a
            for a in args
        ]
        key = (tuple(sig), tuple(meta.items()), torch.cuda.current_device())
        hit = self._compiled.get(key)
        if hit is not None:
            compiled, constexprs = hit
            grid3 = tuple(grid) + (1,) * (3 - len(grid))
            compiled[grid3](*args, *constexprs)
            return
        compiled = self.kernel[grid](*args, **meta)
        names = self.kernel.arg_names[len(args) :]
        if compiled is None or not hasattr(compiled, "__getitem__") or any(n not in meta for n in names):
            self._direct = False  # no runner to call: plain launches from now on
            return
        if len(self._compiled) >= _MAX_SIGNATURES:
            self._compiled.clear()
        self._compiled[key] = (compiled, tuple(meta[n] for n in names))
