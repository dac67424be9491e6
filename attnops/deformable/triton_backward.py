"""The Triton backward kernel of multi-scale deformable attention and its launcher (layout,
blocking and precision: :mod:`.triton_common`).

Backward. One program per (query block, head, batch) again, recomputing the four corner
values: the gradients of locations and attention weights belong to exactly one program and
are written directly (no atomics). ``grad_value`` is a scatter (a value row receives from
every sample that touches it), done one of two ways:

* ``deterministic=False``: float atomics (float32, float64 for float64 inputs) into a zeroed
  buffer, cast to value's dtype at the end. Fast; the summation order varies run to run.
* ``deterministic=True``: **64-bit fixed point**. Every contribution ``c`` (computed in
  float32/float64 as above) is scaled by a power of two ``2**k`` and truncated to int64,
  and the int64s are added with integer atomics into a zeroed int64 buffer, then converted
  once to value's dtype. Integer addition is associative, so the sum is the same bit
  pattern whatever the order: bitwise reproducible, one pass, no sort (the price: 8-byte
  scalar atomics where the float path issues 4-wide float atomics, and an int64 buffer of
  value's size). ``k`` comes from a bound computed on the device (no sync):
  ``|grad_value| <= T = max|grad_out| * max_{b,m} sum_{q,l,p} |attention_weights|`` (a
  point's bilinear weights sum to one), and ``2**k`` is chosen so ``T * 2**k <= 2**61``:
  no overflow. Each contribution loses less than one quantum ``2**-k`` (about
  ``T * 2**-61``) to truncation, so an element small next to ``T`` still keeps about
  ``60 - log2(T / |element|)`` bits, far below float32 rounding in practice. Non-finite
  gradients make all of ``grad_value`` NaN.
"""

from __future__ import annotations

import math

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
    backward_config,
)

__all__ = ["fixed_point_scale", "ms_deform_attn_backward_triton"]


