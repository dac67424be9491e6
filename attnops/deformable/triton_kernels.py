"""Triton kernels for multi-scale deformable attention: forward and backward.

Tensor layout (every tensor contiguous; the launchers make it so)::

    value               (B, S, M, D)        rows of D channels, one per (b, s, head)
    spatial_shapes      (L, 2) integer      (H_l, W_l); level offsets are derived from it
    sampling_locations  (B, Q, M, L, P, 2)  (x, y) in [0, 1]
    attention_weights   (B, Q, M, L, P)
    output / grad_out   (B, Q, M * D)

Semantics are the reference's (``grid_sample``, bilinear, zero padding,
``align_corners=False``): pixel coordinates are ``x * W - 0.5`` and ``y * H - 0.5``; each
of the four bilinear corners is read only where it lies inside its level (bounds tested in
floating point, so huge coordinates can't overflow an index), so points outside [0, 1] read
zeros and get zero gradients from the missing corners. A NaN or infinite location gives NaN,
as in the reference.

Blocking. One program per (query block, head, batch): a 1-D grid of
``cdiv(Q, BLOCK_Q) * M * B`` programs (folded into axis 0 so no grid dimension limit applies).
A program owns BLOCK_Q consecutive queries of one head and walks the levels, and within each
level its P points in chunks of BLOCK_P, so a level's height, width and first row are
scalars and the working tile is ``[BLOCK_Q, BLOCK_P, BLOCK_D]`` with the head dim innermost:
every gather reads whole D-contiguous rows of ``value`` (coalesced, vectorised over D), and
BLOCK_Q * BLOCK_P * 4 independent row gathers are in flight at once. The forward sums the
tile over its points once, after the loop, not once per chunk. BLOCK_D is D rounded up to a
power of two; the tail is masked. In an encoder consecutive queries are neighbouring pixels
whose samples land on neighbouring rows, so a program's gathers, and those of the programs
running beside it (the query block varies fastest), share cache lines. DRAM traffic is then
each input read once and the output written once; the row gathers themselves are served by
L1/L2.

Index arithmetic. Per-program bases are int64. Per-element offsets are int32 unless a
tensor has more than 2**30 elements, then int64 (``USE_INT64``): value with more than
2**31 elements works.

Precision. Everything is computed in float32 (float16/bfloat16/float32 inputs) or float64
(any float64 input), and rounded once to each output's dtype.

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

import dataclasses
import functools
import math

import torch
import triton
import triton.language as tl

__all__ = [
    "KernelConfig",
    "backward_config",
    "forward_config",
    "ms_deform_attn_backward_triton",
    "ms_deform_attn_forward_triton",
]

#: Tensors above this many elements use int64 element offsets (margin for masked lanes).
_INT32_SAFE_NUMEL = 2**30


# --------------------------------------------------------------------------- helpers
# (few and coarse: under the interpreter every jit-function call costs ~2 ms)
@triton.jit
def _program_setup(n_qblocks, Q, M, BLOCK_Q: tl.constexpr, USE_INT64: tl.constexpr, IS_F64: tl.constexpr,
                   BLOCK_D: tl.constexpr):
    """Queries, head and batch of this program (from the folded 1-D program id), a zero of
    the compute dtype (float32 or float64) shaped like the [BLOCK_Q, BLOCK_D] output, and
    ``first``, the (b, q, m) row of the program's first query (int64 scalar): per-sample
    pointers are offsets from it, small enough for int32 arithmetic."""
    pid = tl.program_id(0)
    qb = pid % n_qblocks
    rest = pid // n_qblocks
    m = (rest % M).to(tl.int64)
    b = (rest // M).to(tl.int64)
    q = qb * BLOCK_Q + tl.arange(0, BLOCK_Q)
    first = (b * Q + qb * BLOCK_Q) * M + m
    if USE_INT64:
        q = q.to(tl.int64)
    if IS_F64:
        zero = tl.zeros([BLOCK_Q, BLOCK_D], dtype=tl.float64)
    else:
        zero = tl.zeros([BLOCK_Q, BLOCK_D], dtype=tl.float32)
    return q, m, b, zero, first


@triton.jit
def _chunk_samples(loc_ptr, attn_ptr, lrow, q_mask, lvl, p0, P, LP, h, w, start, BLOCK_P: tl.constexpr,
                   cdt: tl.constexpr, idt: tl.constexpr):
    """The samples of one chunk: points ``p0 .. p0 + BLOCK_P - 1`` of level ``lvl`` (height
    ``h``, width ``w``, first row ``start`` in S: scalars) of the program's queries.

    ``loc_ptr`` and ``attn_ptr`` point at the program's first (b, q, m) row and ``lrow``
    [BQ] holds each query's row relative to it (``(q - q_first) * M``).

    Returns the [BQ, BP] sample offsets (from those pointers), their mask, their attention
    weights (compute dtype), the fractional position (fx, fy), the row in S of the top-left
    corner, one in-bounds mask per corner (y0x0, y0x1, y1x0, y1x1) and-ed with the sample
    mask, and the four bilinear weights. A corner outside its level is never read (its masked
    load gives 0); its weight is left as is, so a NaN or infinite location gives NaN, as in
    the reference.
    """
    p = p0 + tl.arange(0, BLOCK_P)
    valid = q_mask[:, None] & (p < P)[None, :]
    sample = lrow[:, None] * LP + (lvl * P + p)[None, :]  # [BQ, BP] offset from the first row
    # locations and weights are read once: keep them from evicting value rows out of L2
    a = tl.load(attn_ptr + sample, mask=valid, other=0.0, eviction_policy="evict_first").to(cdt)
    xy_offsets = 2 * sample[:, :, None] + tl.arange(0, 2)[None, None, :]  # one 8-byte (x, y) load
    xy = tl.load(loc_ptr + xy_offsets, mask=valid[:, :, None], other=0.0, eviction_policy="evict_first")
    x, y = tl.split(xy)
    x = x.to(cdt)
    y = y.to(cdt)
    wf = w.to(cdt)
    hf = h.to(cdt)
    px = x * wf - 0.5  # align_corners=False: pixel centres at integer coordinates
    py = y * hf - 0.5
    x0f = tl.floor(px)
    y0f = tl.floor(py)
    fx = px - x0f
    fy = py - y0f
    # Bounds are tested in floating point (NaN fails them) before any integer conversion,
    # so huge or NaN coordinates can't overflow the index.
    in_x0 = (x0f >= 0) & (x0f < wf)
    in_x1 = (x0f >= -1) & (x0f < wf - 1)
    in_y0 = (y0f >= 0) & (y0f < hf)
    in_y1 = (y0f >= -1) & (y0f < hf - 1)
    x0 = tl.where(in_x0 | in_x1, x0f, 0.0).to(idt)
    y0 = tl.where(in_y0 | in_y1, y0f, 0.0).to(idt)
    s00 = start + y0 * w + x0
    m00 = valid & in_y0 & in_x0
    m01 = valid & in_y0 & in_x1
    m10 = valid & in_y1 & in_x0
    m11 = valid & in_y1 & in_x1
    gx = 1.0 - fx
    gy = 1.0 - fy
    return sample, valid, a, fx, fy, s00, m00, m01, m10, m11, gx * gy, fx * gy, gx * fy, fx * fy


# Sizes are not specialised on (==1, divisible by 16): alignment comes from the constexpr D,
# so specialising would only multiply compiled variants as image sizes change.
_SIZES = ["S", "Q", "M", "L", "P", "LP", "n_qblocks"]


# --------------------------------------------------------------------------- forward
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


# --------------------------------------------------------------------------- backward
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
            tl.store(
                grad_loc_base + 2 * sample + 1, grad_y.to(grad_loc_ptr.dtype.element_ty), mask=valid
            )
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
def _fixed_point_to_float_kernel(
    fixed_ptr, out_ptr, inv_scale_ptr, N, BLOCK: tl.constexpr, USE_INT64: tl.constexpr
):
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


# --------------------------------------------------------------------------- launchers
@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Blocking of one launch: queries per program, points per chunk (a chunk's points are
    all on one level), warps."""

    block_q: int
    block_p: int
    num_warps: int = 4

    def __post_init__(self):
        for name in ("block_q", "block_p", "num_warps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1 or v & (v - 1):
                raise ValueError(f"KernelConfig.{name} must be a positive power of two, got {v!r}")


def _pow2(n: int) -> int:
    return triton.next_power_of_2(max(1, int(n)))


@functools.lru_cache(maxsize=256)  # per launch: no re-validation in the hot path
def forward_config(Q: int, P: int, D: int, dtype: torch.dtype = torch.float32) -> KernelConfig:
    """Forward blocking for value of ``dtype``: 1024-element [queries, points, channels] tiles
    on 4 warps, 16 x 2 x 32 for float32 (and float64) and 32 x 1 x 32 for float16/bfloat16 at
    D=32.

    Chosen from the blocking sweeps of ``benchmarks/gpu_deformable.py`` (benchmarks/RESULTS.md,
    2026-12-13): on an H100 these were the fastest of 11 blockings, or within 1% of it, at
    every swept shape (ycbv-enc b8 P4 and P16, coco-enc b2 P4), 2-18% ahead of the
    2048-element tiles; a 4096-element float32 tile took 227 registers a thread (12%
    occupancy, H200 profile), too few warps to hide the gathers' latency.
    """
    half = dtype in (torch.float16, torch.bfloat16)
    block_d = _pow2(D)
    block_p = min(_pow2(P), 1 if half else 2, max(1, 1024 // block_d))
    block_q = max(1, min(_pow2(Q), 1024 // (block_p * block_d)))
    return KernelConfig(block_q, block_p, 4)


@functools.lru_cache(maxsize=256)  # per launch: no re-validation in the hot path
def backward_config(Q: int, P: int, D: int) -> KernelConfig:
    """Backward blocking: 1024-element tiles (8 x 4 x 32 at D=32, P=4) on 4 warps: four
    corner tiles and the gradient row are live. The H100 sweeps were flat (within 10% for
    tiles of 512 to 2048 elements): the float atomics into L2 bind, not the blocking."""
    block_d = _pow2(D)
    block_p = min(_pow2(P), max(1, 256 // block_d))
    block_q = max(1, min(_pow2(Q), 1024 // (block_p * block_d)))
    return KernelConfig(block_q, block_p, 4)


def _compute_is_f64(*tensors: torch.Tensor) -> bool:
    return any(t.dtype == torch.float64 for t in tensors)


def _use_int64(*tensors: torch.Tensor) -> bool:
    return max(t.numel() for t in tensors) > _INT32_SAFE_NUMEL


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
    n_qblocks = triton.cdiv(Q, cfg.block_q)
    grid = (n_qblocks * M * B,)
    _ms_deform_attn_fwd_kernel[grid](
        value, shapes, loc, attn, out,
        S, Q, M, L, P, L * P, n_qblocks,
        D=D,
        BLOCK_Q=cfg.block_q,
        BLOCK_P=cfg.block_p,
        BLOCK_D=_pow2(D),
        USE_INT64=_use_int64(value, loc, out),
        IS_F64=_compute_is_f64(value, loc, attn),
        num_warps=cfg.num_warps,
    )
    return out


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
    a_mass = torch.linalg.vector_norm(
        attention_weights.detach(), ord=1, dim=(1, 3, 4), dtype=torch.float64
    ).amax()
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
    n_qblocks = triton.cdiv(Q, cfg.block_q)
    grid = (n_qblocks * M * B,)
    _ms_deform_attn_bwd_kernel[grid](
        value, shapes, loc, attn, grad_output,
        accumulator, grad_loc, grad_attn, scale,
        S, Q, M, L, P, L * P, n_qblocks,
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
            accumulator, grad_value, inv_scale, n, BLOCK=block, USE_INT64=n > _INT32_SAFE_NUMEL,
            num_warps=4,
        )
    elif accumulator is not grad_value:
        grad_value.copy_(accumulator)
    return grad_value, grad_loc, grad_attn
