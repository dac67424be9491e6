"""The deformable family's inputs: :class:`MSDeformInputs`, its checks and spatial-shape helpers.

The functional core keeps Deformable DETR's ``MSDeformAttnFunction`` tensor semantics::

    value               (B, S, M, D)        S = sum over levels of H_l * W_l
    spatial_shapes      (L, 2) integer      (H_l, W_l) per level; or a list of (H, W) pairs
    level_start_index   (L,)   integer      offset of each level in S; or None
    sampling_locations  (B, Q, M, L, P, 2)  (x, y) in [0, 1] (outside = zero padding)
    attention_weights   (B, Q, M, L, P)
    output              (B, Q, M * D)       in value's dtype

``spatial_shapes`` may be a tensor (as in Deformable DETR) or a Python list/tuple of
``(H, W)`` pairs (as Hugging Face's ``value_spatial_shapes_list``): a list lets every
implementation avoid reading a device tensor back to the host.

Every check here reads metadata only, never tensor values on an accelerator: there is no
``.item()`` and no GPU→CPU sync. The one value check, ``sum(H * W) == S``, runs only where it
is free: for a list, or for a CPU tensor outside ``torch.compile``. For ``spatial_shapes`` on
CUDA it is skipped; while compiling (where reading a value would be a data-dependent guard) the
CPU kernel of the op checks it when it runs.
Every implementation in this package derives the level offsets from ``spatial_shapes`` (as
``ms_deform_attn_core_pytorch`` does); a given ``level_start_index`` is checked for shape,
dtype and device, and its values against the shapes where both are free to read (a list or
a CPU tensor each, in eager mode). A CUDA ``level_start_index`` is not read back, nor a CPU one
while the call is traced or exported (``attnops.checks.is_tracing``: its values are symbolic
then); their values are ignored.

:meth:`MSDeformInputs.validate` runs the checks once per public call and keeps the
normalised form (a tuple of int pairs or the tensor; a computed ``level_start_index``); the
implementations, the custom op and the launchers trust it.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence

import torch

from ..checks import Inputs, check_floating, check_ndim, check_same_device, check_shape, inputs_dataclass, is_tracing

__all__ = [
    "MSDeformInputs",
    "SpatialShapes",
    "to_device_without_sync",
    "check_ms_deform_inputs",
    "level_start_index_from_shapes",
    "shapes_as_list",
    "shapes_as_tensor",
    "shapes_on_device",
]

#: What ``spatial_shapes`` may be: an ``(L, 2)`` integer tensor or a sequence of (H, W) pairs.
SpatialShapes = torch.Tensor | Sequence[Sequence[int]]

_INT_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


def _values_readable(t: torch.Tensor) -> bool:
    """Whether checking ``t``'s values is free: a CPU tensor, outside ``torch.compile`` (where
    a value would be a data-dependent guard; the op's CPU kernel checks the shapes instead)."""
    return t.device.type == "cpu" and not torch.compiler.is_compiling()


def _check_integer_tensor(name: str, t: torch.Tensor) -> None:
    if t.dtype not in _INT_DTYPES:
        raise ValueError(f"{name} must be an integer tensor (int64 or int32), got {t.dtype}; convert it with .long()")


def _shapes_from_sequence(spatial_shapes: Sequence[Sequence[int]]) -> tuple[tuple[int, int], ...]:
    """Validate a list of (H, W) pairs and return it as a tuple of int pairs."""
    items = tuple(spatial_shapes)  # read once: the fast path and the checks see the same pairs
    # fast path (every call with a list): lists/tuples of two positive Python ints
    if items and all(
        type(pair) in (tuple, list)
        and len(pair) == 2
        and type(pair[0]) is int
        and type(pair[1]) is int
        and pair[0] > 0
        and pair[1] > 0
        for pair in items
    ):
        return tuple((h, w) for h, w in items)
    pairs = []
    for level, pair in enumerate(items):
        if isinstance(pair, torch.Tensor) or not isinstance(pair, Sequence) or len(pair) != 2:
            raise ValueError(f"spatial_shapes[{level}] must be an (H, W) pair of ints, got {pair!r}")
        try:
            if any(isinstance(v, (bool, float)) for v in pair):
                raise TypeError
            h, w = (operator.index(v) for v in pair)
        except TypeError:
            raise ValueError(f"spatial_shapes[{level}] must be an (H, W) pair of ints, got {pair!r}") from None
        if h <= 0 or w <= 0:
            raise ValueError(f"spatial_shapes[{level}] must be positive (H, W), got ({h}, {w})")
        pairs.append((h, w))
    if not pairs:
        raise ValueError("spatial_shapes must list at least one (H, W) level, got an empty list")
    return tuple(pairs)


