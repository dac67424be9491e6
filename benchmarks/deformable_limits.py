"""What bounds the Triton deformable kernels: the forward's row gathers and the backward's
grad_value atomics, each measured alone.

Run on the GPU machine: ``python benchmarks/deformable_limits.py`` (about a minute on an
H100). All times are CUDA-event medians (``triton.testing.do_bench``, L2 flushed).

Forward, for each shape and dtype:

* ``forward``: the production forward kernel;
* ``gathers only``: the same programs, tile and loops reading the same four corner rows of
  every sample, from a precomputed ``(B, Q, M, L, P, 4)`` int32 table of rows (one 16-byte
  load a sample), summed without weights: no geometry, no weights, just the row gathers;
* ``gathers, L1 hits``: the same, with every corner of every sample on its query's own row
  (an encoder's query is a pixel), so nearly every gather hits L1: what the gathers cost
  when the rows are already on the SM (the load pipeline's throughput, not the misses).

and the DRAM floor of each (bytes read once and written once, at the measured copy
bandwidth). Each probe's output is checked against a PyTorch gather of the same rows.

Backward, for each shape and dtype:

* ``backward``: the production float-atomic backward kernel (all three gradients);
* ``scatter only``: the same programs, geometry and ``grad_value`` atomics, without the
  value gathers, the dot products and the location/weight gradients: what the atomics into
  ``grad_value`` cost by themselves at this access pattern;
* ``distinct rows only``: the scatter with only each chunk's first update of every row
  left: what the atomics would cost if a pre-reduction inside each chunk were free;
* ``dense atomics``: as many D-wide float32 atomic row adds as the backward's in-bounds
  corner updates, to consecutive rows of a 16 MB buffer that stays in L2 (no two lanes of a
  program on one row): the L2's atomic throughput for these bytes with no address conflicts;
* ``dense stores``: the same rows written with plain stores (the write bandwidth floor of
  those bytes).

It also counts, on the same inputs, how many of a program chunk's corner-row updates go to
distinct rows: the most that a pre-reduction of duplicates inside a chunk could save. The
shapes and locations are those of ``benchmarks/gpu_deformable.py``. ``BENCH_DRY_RUN=1``
smoke-tests the script on a CPU under the Triton interpreter (tiny shapes; the numbers mean
nothing).
"""

from __future__ import annotations

import os
import sys

DRY_RUN = os.environ.get("BENCH_DRY_RUN") == "1"
if DRY_RUN:
    os.environ["TRITON_INTERPRET"] = "1"

import torch  # noqa: E402
import triton  # noqa: E402
import triton.language as tl  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from attnops.deformable import triton as kernels  # noqa: E402
from attnops.deformable.triton import _chunk_samples, _program_setup  # noqa: E402
from gpu_deformable import (  # noqa: E402
    DEVICE, DTYPES, SHAPES, copy_bandwidth, do_bench, empty_cache, input_bytes, make_inputs, rel_err,
)

SHAPE_NAMES = ("ycbv-enc b8 P4", "coco-enc b2 P4", "ycbv-enc b8 P16")


