"""Shared parts of the Triton deformable-attention kernels (:mod:`.triton_forward`,
:mod:`.triton_backward`): the blocking (:class:`KernelConfig`, :func:`forward_config`,
:func:`backward_config`), the jit helpers both kernels call (program geometry, one chunk of
samples) and the dtype / index-width choices of the launchers.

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
zeros and get zero gradients from the missing corners; a ±inf location is outside the map
(zero), a NaN one gives NaN, as in the reference.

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
"""

from __future__ import annotations

import dataclasses
import functools

import torch
import triton
import triton.language as tl

__all__ = ["KernelConfig", "backward_config", "forward_config"]

#: Tensors above this many elements use int64 element offsets (margin for masked lanes).
_INT32_SAFE_NUMEL = 2**30


# --------------------------------------------------------------------------- helpers
# (few and coarse: under the interpreter every jit-function call costs ~2 ms)
@triton.jit
def _program_setup(
    n_qblocks, Q, M, BLOCK_Q: tl.constexpr, USE_INT64: tl.constexpr, IS_F64: tl.constexpr, BLOCK_D: tl.constexpr
):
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
def _chunk_samples(
    loc_ptr,
    attn_ptr,
    lrow,
    q_mask,
    lvl,
    p0,
    P,
    LP,
    h,
    w,
    start,
    BLOCK_P: tl.constexpr,
    cdt: tl.constexpr,
    idt: tl.constexpr,
):
    """The samples of one chunk: points ``p0 .. p0 + BLOCK_P - 1`` of level ``lvl`` (height
    ``h``, width ``w``, first row ``start`` in S: scalars) of the program's queries.

    ``loc_ptr`` and ``attn_ptr`` point at the program's first (b, q, m) row and ``lrow``
    [BQ] holds each query's row relative to it (``(q - q_first) * M``).

    Returns the [BQ, BP] sample offsets (from those pointers), their mask, their attention
    weights (compute dtype), the fractional position (fx, fy), the row in S of the top-left
    corner, one in-bounds mask per corner (y0x0, y0x1, y1x0, y1x1) and-ed with the sample
    mask, and the four bilinear weights. A corner outside its level is never read (its masked
    load gives 0); a ±inf location is outside every level (zero), a NaN one gives NaN, as in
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
    # ±inf is outside the map: clamped to a finite coordinate whose corners are all masked
    # (weights finite, not inf - inf = NaN); NaN fails both tests and stays NaN
    px = tl.where(px < -2.0, -2.0, tl.where(px > wf + 1.0, wf + 1.0, px))
    py = tl.where(py < -2.0, -2.0, tl.where(py > hf + 1.0, hf + 1.0, py))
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
    return 1 << (max(1, int(n)) - 1).bit_length()  # triton.next_power_of_2, without its call overhead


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
