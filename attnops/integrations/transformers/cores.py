"""transformers' three deformable-core conventions, each computed by :func:`attnops.ms_deform_attn`.

Arguments map one to one onto the functional core (value ``(B, S, M, D)``, spatial shapes
``(L, 2)`` or a list of (H, W), level start index, locations ``(B, Q, M, L, P, 2)`` in [0, 1] as
(x, y), weights ``(B, Q, M, L, P)``, output ``(B, Q, M * D)``; bilinear, zero padding,
``align_corners=False``, as transformers' ``grid_sample`` code), with these details:

* the list of (H, W) pairs is passed where transformers has one (no device sync), else the
  tensor; ``level_start_index`` is passed on where transformers gives it (checked against the
  shapes on the CPU); ``im2col_step`` (a batching knob of the original CUDA kernel) is ignored;
* ``"v2"``: the points axis ``sum(num_points_list)`` is split into levels; levels with fewer
  points than the most are padded with zero-weight points far outside the map, which add
  exactly zero (and get zero gradients). ``method="discrete"`` (nearest pixel, no
  interpolation) is not this operator and runs transformers' own function.

Dtype: the result has the dtype transformers' core returns. Without autocast that is the
promoted dtype of value, locations and weights (``grid_sample`` needs value and locations of
one dtype; the weighting promotes). Under autocast, ``grid_sample`` is on autocast's float32
list, so transformers computes and returns **float32** for float16/bfloat16 inputs; here too:
the inputs are cast to that dtype and ``ms_deform_attn`` runs with autocast off, so under bf16
autocast the core computes in float32 (the layer after it, ``output_proj``, runs in bf16 again
under autocast, as before). To run the core itself in bf16, cast the model to bf16 instead.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ...deformable import ms_deform_attn
from ...deformable.inputs import SpatialShapes

__all__ = ["ATTNOPS_IMPL", "layer_class", "routed_function", "routed_impl", "ms_deform_attn_as_transformers"]

#: Attribute naming the implementation on every function this module makes (how a route tells
#: its own patches from anything else).
ATTNOPS_IMPL = "_attnops_impl"

_LOW_PRECISION = (torch.float16, torch.bfloat16)


def routed_impl(fn: Any) -> str | None:
    """The attnops implementation ``fn`` routes to, if it is one of this module's functions."""
    fn = getattr(fn, "__func__", fn)  # a bound method's function
    impl = getattr(fn, ATTNOPS_IMPL, None)
    return impl if isinstance(impl, str) else None