@triton.jit
def _scatter_only_kernel(shapes_ptr, loc_ptr, attn_ptr, grad_out_ptr, grad_value_ptr, keep_ptr, S, Q, M, L, P, LP,
                         n_qblocks, D: tl.constexpr, BLOCK_Q: tl.constexpr, BLOCK_P: tl.constexpr,
                         BLOCK_D: tl.constexpr, HAS_KEEP: tl.constexpr):
    """The production backward with only its grad_value atomics left; with ``HAS_KEEP`` only
    the corner updates that ``keep`` (B, Q, M, L, P, 4) marks are made."""
    q, m, b, zero, first = _program_setup(n_qblocks, Q, M, BLOCK_Q, False, False, BLOCK_D)
    cdt = zero.dtype
    idt = q.dtype
    q_mask = q < Q
    d = tl.arange(0, BLOCK_D)
    d_mask3 = (d < D)[None, None, :]
    d3 = d[None, None, :]
    lrow = tl.arange(0, BLOCK_Q) * M
    loc_base = loc_ptr + first * (2 * LP)
    attn_base = attn_ptr + first * LP
    keep_base = keep_ptr + first * (4 * LP)
    row_stride = M * D
    grad_value_base = grad_value_ptr + (b * S * M + m) * D
    g = tl.load(grad_out_ptr + first * D + (lrow[:, None] * D + d[None, :]), mask=q_mask[:, None] & (d < D)[None, :],
                other=0.0)
    g3 = g.to(cdt)[:, None, :]
    start = tl.zeros([], dtype=idt)
    for lvl in range(L):
        h = tl.load(shapes_ptr + 2 * lvl).to(idt)
        w = tl.load(shapes_ptr + 2 * lvl + 1).to(idt)
        for p0 in range(0, P, BLOCK_P):
            sample, valid, a, _, _, s00, m00, m01, m10, m11, w00, w01, w10, w11 = _chunk_samples(
                loc_base, attn_base, lrow, q_mask, lvl, p0, P, LP, h, w, start, BLOCK_P, cdt, idt
            )
            if HAS_KEEP:
                m00 = m00 & (tl.load(keep_base + 4 * sample, mask=valid, other=0) != 0)
                m01 = m01 & (tl.load(keep_base + 4 * sample + 1, mask=valid, other=0) != 0)
                m10 = m10 & (tl.load(keep_base + 4 * sample + 2, mask=valid, other=0) != 0)
                m11 = m11 & (tl.load(keep_base + 4 * sample + 3, mask=valid, other=0) != 0)
            o00 = (s00 * row_stride)[:, :, None] + d3
            o10 = ((s00 + w) * row_stride)[:, :, None] + d3
            tl.atomic_add(grad_value_base + o00, (a * w00)[:, :, None] * g3, mask=m00[:, :, None] & d_mask3,
                          sem="relaxed")
            tl.atomic_add(grad_value_base + o00 + row_stride, (a * w01)[:, :, None] * g3,
                          mask=m01[:, :, None] & d_mask3, sem="relaxed")
            tl.atomic_add(grad_value_base + o10, (a * w10)[:, :, None] * g3, mask=m10[:, :, None] & d_mask3,
                          sem="relaxed")
            tl.atomic_add(grad_value_base + o10 + row_stride, (a * w11)[:, :, None] * g3,
                          mask=m11[:, :, None] & d_mask3, sem="relaxed")
        start += h * w


@triton.jit
def _gather_rows(value_base, rows, row_stride, d3, d_mask3, cdt: tl.constexpr):
    """The [BQ, BP, BD] value rows ``rows`` (-1: none, read as zeros), in the compute dtype."""
    v = tl.load(value_base + (rows * row_stride)[:, :, None] + d3, mask=(rows >= 0)[:, :, None] & d_mask3, other=0.0)
    return v.to(cdt)


