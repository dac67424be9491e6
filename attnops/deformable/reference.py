"""Reference multi-scale deformable attention: Deformable DETR's ``ms_deform_attn_core_pytorch``.

One ``grid_sample`` per level (bilinear, zero padding, ``align_corners=False``), then a
weighted sum over levels and points, written as a matrix product so that ``FlopCounterMode``
counts it (``grid_sample`` is counted by the formula :mod:`attnops.flops` registers). Written
to be read; it is the ground truth the other implementations are tested against.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..registry import implementation
from .inputs import SpatialShapes, shapes_as_list

__all__ = ["TOLERANCES", "ms_deform_attn_reference", "near_bilinear_kink"]


#: (atol, rtol) against the float64 reference per value dtype. float16/bfloat16 are computed in
#: that dtype (grid_sample and the weighted sum round every step), so the error is a few units
#: in the last place of the output's magnitude (|out| up to ~4 for unit-variance values): about
#: 1e-2 in float16 and 8e-2 in bfloat16 at the tests' 16x16 map, 8 heads of 32, 2 points.
TOLERANCES = {
    torch.float64: (1e-10, 1e-8),
    torch.float32: (1e-5, 1e-4),
    torch.float16: (2e-2, 2e-2),
    torch.bfloat16: (1.2e-1, 5e-2),
}


@implementation(
    "deformable",
    "reference",
    priority={"cpu": 0, "cuda": 0},
    tolerances=TOLERANCES,
    description="grid_sample per level (Deformable DETR's ms_deform_attn_core_pytorch); the ground truth",
)
def ms_deform_attn_reference(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    level_start_index: torch.Tensor | None,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Multi-scale deformable attention, the ``grid_sample`` formulation.

    Args:
        value: ``(B, S, M, D)``, S = sum of H_l * W_l, levels stacked row-major in order.
        spatial_shapes: ``(L, 2)`` integer tensor or list of (H, W) per level.
        level_start_index: ``(L,)``; unused, the levels are split by their sizes.
        sampling_locations: ``(B, Q, M, L, P, 2)``, (x, y) in [0, 1]; (0, 0) is the top-left
            corner of the top-left pixel, so pixel centres sit at (i + 0.5) / W.
        attention_weights: ``(B, Q, M, L, P)``.

    Returns:
        ``(B, Q, M * D)`` in ``value``'s dtype. If the locations or weights have a wider
        dtype (fp32 locations with a bf16 value), the sum is computed in the wider dtype.
    """
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    shapes = shapes_as_list(spatial_shapes)  # a CUDA tensor is read back here (a sync)
    compute = torch.promote_types(torch.promote_types(value.dtype, sampling_locations.dtype), attention_weights.dtype)
    # computed in `compute` whatever autocast would pick for grid_sample and the matmul; the
    # result has value's dtype, as every implementation's (the rule of ms_deform_attn)
    with torch.autocast(value.device.type, enabled=False):
        # (B, S, M, D) -> (B, M, D, S) -> (B*M, D, S), split into the levels' (B*M, D, H*W)
        value_per_level = (
            value.to(compute).permute(0, 2, 3, 1).reshape(B * M, D, S).split([h * w for h, w in shapes], -1)
        )
        # grid_sample wants [-1, 1]; clamped into [-3, 3], still outside the map, so that a ±inf
        # location samples zero padding (grid_sample would give NaN); NaN stays NaN
        grids = (2 * sampling_locations.to(compute) - 1).clamp(-3, 3)
        samples = []
        for level, (h, w) in enumerate(shapes):
            # (B*M, D, H*W) -> (B*M, D, H, W); contiguous: on a strided view (a slice of the
            # tokens) the CPU grid_sample reads garbage in float16/bfloat16 (PyTorch 2.13)
            v = value_per_level[level].unflatten(-1, (h, w)).contiguous()
            # (B, Q, M, P, 2) -> (B, M, Q, P, 2) -> (B*M, Q, P, 2)
            g = grids[:, :, :, level].transpose(1, 2).flatten(0, 1)
            # (B*M, D, Q, P)
            samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
        # (B*M, D, Q, L, P) -> (B*M, D, Q, L*P) -> (B*M, Q, D, L*P)
        stacked = torch.stack(samples, dim=-2).flatten(-2).transpose(1, 2)
        # (B, Q, M, L, P) -> (B, M, Q, L, P) -> (B*M, Q, L*P, 1)
        weights = attention_weights.to(compute).transpose(1, 2).reshape(B * M, Q, L * P, 1)
        # the weighted sum over levels and points as a matrix product, (B*M, Q, D, 1): the same
        # sum, and FlopCounterMode counts it (1 multiply-add per sample and channel; with
        # grid_sample's 4, which attnops.flops registers, the 5 of attnops.flops' formula)
        out = torch.matmul(stacked, weights)
    # (B*M, Q, D, 1) -> (B, M, Q, D) -> (B, Q, M, D) -> (B, Q, M*D)
    return out.view(B, M, Q, D).transpose(1, 2).reshape(B, Q, M * D).to(value.dtype)


def near_bilinear_kink(
    sampling_locations: torch.Tensor, spatial_shapes: SpatialShapes, eps: float = 1e-3
) -> torch.Tensor:
    """Samples whose pixel coordinate lies within ``eps`` pixels of an integer: ``(B, Q, M, L, P)`` bool.

    Bilinear interpolation is piecewise linear between pixel centres, so its derivative with
    respect to the location jumps where ``x * W - 0.5`` (or ``y * H - 0.5``) crosses an integer.
    Two correct implementations that round ``x * W`` differently (float32 against float64) can
    land on opposite sides there and give location gradients that differ by O(|value| * W) for
    that sample; comparisons of the location gradient across precisions leave these out.
    """
    pairs = shapes_as_list(spatial_shapes)
    if sampling_locations.dim() != 6 or sampling_locations.shape[-1] != 2 or sampling_locations.shape[3] != len(pairs):
        raise ValueError(
            f"sampling_locations must be (B, Q, M, L, P, 2) with L = {len(pairs)} levels, "
            f"got shape {tuple(sampling_locations.shape)}"
        )
    shapes = torch.tensor(pairs, dtype=torch.float64, device=sampling_locations.device)
    size = shapes.flip(-1).view(1, 1, 1, -1, 1, 2)  # (W, H) per level, matching (x, y)
    pixel = sampling_locations.to(torch.float64) * size - 0.5
    return ((pixel - pixel.round()).abs() < eps).any(-1)
