"""What :func:`~.functional.ms_deform_attn` remembers of a call: its validation and selection,
per call signature.

A DETR decoder calls the operator with the same shapes in every layer and every step, and at
its small shapes the call's host time is the cost (issue 16: about 70 µs of Python around a
20 µs kernel). Validation (:meth:`~.inputs.MSDeformInputs.validate`) reads metadata only, and
so does selection (``Implementation.check`` must, by the registry's contract). So a call whose
signature was seen before, and was valid then, is valid now and selects the same
implementation; this module keeps, per signature, the validated shapes, the level offsets and
the chosen implementation, and the call goes straight to it.

The signature is everything validation and selection read: for each of ``value``,
``sampling_locations`` and ``attention_weights`` its type, shape, strides, dtype, device and
``requires_grad``; ``spatial_shapes`` as its (H, W) pairs (a list or tuple of int pairs) or its
metadata (a tensor off the CPU, whose values are never read); ``level_start_index`` as None or
a tensor's metadata off the CPU; ``impl``; whether grad mode is on; and the registry's
generation (any registration makes earlier entries stale; an implementation's ``available()``,
a missing package, is taken as fixed for the process). Calls whose checks read values are
never remembered and are validated every time: ``spatial_shapes`` or ``level_start_index`` as
a CPU tensor, a list ``level_start_index``, pairs that are not exactly Python ints, and every
call while ``torch.compile`` traces. An invalid call raises and stores nothing, so it raises
again the next time.

``with call_cache(False):`` validates and selects every call (benchmarks time both).
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Any, NamedTuple

import torch

from ..registry import registry
from ..switch import Switch

__all__ = ["CachedCall", "call_cache", "clear", "lookup", "signature", "store"]

#: entries kept; the oldest goes first (a process uses a handful of decoder/encoder shapes)
MAX_ENTRIES = 128

_REMEMBER = Switch()
_CALLS: dict[tuple, CachedCall] = {}


class CachedCall(NamedTuple):
    """A validated, selected call: the normalised ``spatial_shapes`` (the (H, W) int pairs, or
    None for a tensor, which is passed as given), the level offsets computed for a call that
    gave none (None: pass the given ones, or compute them for tensor shapes), and the chosen
    implementation's function."""

    spatial_shapes: tuple[tuple[int, int], ...] | None
    level_start_index: torch.Tensor | None
    fn: Any


def call_cache(enabled: bool = True) -> AbstractContextManager[None]:
    """Within the block, calls use remembered validations only if ``enabled`` (with ``False``
    every call is validated and selected); restored on exit. Entries are kept either way."""
    return _REMEMBER.set(enabled)


def clear() -> None:
    """Forget every remembered call."""
    _CALLS.clear()


def _tensor_key(t: Any) -> tuple | None:
    if not isinstance(t, torch.Tensor):
        return None
    return (type(t), t.shape, t.stride(), t.dtype, t.device, t.requires_grad)


def _pairs_key(spatial_shapes: Any) -> tuple | None:
    """The (H, W) pairs as a hashable key, or None unless they are exactly tuples or lists of
    two Python ints (a float or a bool compares equal to an int and must not hit an int entry:
    validation rejects it)."""
    pairs = tuple(spatial_shapes)
    lists = False
    for pair in pairs:
        kind = type(pair)
        if kind is list:
            lists = True
        elif kind is not tuple:
            return None
        if len(pair) != 2 or type(pair[0]) is not int or type(pair[1]) is not int:
            return None
    return tuple(map(tuple, pairs)) if lists else pairs


def signature(
    value: Any, spatial_shapes: Any, level_start_index: Any, sampling_locations: Any, attention_weights: Any, impl: str
) -> tuple | None:
    """The call's key (module docstring), or None where it must be validated every time."""
    if not _REMEMBER.enabled or torch.compiler.is_compiling() or type(impl) is not str:
        return None  # an impl that is not a str (a list is unhashable) is validated, and refused by name
    if type(spatial_shapes) in (list, tuple):
        shapes_key: tuple | None = _pairs_key(spatial_shapes)
    elif isinstance(spatial_shapes, torch.Tensor) and spatial_shapes.device.type != "cpu":
        shapes_key = ("tensor", _tensor_key(spatial_shapes))
    else:
        return None
    if shapes_key is None:
        return None
    if level_start_index is None:
        starts_key: tuple | None = None
    elif isinstance(level_start_index, torch.Tensor) and level_start_index.device.type != "cpu":
        starts_key = _tensor_key(level_start_index)
    else:
        return None
    tensors = (_tensor_key(value), _tensor_key(sampling_locations), _tensor_key(attention_weights))
    if None in tensors:
        return None
    return (impl, torch.is_grad_enabled(), registry.generation, shapes_key, starts_key, tensors)


def lookup(key: tuple | None) -> CachedCall | None:
    return _CALLS.get(key) if key is not None else None


def store(key: tuple | None, entry: CachedCall) -> None:
    """Remember ``entry`` under ``key`` unless the registry changed since the key was made
    (plugins load on the first selection): the next call makes a key of the new generation."""
    if key is None or key[2] != registry.generation:
        return
    if len(_CALLS) >= MAX_ENTRIES:
        _CALLS.pop(next(iter(_CALLS)))
    _CALLS[key] = entry