@triton.jit
def _gather_only_kernel(value_ptr, rows_ptr, out_ptr, S, Q, M, L, P, LP, n_qblocks, D: tl.constexpr,
                        BLOCK_Q: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr):
    """The production forward's value gathers alone: each sample's four corner rows, from a
    ``(B, Q, M, L, P, 4)`` int32 table of rows in S (-1: outside its level), summed without
    weights, with the forward's programs, tile and loops."""
    q, m, b, zero, first = _program_setup(n_qblocks, Q, M, BLOCK_Q, False, False, BLOCK_D)
    cdt = zero.dtype
    q_mask = q < Q
    d = tl.arange(0, BLOCK_D)
    d_mask = d < D
    d3 = d[None, None, :]
    d_mask3 = d_mask[None, None, :]
    lrow = tl.arange(0, BLOCK_Q) * M
    rows_base = rows_ptr + first * (4 * LP)
    row_stride = M * D
    value_base = value_ptr + (b * S * M + m) * D
    acc = zero[:, None, :] + tl.zeros([1, BLOCK_P, 1], dtype=cdt)
    for lvl in range(L):
        for p0 in range(0, P, BLOCK_P):
            p = p0 + tl.arange(0, BLOCK_P)
            valid = q_mask[:, None] & (p < P)[None, :]
            sample = lrow[:, None] * LP + (lvl * P + p)[None, :]
            offsets = 4 * sample[:, :, None] + tl.arange(0, 4)[None, None, :]
            rows = tl.load(rows_base + offsets, mask=valid[:, :, None], other=-1)  # [BQ, BP, 4]
            top, bottom = tl.split(tl.reshape(rows, [BLOCK_Q, BLOCK_P, 2, 2]))
            r00, r01 = tl.split(top)
            r10, r11 = tl.split(bottom)
            acc += _gather_rows(value_base, r00, row_stride, d3, d_mask3, cdt)
            acc += _gather_rows(value_base, r01, row_stride, d3, d_mask3, cdt)
            acc += _gather_rows(value_base, r10, row_stride, d3, d_mask3, cdt)
            acc += _gather_rows(value_base, r11, row_stride, d3, d_mask3, cdt)
    tl.store(out_ptr + first * D + (lrow[:, None] * D + d[None, :]), tl.sum(acc, axis=1).to(out_ptr.dtype.element_ty),
             mask=q_mask[:, None] & d_mask[None, :])


@triton.jit
def _dense_rows_kernel(out_ptr, n_updates, ROWS: tl.constexpr, D: tl.constexpr, BLOCK_R: tl.constexpr,
                       ATOMIC: tl.constexpr):
    """n_updates D-wide row updates, update i to row i mod ROWS (a power of two: consecutive
    rows of a buffer that stays in L2)."""
    r = tl.program_id(0) * BLOCK_R + tl.arange(0, BLOCK_R)
    d = tl.arange(0, D)
    offsets = (r & (ROWS - 1))[:, None] * D + d[None, :]
    vals = (r[:, None] + d[None, :]).to(tl.float32)
    mask = (r < n_updates)[:, None]
    if ATOMIC:
        tl.atomic_add(out_ptr + offsets, vals, mask=mask, sem="relaxed")
    else:
        tl.store(out_ptr + offsets, vals, mask=mask)


def corner_row_table(levels, loc):
    """``(B, Q, M, L, P, 4)`` int32: the row in S of each sample's corners (y0x0, y0x1, y1x0,
    y1x1), -1 where a corner lies outside its level (computed in float32, as the kernels)."""
    B, Q, M, L, P, _ = loc.shape
    table = torch.empty(B, Q, M, L, P, 4, dtype=torch.int32, device=loc.device)
    start = 0
    for lvl, (h, w) in enumerate(levels):
        px = loc[:, :, :, lvl, :, 0].float() * w - 0.5
        py = loc[:, :, :, lvl, :, 1].float() * h - 0.5
        x0, y0 = px.floor().long(), py.floor().long()
        for corner, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            x, y = x0 + dx, y0 + dy
            inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            table[:, :, :, lvl, :, corner] = torch.where(inside, start + y * w + x, -1).int()
        start += h * w
    return table