@triton.jit(do_not_specialize=_SIZES)
def _ms_deform_attn_bwd_kernel(
    value_ptr,
    shapes_ptr,
    loc_ptr,
    attn_ptr,
    grad_out_ptr,
    grad_value_ptr,  # float accumulator, or int64 fixed point when FIXED_POINT
    grad_loc_ptr,
    grad_attn_ptr,
    scale_ptr,  # fixed-point scale (compute dtype), read only when FIXED_POINT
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
    FIXED_POINT: tl.constexpr,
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
    grad_loc_base = grad_loc_ptr + first * (2 * LP)
    grad_attn_base = grad_attn_ptr + first * LP
    row_stride = M * D
    row0 = (b * S * M + m) * D
    value_base = value_ptr + row0
    grad_value_base = grad_value_ptr + row0
    if FIXED_POINT:
        scale = tl.load(scale_ptr)

    g = tl.load(
        grad_out_ptr + first * D + (lrow[:, None] * D + d[None, :]),
        mask=q_mask[:, None] & d_mask[None, :],
        other=0.0,
        eviction_policy="evict_first",
    )
    g3 = g.to(cdt)[:, None, :]  # [BQ, 1, BD]

    start = tl.zeros([], dtype=idt)  # first row of level l in S
    for lvl in range(L):
        h = tl.load(shapes_ptr + 2 * lvl).to(idt)
        w = tl.load(shapes_ptr + 2 * lvl + 1).to(idt)
        for p0 in range(0, P, BLOCK_P):
            sample, valid, a, fx, fy, s00, m00, m01, m10, m11, w00, w01, w10, w11 = _chunk_samples(
                loc_base, attn_base, lrow, q_mask, lvl, p0, P, LP, h, w, start, BLOCK_P, cdt, idt
            )
            o00 = (s00 * row_stride)[:, :, None] + d3
            o01 = o00 + row_stride
            o10 = ((s00 + w) * row_stride)[:, :, None] + d3
            o11 = o10 + row_stride
            mask00 = m00[:, :, None] & d_mask3
            mask01 = m01[:, :, None] & d_mask3
            mask10 = m10[:, :, None] & d_mask3
            mask11 = m11[:, :, None] & d_mask3
            v00 = tl.load(value_base + o00, mask=mask00, other=0.0).to(cdt)
            v01 = tl.load(value_base + o01, mask=mask01, other=0.0).to(cdt)
            v10 = tl.load(value_base + o10, mask=mask10, other=0.0).to(cdt)
            v11 = tl.load(value_base + o11, mask=mask11, other=0.0).to(cdt)
            # <grad_out row, corner row> per sample: everything else follows from these four
            d00 = tl.sum(g3 * v00, axis=2)
            d01 = tl.sum(g3 * v01, axis=2)
            d10 = tl.sum(g3 * v10, axis=2)
            d11 = tl.sum(g3 * v11, axis=2)
            grad_a = w00 * d00 + w01 * d01 + w10 * d10 + w11 * d11
            # d sample / d px = (1-fy)(v01 - v00) + fy (v11 - v10), d px / d x = W; same for y
            grad_x = a * w.to(cdt) * ((1.0 - fy) * (d01 - d00) + fy * (d11 - d10))
            grad_y = a * h.to(cdt) * ((1.0 - fx) * (d10 - d00) + fx * (d11 - d01))
            tl.store(grad_attn_base + sample, grad_a.to(grad_attn_ptr.dtype.element_ty), mask=valid)
            tl.store(grad_loc_base + 2 * sample, grad_x.to(grad_loc_ptr.dtype.element_ty), mask=valid)
            tl.store(grad_loc_base + 2 * sample + 1, grad_y.to(grad_loc_ptr.dtype.element_ty), mask=valid)
            # grad_value[corner row] += a * w_corner * grad_out row
            c00 = (a * w00)[:, :, None] * g3
            c01 = (a * w01)[:, :, None] * g3
            c10 = (a * w10)[:, :, None] * g3
            c11 = (a * w11)[:, :, None] * g3
            if FIXED_POINT:
                # truncation to int64 is deterministic; integer addition is order independent
                tl.atomic_add(grad_value_base + o00, (c00 * scale).to(tl.int64), mask=mask00, sem="relaxed")
                tl.atomic_add(grad_value_base + o01, (c01 * scale).to(tl.int64), mask=mask01, sem="relaxed")
                tl.atomic_add(grad_value_base + o10, (c10 * scale).to(tl.int64), mask=mask10, sem="relaxed")
                tl.atomic_add(grad_value_base + o11, (c11 * scale).to(tl.int64), mask=mask11, sem="relaxed")
            else:
                tl.atomic_add(grad_value_base + o00, c00, mask=mask00, sem="relaxed")
                tl.atomic_add(grad_value_base + o01, c01, mask=mask01, sem="relaxed")
                tl.atomic_add(grad_value_base + o10, c10, mask=mask10, sem="relaxed")
                tl.atomic_add(grad_value_base + o11, c11, mask=mask11, sem="relaxed")
        start += h * w


@triton.jit
def _fixed_point_to_float_kernel(fixed_ptr, out_ptr, inv_scale_ptr, N, BLOCK: tl.constexpr, USE_INT64: tl.constexpr):
    pid = tl.program_id(0)
    if USE_INT64:
        offsets = pid.to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    else:
        offsets = pid * BLOCK + tl.arange(0, BLOCK)
    mask = offsets < N
    fixed = tl.load(fixed_ptr + offsets, mask=mask, other=0)
    inv_scale = tl.load(inv_scale_ptr)  # float64, a power of two: the product is exact
    out = (fixed.to(tl.float64) * inv_scale).to(out_ptr.dtype.element_ty)
    tl.store(out_ptr + offsets, out, mask=mask)


#: launches _ms_deform_attn_bwd_kernel without JITFunction.run's per-call binding (attnops.triton_launch)
_ms_deform_attn_bwd_launch = CachedKernel(_ms_deform_attn_bwd_kernel)


def fixed_point_scale(
    grad_out: torch.Tensor, attention_weights: torch.Tensor, compute_dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale in ``compute_dtype``, 1 / scale in float64), powers of two, on the device.

    ``T = max|grad_out| * max over (b, m) of sum over (q, l, p) of |attention_weights|``
    bounds every element of grad_value (the bilinear weights of a point sum to one); the scale
    maps T to at most 2**61. Non-finite T gives a NaN scale (grad_value becomes NaN).
    """
    # one pass each, no |x| temporaries: max|g| is exact in any dtype, the sums are float64
    g_max = torch.linalg.vector_norm(grad_out.detach(), ord=math.inf).to(torch.float64)
    a_mass = torch.linalg.vector_norm(attention_weights.detach(), ord=1, dim=(1, 3, 4), dtype=torch.float64).amax()
    bound = g_max * a_mass * (1.0 + 2.0**-10)
    # 2**k must be a normal number of the compute dtype: k in [-126, 120] for float32
    # (a float32 bound above 2**187 is out of range), [-959, 1021] for float64
    low, high = (-960.0, 1020.0) if compute_dtype == torch.float64 else (-59.0, 187.0)
    exponent = torch.ceil(torch.log2(bound)).clamp(low, high)
    scale = torch.exp2(61.0 - exponent)
    scale = torch.where(torch.isfinite(bound), scale, torch.full_like(scale, math.nan))
    return scale.to(compute_dtype).reshape(1), (1.0 / scale).reshape(1)


def ms_deform_attn_backward_triton(
    grad_output: torch.Tensor,
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    *,
    deterministic: bool,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    config: KernelConfig | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Backward: (grad_value, grad_sampling_locations, grad_attention_weights).

    ``grad_output`` is ``(B, Q, M * D)``. Each gradient has its input's shape and dtype.
    ``deterministic=True`` sums grad_value in 64-bit fixed point (bitwise reproducible),
    else with float atomics. ``out`` (optional) are the three result tensors to write into.
    """
    B, S, M, D = value.shape
    Q, L, P = sampling_locations.shape[1], sampling_locations.shape[3], sampling_locations.shape[4]
    value = value.contiguous()
    shapes = spatial_shapes.contiguous()
    loc = sampling_locations.contiguous()
    attn = attention_weights.contiguous()
    grad_output = grad_output.contiguous()
    if out is None:
        grad_value = torch.empty_like(value)
        grad_loc = torch.empty_like(loc)
        grad_attn = torch.empty_like(attn)
    else:
        grad_value, grad_loc, grad_attn = out
    if grad_loc.numel() == 0 or grad_value.numel() == 0:
        return grad_value.zero_(), grad_loc.zero_(), grad_attn.zero_()

    is_f64 = _compute_is_f64(value, loc, attn, grad_output)
    compute_dtype = torch.float64 if is_f64 else torch.float32
    use_int64 = _use_int64(value, loc, grad_output)
    if deterministic:
        accumulator = torch.zeros(value.shape, dtype=torch.int64, device=value.device)
        scale, inv_scale = fixed_point_scale(grad_output, attn, compute_dtype)
    else:
        if grad_value.dtype == compute_dtype:
            accumulator = grad_value.zero_()
        else:
            accumulator = torch.zeros(value.shape, dtype=compute_dtype, device=value.device)
        scale = inv_scale = accumulator  # unused by the kernel

    cfg = config or backward_config(Q, P, D)
    n_qblocks = -(-Q // cfg.block_q)  # integer ceil: triton.cdiv is a slower ConstexprFunction call
    grid = (n_qblocks * M * B,)
    _ms_deform_attn_bwd_launch[grid](
        value,
        shapes,
        loc,
        attn,
        grad_output,
        accumulator,
        grad_loc,
        grad_attn,
        scale,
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
        USE_INT64=use_int64,
        IS_F64=is_f64,
        FIXED_POINT=deterministic,
        num_warps=cfg.num_warps,
    )
    if deterministic:
        n = value.numel()
        block = 2048
        _fixed_point_to_float_kernel[(triton.cdiv(n, block),)](
            accumulator,
            grad_value,
            inv_scale,
            n,
            BLOCK=block,
            USE_INT64=_use_int64(value),
            num_warps=4,
        )
    elif accumulator is not grad_value:
        grad_value.copy_(accumulator)
    return grad_value, grad_loc, grad_attn