def _result_dtype(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.dtype:
    """The dtype transformers' ``grid_sample`` core returns for these inputs."""
    dtype = torch.promote_types(value.dtype, locations.dtype)
    if dtype in _LOW_PRECISION and torch.is_autocast_enabled(value.device.type):
        dtype = torch.float32  # autocast runs grid_sample (on its fp32 list) in float32
    return torch.promote_types(dtype, weights.dtype)


def ms_deform_attn_as_transformers(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    level_start_index: torch.Tensor | None,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    impl: str,
) -> torch.Tensor:
    """:func:`~attnops.ms_deform_attn` returning the dtype transformers' core returns (module docstring)."""
    dtype = _result_dtype(value, sampling_locations, attention_weights)
    device_type = value.device.type
    # the inputs are already in the dtype to compute in: autocast must not re-cast inside
    off = torch.autocast(device_type, enabled=False) if torch.is_autocast_enabled(device_type) else nullcontext()
    with off:
        return ms_deform_attn(
            value.to(dtype),
            spatial_shapes,
            level_start_index,
            sampling_locations.to(dtype),
            attention_weights.to(dtype),
            impl=impl,
        )


@functools.cache
def layer_class(impl: str) -> type[nn.Module]:
    """A stateless replacement of transformers' ``MultiScaleDeformableAttention`` layer.

    It is shaped as the ``kernels`` library wants a hub layer (no ``__init__``, no members but
    ``forward``, ``has_backward`` and ``can_torch_compile``; the same ``forward`` signature), so
    ``forward`` can be bound to an existing core module, as ``kernels.kernelize`` does.
    One class per implementation: the layer may not carry the name as a member.
    """

    def forward(
        self: nn.Module,
        value: torch.Tensor,
        value_spatial_shapes: torch.Tensor,
        value_spatial_shapes_list: Sequence[tuple[int, int]] | None,
        level_start_index: torch.Tensor | None,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
        im2col_step: int,
    ) -> torch.Tensor:
        # the list reads nothing back from the device; transformers always passes it
        shapes = value_spatial_shapes if value_spatial_shapes_list is None else value_spatial_shapes_list
        return ms_deform_attn_as_transformers(
            value, shapes, level_start_index, sampling_locations, attention_weights, impl
        )

    setattr(forward, ATTNOPS_IMPL, impl)
    return type(
        "AttnopsMultiScaleDeformableAttention",
        (nn.Module,),
        {
            "__doc__": f"transformers' MultiScaleDeformableAttention computed by attnops.ms_deform_attn(impl={impl!r}).",
            "__module__": __name__,
            "forward": forward,
            "has_backward": True,
            "can_torch_compile": True,
        },
    )


def _v1(impl: str) -> Callable[..., torch.Tensor]:
    def multi_scale_deformable_attention(
        value: torch.Tensor,
        value_spatial_shapes: SpatialShapes,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
    ) -> torch.Tensor:
        return ms_deform_attn_as_transformers(
            value, value_spatial_shapes, None, sampling_locations, attention_weights, impl
        )

    return multi_scale_deformable_attention


def _split_points(
    sampling_locations: torch.Tensor, attention_weights: torch.Tensor, num_points_list: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, Q, M, sum P_l, 2)``, ``(B, Q, M, sum P_l)`` -> ``(B, Q, M, L, P, 2)``, ``(B, Q, M, L, P)``.

    ``P = max(P_l)``; a level with fewer points is padded with points at (-1, -1), outside the
    map (zero padding, zero gradients), weighted 0.
    """
    B, Q, M, total, _ = sampling_locations.shape
    L, P = len(num_points_list), max(num_points_list)
    if all(p == P for p in num_points_list):
        return sampling_locations.reshape(B, Q, M, L, P, 2), attention_weights.reshape(B, Q, M, L, P)
    locations = [
        F.pad(level, (0, 0, 0, P - level.shape[3]), value=-1.0)
        for level in sampling_locations.split(list(num_points_list), dim=3)
    ]
    weights = [F.pad(level, (0, P - level.shape[3])) for level in attention_weights.split(list(num_points_list), dim=3)]
    return torch.stack(locations, dim=3), torch.stack(weights, dim=3)


def _v2(impl: str, original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    def multi_scale_deformable_attention_v2(
        value: torch.Tensor,
        value_spatial_shapes: SpatialShapes,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
        num_points_list: Sequence[int],
        method: str = "default",
    ) -> torch.Tensor:
        if method != "default":  # "discrete": nearest-pixel lookups, not bilinear attention
            return original(value, value_spatial_shapes, sampling_locations, attention_weights, num_points_list, method)
        total = sum(num_points_list)
        if sampling_locations.dim() != 5 or sampling_locations.shape[3] != total or sampling_locations.shape[4] != 2:
            raise ValueError(
                f"sampling_locations must have shape (B, Q, M, sum(num_points_list), 2) with sum(num_points_list) = "
                f"{total}, got {tuple(sampling_locations.shape)}"
            )
        if attention_weights.shape != sampling_locations.shape[:4]:
            raise ValueError(
                f"attention_weights must have shape (B, Q, M, sum(num_points_list)) = "
                f"{tuple(sampling_locations.shape[:4])}, got {tuple(attention_weights.shape)}"
            )
        locations, weights = _split_points(sampling_locations, attention_weights, num_points_list)
        return ms_deform_attn_as_transformers(value, value_spatial_shapes, None, locations, weights, impl)

    return multi_scale_deformable_attention_v2


def routed_function(convention: str, impl: str, original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """A drop-in for transformers' core function of ``convention`` (``"v1"``, ``"v2"``) on attnops.

    ``original`` is transformers' function; ``"v2"`` falls back to it for ``method="discrete"``.
    """
    if convention == "v1":
        fn = _v1(impl)
    elif convention == "v2":
        fn = _v2(impl, original)
    else:
        raise ValueError(f"convention must be 'v1' or 'v2' for a core function, got {convention!r}")
    setattr(fn, ATTNOPS_IMPL, impl)
    return fn