def corner_rows(table, block_q, block_p):
    """(in-bounds corner-row updates, how many are distinct within their chunk, and a
    ``(B, Q, M, L, P, 4)`` bool mask of the first update of each row in its chunk) for the
    backward's chunks of ``block_q`` queries by ``block_p`` points, from ``corner_row_table``."""
    B, Q, M, L, P, _ = table.shape
    total = distinct = 0
    first = torch.zeros(B, Q, M, L, P, 4, dtype=torch.bool, device=table.device)
    for lvl in range(L):
        rows = table[:, :, :, lvl].long()  # B, Q, M, P, 4
        nq, npc = triton.cdiv(Q, block_q), triton.cdiv(P, block_p)
        pad = torch.full((B, nq * block_q, M, npc * block_p, 4), -1, device=table.device, dtype=torch.long)
        pad[:, :Q, :, :P] = rows
        # chunk id (b, query block, head, point chunk), then sort rows inside each chunk
        chunks = pad.view(B, nq, block_q, M, npc, block_p, 4).permute(0, 1, 3, 4, 2, 5, 6)
        chunks, order = chunks.reshape(-1, block_q * block_p * 4).sort(dim=-1, stable=True)
        valid = chunks >= 0
        new = torch.ones_like(valid)
        new[:, 1:] = chunks[:, 1:] != chunks[:, :-1]
        total += int(valid.sum())
        distinct += int((valid & new).sum())
        keep = torch.zeros_like(valid).scatter_(1, order, valid & new)  # back to chunk order
        keep = keep.view(B, nq, M, npc, block_q, block_p, 4).permute(0, 1, 4, 2, 3, 5, 6)
        first[:, :, :, lvl] = keep.reshape(B, nq * block_q, M, npc * block_p, 4)[:, :Q, :, :P]
    return total, distinct, first


def gathered_sum(value, table, n_queries):
    """What ``_gather_only_kernel`` computes, for batch 0 and the first ``n_queries`` queries,
    in float64: ``(n, M * D)``."""
    rows = table[0, :n_queries].long()  # n, M, L, P, 4
    M = value.shape[2]
    heads = torch.arange(M, device=value.device).view(1, M, 1, 1, 1)
    gathered = value[0].double()[rows.clamp(min=0), heads] * (rows >= 0)[..., None]  # n, M, L, P, 4, D
    return gathered.sum((2, 3, 4)).reshape(n_queries, -1)


def cases():
    """(shape, dtype name, its spec, value, locations, weights) for every timed shape and
    dtype (fp32 only in a dry run); the cache is emptied after the caller is done with each."""
    for shape in SHAPE_NAMES:
        spec = SHAPES[shape]
        levels, B, Q, M, D, P, kind = spec
        for dtype_name in ("fp32", "bf16") if not DRY_RUN else ("fp32",):
            yield shape, dtype_name, spec, *make_inputs(levels, B, Q, M, D, P, kind, DTYPES[dtype_name])
            empty_cache()


def forward_limits(copy_bw) -> None:
    print("| kernel | shape | dtype | blocking | forward ms | gathers only ms | gathers, L1 hits ms | forward floor ms | "
          "gathers floor ms | corners in bounds | probe rel err |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for shape, dtype_name, (levels, B, _, M, D, P, _), value, loc, attn in cases():
        Qn, L, S = loc.shape[1], len(levels), value.shape[1]
        shapes_t = torch.tensor(levels, device=DEVICE)
        cfg = kernels.forward_config(Qn, P, D, value.dtype)
        n_qblocks = triton.cdiv(Qn, cfg.block_q)
        out = torch.empty(B, Qn, M * D, device=DEVICE, dtype=value.dtype)
        table = corner_row_table(levels, loc)
        # every corner on the query's own row: the rows are on the SM after the first read
        own_rows = (torch.arange(Qn, device=DEVICE, dtype=torch.int32) % S).view(1, Qn, 1, 1, 1, 1)
        own_table = own_rows.expand(B, Qn, M, L, P, 4).contiguous()

        def forward():
            kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn, out=out)

        def gathers(rows):
            return lambda: _gather_only_kernel[(n_qblocks * M * B,)](
                value, rows, out, S, Qn, M, L, P, L * P, n_qblocks, D=D, BLOCK_Q=cfg.block_q,
                BLOCK_P=cfg.block_p, BLOCK_D=triton.next_power_of_2(D), num_warps=cfg.num_warps)

        n_check = min(Qn, 256)
        err = 0.0
        for rows in (table, own_table):  # each probe must read exactly the rows it claims
            out.fill_(float("nan"))
            gathers(rows)()
            want = gathered_sum(value, rows, n_check)
            got = out[0, :n_check].double()
            err = max(err, rel_err(got, want))
        times = [do_bench(fn) for fn in (forward, gathers(table), gathers(own_table))]
        floors = [input_bytes(value, loc, attn) / copy_bw * 1e3,
                  sum(t.numel() * t.element_size() for t in (value, table, out)) / copy_bw * 1e3]
        in_bounds = (table >= 0).float().mean().item()
        print(f"| forward | {shape} | {dtype_name} | {cfg.block_q}x{cfg.block_p}, {cfg.num_warps} warps | "
              + " | ".join(f"{t:.3f}" for t in times + floors) + f" | {in_bounds:.1%} | {err:.1e} |", flush=True)
        del value, loc, attn, out, table, own_table


