"""FLOP formulas for the custom operators (the counts ``FlopCounterMode`` reports).

Convention, as ``torch.utils.flop_counter`` uses for matmul and convolution: one
multiply-add (MAC) is 2 FLOPs; only work proportional to the channel dimension is counted
(per-point scalar arithmetic such as coordinates and bilinear weights is O(1/D) of it and
left out, as elementwise ops are); the backward of a MAC ``y += u * v`` is two MACs
(``du += g * v`` and ``dv += g * u``), so a backward pass counts twice its forward.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.utils import flop_counter

__all__ = [
    "GRID_SAMPLE_MACS_PER_SAMPLE_CHANNEL",
    "MS_DEFORM_ATTN_MACS_PER_POINT_CHANNEL",
    "grid_sample_flops",
    "ms_deform_attn_flops",
    "register_grid_sample_flop_formulas",
    "register_sdpa_cpu_flop_formulas",
    "shifted_window_attention_flops",
]

#: Forward MACs per (sampling point, channel): bilinear interpolation of the four corners
#: (4 MACs) + weighting the interpolated value by the attention weight (1 MAC).
MS_DEFORM_ATTN_MACS_PER_POINT_CHANNEL = 5


def ms_deform_attn_flops(B: int, Q: int, M: int, L: int, P: int, D: int, backward: bool = False) -> int:
    """FLOPs of multi-scale deformable attention, forward or backward.

    Args:
        B, Q, M, L, P, D: batch, queries, heads, levels, points per level, channels per head.
        backward: count the backward pass (gradients of value, sampling locations and
            attention weights) instead of the forward.

    Returns:
        forward ``10 * B*Q*M*L*P*D`` (5 MACs per point and channel), backward twice that,
        ``20 * B*Q*M*L*P*D``.
    """
    macs = B * Q * M * L * P * D * MS_DEFORM_ATTN_MACS_PER_POINT_CHANNEL
    return 2 * macs * (2 if backward else 1)


def shifted_window_attention_flops(
    B: int, heads: int, H: int, W: int, d: int, window_size: int, backward: bool = False
) -> int:
    """FLOPs of shifted-window attention, forward or backward.

    Counted as ``FlopCounterMode`` counts the ``"sdpa"`` implementation: the map padded to
    whole windows, ``nW = ceil(H/w) * ceil(W/w)`` windows of ``N = w*w`` tokens, each a dense
    attention (``Q Kᵀ`` and ``P V``, ``2 * N*N*d`` MACs) per image and head; masks, bias and
    softmax are not counted. The backward counts its four products (dV, dP, dQ, dK), twice
    the forward; a fused backward's recomputation of the scores is not counted.

    Returns:
        forward ``4 * B*heads*nW*N*N*d``, backward ``8 * B*heads*nW*N*N*d``.
    """
    w = window_size
    windows = -(-H // w) * -(-W // w)
    macs = B * heads * windows * (w * w) ** 2 * d * 2
    return 2 * macs * (2 if backward else 1)


#: Multiply-adds per output sample and channel of 2-D ``grid_sample`` by interpolation mode
#: (aten's ``interpolation_mode``: 0 bilinear, 1 nearest, 2 bicubic): the 4 (16) corner taps
#: weighted and summed; nearest copies one value.
GRID_SAMPLE_MACS_PER_SAMPLE_CHANNEL = {0: 4, 1: 0, 2: 16}


def grid_sample_flops(
    input_shape: Sequence[int], grid_shape: Sequence[int], interpolation_mode: int, backward_outputs: int = 0
) -> int:
    """FLOPs of 2-D ``grid_sample`` (``aten.grid_sampler_2d``), forward or backward.

    Forward: ``2 * macs * N * C * H_out * W_out`` with ``macs`` from
    :data:`GRID_SAMPLE_MACS_PER_SAMPLE_CHANNEL`. Backward (``backward_outputs`` = how many of
    grad_input and grad_grid are computed): each is one such pass (grad_input scatters every tap,
    grad_grid takes a dot product per tap; nearest has neither), so both twice the forward.
    """
    N, C = input_shape[0], input_shape[1]
    H_out, W_out = grid_shape[1], grid_shape[2]
    flops = 2 * GRID_SAMPLE_MACS_PER_SAMPLE_CHANNEL.get(int(interpolation_mode), 0) * N * C * H_out * W_out
    return flops * backward_outputs if backward_outputs else flops


def register_grid_sample_flop_formulas() -> None:
    """Teach ``FlopCounterMode`` 2-D ``grid_sample`` (which it counts as 0).

    Why a formula on aten's op rather than another path for the deformable reference: the
    reference is ``grid_sample``, and counting what it runs is the honest count; with its
    weighted sum written as a matrix product (counted by PyTorch's own formula) its total is
    :func:`ms_deform_attn_flops`, forward and backward. Any other ``grid_sample`` a user counts
    gets the same convention (multiply-adds proportional to the channels). Called once when
    attnops is imported; a torch that already has a formula is left alone.
    """
    aten = torch.ops.aten
    if aten.grid_sampler_2d not in flop_counter.flop_registry:
        flop_counter.register_flop_formula(aten.grid_sampler_2d)(_grid_sample_forward_flops)
    if aten.grid_sampler_2d_backward not in flop_counter.flop_registry:
        flop_counter.register_flop_formula(aten.grid_sampler_2d_backward)(_grid_sample_backward_flops)


def _grid_sample_forward_flops(input_shape, grid_shape, interpolation_mode, *args, out_shape=None, **kwargs) -> int:
    return grid_sample_flops(input_shape, grid_shape, interpolation_mode)


def _grid_sample_backward_flops(
    grad_shape, input_shape, grid_shape, interpolation_mode, padding_mode, align_corners, output_mask,
    *args, out_shape=None, **kwargs,
) -> int:  # fmt: skip
    return grid_sample_flops(input_shape, grid_shape, interpolation_mode, backward_outputs=sum(map(bool, output_mask)))


def register_sdpa_cpu_flop_formulas() -> None:
    """Teach ``FlopCounterMode`` the CPU flash-attention kernels behind SDPA.

    PyTorch counts SDPA's CUDA kernels but has no formula for
    ``aten._scaled_dot_product_flash_attention_for_cpu`` (and its backward), so every
    SDPA-based operator counted 0 FLOPs on the CPU. Their leading arguments match the CUDA
    kernels', so PyTorch's own ``sdpa_flop_count`` formulas apply. Called once when attnops is
    imported; a torch that already has them is left alone.
    """
    aten = torch.ops.aten
    pairs = (
        ("_scaled_dot_product_flash_attention_for_cpu", _sdpa_cpu_forward_flops),
        ("_scaled_dot_product_flash_attention_for_cpu_backward", _sdpa_cpu_backward_flops),
    )
    for name, formula in pairs:
        target = getattr(aten, name, None)
        if target is not None and target not in flop_counter.flop_registry:
            flop_counter.register_flop_formula(target)(formula)


def _sdpa_cpu_forward_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    return flop_counter.sdpa_flop_count(query_shape, key_shape, value_shape)


def _sdpa_cpu_backward_flops(
    grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs
) -> int:
    return flop_counter.sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape)


register_sdpa_cpu_flop_formulas()
register_grid_sample_flop_formulas()
