"""``MSDeformAttn``: Deformable DETR's multi-scale deformable attention module."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ..checks import check_ndim, check_positive_int
from ..registry import operator_module, registry
from .functional import OPERATOR, ms_deform_attn
from .inputs import SpatialShapes, shapes_as_tensor

__all__ = ["MSDeformAttn"]


@operator_module(OPERATOR)
class MSDeformAttn(nn.Module):
    """Multi-scale deformable attention, parameter for parameter as in Deformable DETR.

    Each query predicts, per head, level and point, a sampling offset around its reference
    point and an attention weight (softmax over the levels and points of its head); the
    output is the weighted sum of the bilinearly sampled, projected values.

    Args:
        d_model: channels C of queries and values; must divide by ``n_heads``.
        n_levels: feature levels L.
        n_heads: attention heads M.
        n_points: sampling points P per head and level.
        impl: implementation of the functional core (``"auto"``, ``"reference"``,
            ``"torch"``, ``"triton"``, ...); read once here, swapped by building another
            module and loading the same ``state_dict``.
    """

    def __init__(
        self,
        d_model: int = 256,
        n_levels: int = 4,
        n_heads: int = 8,
        n_points: int = 4,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        sizes = {"d_model": d_model, "n_levels": n_levels, "n_heads": n_heads, "n_points": n_points}
        for name, v in sizes.items():
            check_positive_int(name, v)
        if d_model % n_heads != 0:
            raise ValueError(f"d_model must be divisible by n_heads, got d_model={d_model} and n_heads={n_heads}")
        if impl != "auto":
            registry.implementation("deformable", impl)  # unknown names fail here, not in forward
        self.d_model = d_model
        self.n_levels = n_levels
        self.n_heads = n_heads
        self.n_points = n_points
        self.impl = impl

        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Offsets start at zero weight with a bias that spreads each head's points along
        # its own direction (angle 2*pi*h/M, scaled so the larger of |x|, |y| is 1), the
        # i-th point i+1 pixels out: a dilated, rotated ring of samples at every level.
        nn.init.constant_(self.sampling_offsets.weight, 0.0)
        thetas = torch.arange(self.n_heads, dtype=torch.float32) * (2.0 * math.pi / self.n_heads)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        grid = grid.view(self.n_heads, 1, 1, 2).repeat(1, self.n_levels, self.n_points, 1)
        grid = grid * torch.arange(1, self.n_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.view(-1))
        # zero weight and bias: uniform attention over all levels and points at the start
        nn.init.constant_(self.attention_weights.weight, 0.0)
        nn.init.constant_(self.attention_weights.bias, 0.0)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.constant_(self.value_proj.bias, 0.0)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.constant_(self.output_proj.bias, 0.0)

    def extra_repr(self) -> str:
        return (
            f"d_model={self.d_model}, n_levels={self.n_levels}, n_heads={self.n_heads}, "
            f"n_points={self.n_points}, impl={self.impl!r}"
        )

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        input_flatten: torch.Tensor,
        input_spatial_shapes: SpatialShapes,
        input_level_start_index: torch.Tensor | None,
        input_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """
        Args:
            query: ``(N, Len_q, C)``.
            reference_points: ``(N, Len_q, L, 2)`` as (x, y) in [0, 1], (0, 0) top-left,
                (1, 1) bottom-right, padding included; or ``(N, Len_q, L, 4)`` as
                (x, y, w, h) reference boxes.
            input_flatten: ``(N, Len_in, C)`` with Len_in = sum of H_l * W_l.
            input_spatial_shapes: ``(L, 2)`` integer tensor or list of (H, W) per level.
            input_level_start_index: ``(L,)``, or None (computed).
            input_padding_mask: ``(N, Len_in)`` bool, True for padding tokens.

        Returns:
            ``(N, Len_q, C)``.
        """
        check_ndim("query", query, 3, "(N, Len_q, C)")
        check_ndim("input_flatten", input_flatten, 3, "(N, Len_in, C)")
        check_ndim("reference_points", reference_points, 4, "(N, Len_q, n_levels, 2 or 4)")
        N, Len_q, C = query.shape
        _, Len_in, _ = input_flatten.shape
        if C != self.d_model or input_flatten.shape[2] != self.d_model or input_flatten.shape[0] != N:
            raise ValueError(
                f"query (N, Len_q, C) and input_flatten (N, Len_in, C) need C = d_model = "
                f"{self.d_model} and one N, got {tuple(query.shape)} and {tuple(input_flatten.shape)}"
            )
        if reference_points.shape[:3] != (N, Len_q, self.n_levels) or reference_points.shape[3] not in (2, 4):
            raise ValueError(
                f"reference_points must have shape (N, Len_q, n_levels, 2 or 4) = "
                f"({N}, {Len_q}, {self.n_levels}, 2 or 4), got {tuple(reference_points.shape)}"
            )
        if isinstance(input_spatial_shapes, torch.Tensor):
            if input_spatial_shapes.dim() != 2 or input_spatial_shapes.shape[1] != 2:
                raise ValueError(
                    "input_spatial_shapes must be an (L, 2) integer tensor of (H, W) per level, "
                    f"got shape {tuple(input_spatial_shapes.shape)}"
                )
        elif isinstance(input_spatial_shapes, (str, bytes)) or not isinstance(input_spatial_shapes, Sequence):
            raise ValueError(
                "input_spatial_shapes must be an (L, 2) integer tensor or a list of (H, W) pairs, "
                f"got {input_spatial_shapes!r}"
            )
        n_given = len(input_spatial_shapes)
        if n_given != self.n_levels:
            raise ValueError(
                f"input_spatial_shapes has {n_given} levels but this module was built with n_levels={self.n_levels}"
            )

        value = self.value_proj(input_flatten)
        if input_padding_mask is not None:
            if input_padding_mask.shape != (N, Len_in) or input_padding_mask.dtype != torch.bool:
                raise ValueError(
                    f"input_padding_mask must be a bool tensor of shape (N, Len_in) = "
                    f"({N}, {Len_in}), got {input_padding_mask.dtype} {tuple(input_padding_mask.shape)}"
                )
            value = value.masked_fill(input_padding_mask[..., None], 0.0)
        value = value.view(N, Len_in, self.n_heads, self.d_model // self.n_heads)
        M, L, P = self.n_heads, self.n_levels, self.n_points
        sampling_offsets = self.sampling_offsets(query).view(N, Len_q, M, L, P, 2)
        attention_weights = self.attention_weights(query).view(N, Len_q, M, L * P)
        attention_weights = F.softmax(attention_weights, -1).view(N, Len_q, M, L, P)
        # (N, Len_q, M, L, P, 2)
        if reference_points.shape[-1] == 2:
            # offsets are in pixels of each level: normalise by (W, H)
            shapes = shapes_as_tensor(input_spatial_shapes, query.device)
            offset_normalizer = torch.stack([shapes[..., 1], shapes[..., 0]], -1)
            sampling_locations = (
                reference_points[:, :, None, :, None, :]
                + sampling_offsets / offset_normalizer[None, None, None, :, None, :]
            )
        else:
            # offsets are in units of the box: half its size, shared by the n_points
            sampling_locations = (
                reference_points[:, :, None, :, None, :2]
                + sampling_offsets / P * reference_points[:, :, None, :, None, 2:] * 0.5
            )
        output = ms_deform_attn(
            value,
            input_spatial_shapes,
            input_level_start_index,
            sampling_locations,
            attention_weights,
            impl=self.impl,
        )
        return self.output_proj(output)