def shapes_as_list(spatial_shapes: SpatialShapes) -> tuple[tuple[int, int], ...]:
    """``((H_0, W_0), ...)`` as Python ints. Reads a CUDA tensor back (a sync): avoid on hot paths."""
    if isinstance(spatial_shapes, torch.Tensor):
        return tuple((int(h), int(w)) for h, w in spatial_shapes.tolist())
    return _shapes_from_sequence(spatial_shapes)


def to_device_without_sync(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    """Copy a small host tensor to ``device`` without waiting for the device's queue."""
    if device.type == "cpu":
        return t
    if torch.compiler.is_compiling():
        return t.to(device)  # a constant of the graph: the compiler plans the copy (no pinning there)
    if device.type == "cuda":
        # A pageable copy would synchronise the stream; a pinned, non-blocking one does not.
        return t.pin_memory().to(device, non_blocking=True)
    return t.to(device)


def shapes_as_tensor(spatial_shapes: SpatialShapes, device: torch.device) -> torch.Tensor:
    """``spatial_shapes`` as an ``(L, 2)`` int64 tensor on ``device`` (no sync for a list)."""
    if isinstance(spatial_shapes, torch.Tensor):
        return spatial_shapes.to(device=device, dtype=torch.int64)
    pairs = torch.tensor(_shapes_from_sequence(spatial_shapes), dtype=torch.int64)
    return to_device_without_sync(pairs, device)


_SHAPES_CACHE: dict[tuple, torch.Tensor] = {}
_SHAPES_CACHE_SIZE = 64


def shapes_on_device(spatial_shapes: SpatialShapes, device: torch.device) -> torch.Tensor:
    """``spatial_shapes`` as an ``(L, 2)`` int64 tensor on ``device``, without a sync.

    A tensor is returned as is (validation checks its device). A list is converted once per
    (shapes, device) and cached; under ``torch.compile`` it becomes a graph constant.
    """
    if isinstance(spatial_shapes, torch.Tensor):
        return spatial_shapes
    if type(spatial_shapes) is tuple and not torch.compiler.is_compiling():
        try:  # the validated pairs (a tuple of int pairs) of an earlier call: no conversion
            cached = _SHAPES_CACHE.get((spatial_shapes, device))
        except TypeError:  # a tuple of lists
            cached = None
        if cached is not None:
            return cached
    try:
        pairs = tuple(tuple(int(v) for v in pair) for pair in spatial_shapes)
    except (TypeError, ValueError):
        raise ValueError(
            f"spatial_shapes must be an (L, 2) integer tensor or a list of (H, W) pairs, got {spatial_shapes!r}"
        ) from None
    if torch.compiler.is_compiling():
        return torch.tensor(pairs, dtype=torch.int64, device=device)
    key = (pairs, device)
    cached = _SHAPES_CACHE.get(key)
    if cached is None:
        cached = shapes_as_tensor(pairs, device)  # validates; pinned non-blocking copy
        if len(_SHAPES_CACHE) >= _SHAPES_CACHE_SIZE:
            _SHAPES_CACHE.pop(next(iter(_SHAPES_CACHE)))
        _SHAPES_CACHE[key] = cached
    return cached


def level_start_index_from_shapes(spatial_shapes: SpatialShapes, device: torch.device) -> torch.Tensor:
    """``[0, H_0*W_0, H_0*W_0 + H_1*W_1, ...]`` as an ``(L,)`` int64 tensor on ``device``."""
    if isinstance(spatial_shapes, torch.Tensor):
        return _starts_of_tensor(spatial_shapes, device)
    return _starts_of_pairs(_shapes_from_sequence(spatial_shapes), device)


def _starts_of_tensor(spatial_shapes: torch.Tensor, device: torch.device) -> torch.Tensor:
    areas = spatial_shapes[:, 0].long() * spatial_shapes[:, 1].long()
    return torch.cat([areas.new_zeros(1), areas.cumsum(0)[:-1]]).to(device)


_STARTS_CACHE: dict[tuple, torch.Tensor] = {}


def _starts_of_pairs(pairs: tuple[tuple[int, int], ...], device: torch.device, cached: bool = False) -> torch.Tensor:
    """Level offsets of validated (H, W) pairs (no second validation).

    ``cached=True`` (what :meth:`MSDeformInputs.validate` passes): created once per (pairs,
    device) and kept, like :func:`shapes_on_device`'s tensors: a decoder calls with the same
    shapes every layer, and a host tensor plus its pinned copy per call is host time the call
    doesn't need (no implementation here reads the offsets; a plugin may, and must not write to
    them). Under ``torch.compile`` a constant of the graph."""
    if not cached or torch.compiler.is_compiling():
        return to_device_without_sync(torch.tensor(_offsets(pairs), dtype=torch.int64), device)
    key = (pairs, device)
    starts = _STARTS_CACHE.get(key)
    if starts is None:
        starts = to_device_without_sync(torch.tensor(_offsets(pairs), dtype=torch.int64), device)
        if len(_STARTS_CACHE) >= _SHAPES_CACHE_SIZE:
            _STARTS_CACHE.pop(next(iter(_STARTS_CACHE)))
        _STARTS_CACHE[key] = starts
    return starts


def _offsets(pairs: tuple[tuple[int, int], ...]) -> list[int]:
    starts, offset = [], 0
    for h, w in pairs:
        starts.append(offset)
        offset += h * w
    return starts


def _check_level_start_index(
    level_start_index: torch.Tensor | Sequence[int],
    shapes: torch.Tensor | tuple[tuple[int, int], ...],
    L: int,
    device: torch.device,
) -> None:
    """Shape, dtype and device of ``level_start_index``; its values where that costs no sync."""
    if isinstance(level_start_index, torch.Tensor):
        check_ndim("level_start_index", level_start_index, 1, "(L,)")
        _check_integer_tensor("level_start_index", level_start_index)
        check_shape("level_start_index", level_start_index, (L,), "(L,) with L = len(spatial_shapes)")
        if level_start_index.device != device:
            raise ValueError(
                f"level_start_index must be on value's device ({device}), got it on {level_start_index.device}"
            )
        if not _values_readable(level_start_index):
            return  # reading a device tensor back would be a sync: its values are not checked
        if is_tracing():
            # symbolic under torch.export / torch.compile (reading them fails, or guards on the
            # example): not checked, and ignored as on CUDA, since every implementation derives
            # the offsets from spatial_shapes
            return
        given = [int(v) for v in level_start_index.tolist()]
    elif isinstance(level_start_index, Sequence) and all(type(v) is int for v in level_start_index):
        given = list(level_start_index)
        if len(given) != L:
            raise ValueError(f"level_start_index must have L={L} entries (one per level), got {given}")
    else:
        raise ValueError(
            f"level_start_index must be an (L,) integer tensor, a list of ints or None, got {level_start_index!r}"
        )
    if isinstance(shapes, torch.Tensor) and not _values_readable(shapes):
        return
    pairs = shapes.tolist() if isinstance(shapes, torch.Tensor) else shapes
    expected, offset = [], 0
    for h, w in pairs:
        expected.append(offset)
        offset += h * w
    if given != expected:
        raise ValueError(
            f"level_start_index must be each level's first token, {expected} for spatial_shapes "
            f"{[tuple(p) for p in pairs]}, got {given}; pass None to have it computed"
        )


def check_ms_deform_inputs(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    level_start_index: torch.Tensor | Sequence[int] | None,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor | tuple[tuple[int, int], ...]:
    """Raise ``ValueError`` naming the argument if the inputs don't fit together.

    Reads metadata only (see the module docstring for the one value check and when it
    runs). ``sampling_locations`` and ``attention_weights`` may have another floating
    dtype than ``value`` (fp32 locations with a bf16 value, as autocast produces); the
    output then has ``value``'s dtype.

    Returns:
        ``spatial_shapes`` normalised: the tensor itself, or a tuple of (H, W) int pairs.
    """
    check_ndim("value", value, 4, "(B, S, M, D)")
    check_ndim("sampling_locations", sampling_locations, 6, "(B, Q, M, L, P, 2)")
    check_ndim("attention_weights", attention_weights, 5, "(B, Q, M, L, P)")
    check_floating("value", value)
    check_floating("sampling_locations", sampling_locations)
    check_floating("attention_weights", attention_weights)
    check_same_device(value=value, sampling_locations=sampling_locations, attention_weights=attention_weights)
    B, S, M, D = value.shape

    if isinstance(spatial_shapes, torch.Tensor):
        check_ndim("spatial_shapes", spatial_shapes, 2, "(L, 2) as (H, W) per level")
        _check_integer_tensor("spatial_shapes", spatial_shapes)
        if spatial_shapes.shape[1] != 2:
            raise ValueError(
                f"spatial_shapes must have shape (L, 2) as (H, W) per level, got {tuple(spatial_shapes.shape)}"
            )
        if spatial_shapes.device != value.device:
            raise ValueError(
                f"spatial_shapes must be on value's device ({value.device}), got it on "
                f"{spatial_shapes.device}; move it, or pass a list of (H, W) pairs"
            )
        L = spatial_shapes.shape[0]
        if L == 0:
            raise ValueError("spatial_shapes must have at least one level, got shape (0, 2)")
        total = None  # on CUDA, summing H*W would be a sync: skipped there
        if _values_readable(spatial_shapes):
            if bool((spatial_shapes <= 0).any()):
                raise ValueError(f"spatial_shapes must be positive (H, W), got {spatial_shapes.tolist()}")
            total = int((spatial_shapes[:, 0].long() * spatial_shapes[:, 1].long()).sum())
        shapes: torch.Tensor | tuple[tuple[int, int], ...] = spatial_shapes
    elif isinstance(spatial_shapes, Sequence) and not isinstance(spatial_shapes, (str, bytes)):
        shapes = _shapes_from_sequence(spatial_shapes)
        L = len(shapes)
        total = sum(h * w for h, w in shapes)
    else:
        raise ValueError(
            "spatial_shapes must be an (L, 2) integer tensor or a list of (H, W) pairs, "
            f"got {type(spatial_shapes).__name__}"
        )
    if total is not None and total != S:
        raise ValueError(
            f"spatial_shapes must cover value's S={S} tokens (value.shape[1]) with sum(H*W) == S, got sum(H*W)={total}"
        )

    if level_start_index is not None:
        _check_level_start_index(level_start_index, shapes, L, value.device)

    Q, P = sampling_locations.shape[1], sampling_locations.shape[4]
    check_shape(
        "sampling_locations",
        sampling_locations,
        (B, None, M, L, None, 2),
        "(B, Q, M, L, P, 2) with B, M from value (B, S, M, D) and L from spatial_shapes",
    )
    check_shape(
        "attention_weights",
        attention_weights,
        (B, Q, M, L, P),
        "(B, Q, M, L, P) matching sampling_locations (B, Q, M, L, P, 2)",
    )
    return shapes


@inputs_dataclass
class MSDeformInputs(Inputs):
    """Validated, normalised inputs of one deformable-attention call (shapes in the module doc).

    ``spatial_shapes`` is the ``(L, 2)`` integer tensor as given, or a tuple of (H, W) Python
    int pairs (hashable, never read back from a device); ``level_start_index`` is the given
    ``(L,)`` tensor or the one computed from ``spatial_shapes``.
    """

    value: torch.Tensor
    spatial_shapes: torch.Tensor | tuple[tuple[int, int], ...]
    level_start_index: torch.Tensor
    sampling_locations: torch.Tensor
    attention_weights: torch.Tensor

    @classmethod
    def validate(
        cls,
        value: torch.Tensor,
        spatial_shapes: SpatialShapes,
        level_start_index: torch.Tensor | Sequence[int] | None,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
    ) -> MSDeformInputs:
        """Check the arguments (``ValueError`` naming the argument, see
        :func:`check_ms_deform_inputs`) and normalise them, once."""
        shapes = check_ms_deform_inputs(value, spatial_shapes, level_start_index, sampling_locations, attention_weights)
        if level_start_index is not None and not isinstance(level_start_index, torch.Tensor):
            level_start_index = to_device_without_sync(torch.tensor(level_start_index, dtype=torch.int64), value.device)
        if level_start_index is None:
            if isinstance(shapes, torch.Tensor):
                level_start_index = _starts_of_tensor(shapes, value.device)
            else:
                level_start_index = _starts_of_pairs(shapes, value.device, cached=True)
        return cls(value, shapes, level_start_index, sampling_locations, attention_weights)