def backward_limits() -> None:
    print("| shape | dtype | backward ms | scatter only ms | distinct rows only ms | dense atomics ms | dense stores ms | "
          "row updates | distinct per chunk | probe grad_value rel err |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for shape, dtype_name, (levels, B, _, M, D, P, _), value, loc, attn in cases():
        Qn, L, S = loc.shape[1], len(levels), value.shape[1]
        grad_out = torch.randn(B, Qn, M * D, device=DEVICE).to(value.dtype)
        shapes_t = torch.tensor(levels, device=DEVICE)
        cfg = kernels.backward_config(Qn, P, D)
        n_qblocks = triton.cdiv(Qn, cfg.block_q)
        acc = torch.zeros(value.shape, device=DEVICE, dtype=torch.float32)

        def backward():
            kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=False)

        total, distinct, first = corner_rows(corner_row_table(levels, loc), cfg.block_q, cfg.block_p)
        keep = first.to(torch.uint8)

        def scatter_only(has_keep=False):
            _scatter_only_kernel[(n_qblocks * M * B,)](
                shapes_t, loc, attn, grad_out, acc, keep, S, Qn, M, L, P, L * P, n_qblocks,
                D=D, BLOCK_Q=cfg.block_q, BLOCK_P=cfg.block_p, BLOCK_D=triton.next_power_of_2(D),
                HAS_KEEP=has_keep, num_warps=cfg.num_warps,
            )

        n_updates = total  # the in-bounds corner-row updates the backward makes
        block_r = 4096 // D
        dense_rows = 2**17 if not DRY_RUN else 2**4  # 16 MB of float32 rows at D=32: stays in L2
        dense_buf = torch.zeros(dense_rows, D, device=DEVICE)

        def dense(atomic):
            return lambda: _dense_rows_kernel[(triton.cdiv(n_updates, block_r),)](
                dense_buf, n_updates, ROWS=dense_rows, D=D, BLOCK_R=block_r, ATOMIC=atomic, num_warps=4)

        # the probe must do the production kernel's atomics: same grad_value
        scatter_only()
        want = kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=False)[0]
        probe_err = rel_err(acc, want)
        times = [do_bench(fn) for fn in (backward, scatter_only, lambda: scatter_only(True), dense(True),
                                         dense(False))]
        print(f"| {shape} | {dtype_name} | " + " | ".join(f"{t:.3f}" for t in times)
              + f" | {total} | {distinct / max(total, 1):.1%} | {probe_err:.1e} |", flush=True)
        del value, loc, attn, grad_out, acc, dense_buf
    print(f"backward blocking: {kernels.backward_config(6380, 4, 32)} (ycbv P4); dense rows: {4096 // 32} per program")


def main() -> int:
    if not torch.cuda.is_available() and not DRY_RUN:
        print("no CUDA device: nothing to do (BENCH_DRY_RUN=1 smoke-tests the script on a CPU)")
        return 1
    name = "CPU (dry run)" if DRY_RUN else torch.cuda.get_device_name()
    copy_bw = copy_bandwidth()
    print(f"{name}, torch {torch.__version__}, triton {triton.__version__}, copy bandwidth {copy_bw / 1e9:.0f} GB/s")
    forward_limits(copy_bw)
    print()
    backward_limits()
    return 0


if __name__ == "__main__":
    sys.exit(main())
