"""The Triton forward kernel of multi-scale deformable attention and its launcher (layout,
blocking and precision: :mod:`.triton_common`)."""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ..triton_launch import CachedKernel
from .triton_common import (
    _SIZES,
    KernelConfig,
    _chunk_samples,
    _compute_is_f64,
    _pow2,
    _program_setup,
    _use_int64,
    forward_config,
)

__all__ = ["ms_deform_attn_forward_triton"]


@triton.jit(do_not_specialize=_SIZES)
def _ms_deform_attn_fwd_kernel(
    value_ptr,
    shapes_ptr,
    loc_ptr,
    attn_ptr,
    out_ptr,
    S,
    Q,
    M,
    L,
    P,
    LP,
    n_qblocks,
    D: tl.constexpr,
    BLOCK_Q: tl.constexpr,
    BLOCK_P: tl.constexpr,
    BLOCK_D: tl.constexpr,
    USE_INT64: tl.constexpr,
    IS_F64: tl.constexpr,
):
    q, m, b, zero, first = _program_setup(n_qblocks, Q, M, BLOCK_Q, USE_INT64, IS_F64, BLOCK_D)
    cdt = zero.dtype
    idt = q.dtype
    q_mask = q < Q
    d = tl.arange(0, BLOCK_D)
    d_mask = d < D
    d3 = d[None, None, :]
    d_mask3 = d_mask[None, None, :]
    lrow = tl.arange(0, BLOCK_Q) * M  # [BQ] (b, q, m) row of each query, from the program's first
    loc_base = loc_ptr + first * (2 * LP)
    attn_base = attn_ptr + first * LP
    row_stride = M * D  # elements between value rows s and s + 1
    value_base = value_ptr + (b * S * M + m) * D  # row (b, 0, m)
    # the [BQ, BP, BD] products are summed over BP once, after the loop (no per-chunk
    # cross-thread reduction)
    acc = zero[:, None, :] + tl.zeros([1, BLOCK_P, 1], dtype=cdt)

    start = tl.zeros([], dtype=idt)  # first row of level l in S
    for lvl in range(L):
        h = tl.load(shapes_ptr + 2 * lvl).to(idt)
        w = tl.load(shapes_ptr + 2 * lvl + 1).to(idt)
        for p0 in range(0, P, BLOCK_P):
            _, _, a, fx, fy, s00, m00, m01, m10, m11, _, _, _, _ = _chunk_samples(
                loc_base, attn_base, lrow, q_mask, lvl, p0, P, LP, h, w, start, BLOCK_P, cdt, idt
            )
            # attention weight times the bilinear weights, in six products instead of eight
            a0 = a * (1.0 - fy)
            a1 = a * fy
            w00 = (a0 * (1.0 - fx))[:, :, None]
            w01 = (a0 * fx)[:, :, None]
            w10 = (a1 * (1.0 - fx))[:, :, None]
            w11 = (a1 * fx)[:, :, None]
            o00 = (s00 * row_stride)[:, :, None] + d3
            o10 = ((s00 + w) * row_stride)[:, :, None] + d3
            v00 = tl.load(value_base + o00, mask=m00[:, :, None] & d_mask3, other=0.0)
            v01 = tl.load(value_base + o00 + row_stride, mask=m01[:, :, None] & d_mask3, other=0.0)
            v10 = tl.load(value_base + o10, mask=m10[:, :, None] & d_mask3, other=0.0)
            v11 = tl.load(value_base + o10 + row_stride, mask=m11[:, :, None] & d_mask3, other=0.0)
            # one fused multiply-add per corner and channel, straight into the accumulator
            acc += w00 * v00.to(cdt)
            acc += w01 * v01.to(cdt)
            acc += w10 * v10.to(cdt)
            acc += w11 * v11.to(cdt)
        start += h * w

    tl.store(
        out_ptr + first * D + (lrow[:, None] * D + d[None, :]),
        tl.sum(acc, axis=1).to(out_ptr.dtype.element_ty),
        mask=q_mask[:, None] & d_mask[None, :],
    )


#: launches _ms_deform_attn_fwd_kernel without JITFunction.run's per-call binding (attnops.triton_launch)
_ms_deform_attn_fwd_launch = CachedKernel(_ms_deform_attn_fwd_kernel)


def ms_deform_attn_forward_triton(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    *,
    out: torch.Tensor | None = None,
    config: KernelConfig | None = None,
) -> torch.Tensor:
    """Forward: ``(B, Q, M * D)`` in value's dtype. Inputs are validated by the caller.

    ``spatial_shapes`` is an ``(L, 2)`` integer tensor on value's device. ``out`` (optional)
    is a ``(B, Q, M * D)`` contiguous tensor of value's dtype that every element is written to.
    """
    B, S, M, D = value.shape
    Q, L, P = sampling_locations.shape[1], sampling_locations.shape[3], sampling_locations.shape[4]
    value = value.contiguous()
    shapes = spatial_shapes.contiguous()
    loc = sampling_locations.contiguous()
    attn = attention_weights.contiguous()
    if out is None:
        out = torch.empty(B, Q, M * D, dtype=value.dtype, device=value.device)
    if out.numel() == 0:
        return out
    if L * P == 0:
        return out.zero_()
    cfg = config or forward_config(Q, P, D, value.dtype)
    n_qblocks = -(-Q // cfg.block_q)  # integer ceil: triton.cdiv is a slower ConstexprFunction call
    grid = (n_qblocks * M * B,)
    _ms_deform_attn_fwd_launch[grid](
        value,
        shapes,
        loc,
        attn,
        out,
        S,
        Q,
        M,
        L,
        P,
        L * P,
        n_qblocks,
        D=D,
        BLOCK_Q=cfg.block_q,
        BLOCK_P=cfg.block_p,
        BLOCK_D=_pow2(D),
        USE_INT64=_use_int64(value, loc, out),
        IS_F64=_compute_is_f64(value, loc, attn),
        num_warps=cfg.num_warps,
    )
    return out
