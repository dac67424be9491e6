"""``ms_deform_attn``: the deformable family's functional core, and its operator record.

The call validates once (:class:`~.inputs.MSDeformInputs`), selects an implementation from
what that object says, and runs it with the validated fields. A call whose signature (shapes,
dtypes, devices, ...) was validated before goes straight to the implementation chosen then
(:mod:`.call_cache`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, cast

import torch

from ..registry import Operator, register_operator, select
from . import call_cache
from .inputs import MSDeformInputs, SpatialShapes, _starts_of_tensor

__all__ = ["OPERATOR", "ms_deform_attn"]

OPERATOR = "deformable"


def ms_deform_attn(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    level_start_index: torch.Tensor | Sequence[int] | None,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    impl: str = "auto",
) -> torch.Tensor:
    """Multi-scale deformable attention (Deformable DETR's ``MSDeformAttnFunction``).

    Args:
        value: ``(B, S, M, D)``: S tokens of all levels, M heads of D channels.
        spatial_shapes: ``(L, 2)`` integer tensor of (H, W) per level, or a list of
            (H, W) pairs (reads nothing back from the device).
        level_start_index: ``(L,)`` integer tensor (or list) of each level's first token,
            or None (computed from ``spatial_shapes``). Every implementation derives the
            offsets from ``spatial_shapes``; a given index is checked against them where that
            reads nothing back from a device (a list, or a CPU tensor, with list or CPU-tensor
            shapes; a CPU tensor only in eager mode, not while traced or exported). A CUDA
            tensor is not read back: only its shape, dtype and device are checked, and its
            values are ignored.
        sampling_locations: ``(B, Q, M, L, P, 2)``, (x, y) in [0, 1] per query, head,
            level and point. One rule in every implementation: outside [0, 1], ±inf included,
            samples zero padding (a point entirely outside contributes zero and gets zero
            gradients, as in Deformable DETR's CUDA kernel); a NaN location makes its
            ``(b, q, head)`` output row NaN (a NaN upstream stays visible, as with
            ``grid_sample``).
        attention_weights: ``(B, Q, M, L, P)``, usually softmax-normalised over (L, P).
        impl: ``"auto"`` (the fastest implementation that supports the inputs) or a name
            from ``attnops.list_implementations("deformable")``.

    Returns:
        ``(B, Q, M * D)`` in ``value``'s dtype: bilinear samples (``align_corners=False``,
        zero padding) weighted by ``attention_weights`` and summed over levels and points.
        Under ``torch.autocast`` too: autocast changes no implementation's computation
        (``"torch"`` and ``"triton"`` compute in float32, float64 if an input is float64;
        the reference in the widest input dtype), and each returns ``value``'s dtype. In a model ``value`` comes from a projection
        that autocast runs in its dtype, so the result is that dtype, as for the dense
        families; float32 inputs give float32. (Hugging Face's
        ``multi_scale_deformable_attention`` returns float32 there instead, because
        autocast runs ``grid_sample`` in float32.) Tested in tests/test_autocast.py.

    Raises:
        ValueError: inputs that don't fit together (the message names the argument; an
            inconsistent ``level_start_index`` where it is checked), or an implementation
            that cannot run them (the message lists why).
    """
    key = call_cache.signature(value, spatial_shapes, level_start_index, sampling_locations, attention_weights, impl)
    hit = call_cache.lookup(key)
    if hit is not None:  # validated and selected before, for this very signature
        if level_start_index is None:
            level_start_index = hit.level_start_index
            if level_start_index is None:  # tensor shapes: offsets from this call's tensor
                level_start_index = _starts_of_tensor(cast(torch.Tensor, spatial_shapes), value.device)
        return hit.fn(
            value=value,
            spatial_shapes=spatial_shapes if hit.spatial_shapes is None else hit.spatial_shapes,
            level_start_index=level_start_index,
            sampling_locations=sampling_locations,
            attention_weights=attention_weights,
        )
    inputs = MSDeformInputs.validate(value, spatial_shapes, level_start_index, sampling_locations, attention_weights)
    # Inputs reads as a mapping (keys, values, [name]) without subclassing Mapping
    chosen = select(OPERATOR, impl, cast(Mapping[str, Any], inputs))
    if key is not None:
        pairs = inputs.spatial_shapes if isinstance(inputs.spatial_shapes, tuple) else None
        starts = inputs.level_start_index if level_start_index is None and pairs is not None else None
        call_cache.store(key, call_cache.CachedCall(pairs, starts, chosen.fn))
    return chosen.fn(**inputs.kwargs())


register_operator(
    Operator(
        OPERATOR,
        "multi-scale deformable attention (Deformable DETR MSDA): bilinear samples at "
        "learned offsets, weighted per query",
        function=ms_deform_attn,
    )
)
