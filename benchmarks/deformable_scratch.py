"""Experiment: the deformable forward with each sample's geometry computed once.

In the production forward (``attnops/deformable/triton.py``) the eight lanes that read one
sample's D-wide corner rows each recompute that sample's geometry (bilinear weights, corner
rows, bounds): Triton rematerialises the small location loads into the gather layout. Here
persistent programs compute, for each tile of BLOCK_Q queries, the geometry of all its L*P
samples once (one sample per thread), write it to a per-program scratch in global memory
(L2-resident: programs x BLOCK_Q x L*P x 24 bytes), and then run the gathers from it with no
level loop: weights (two 8-byte planes) and (corner row, width | four in-bounds bits).

``python benchmarks/deformable_scratch.py`` (GPU) checks it against the production forward
and times both side by side at ycbv-enc / coco-enc, for several persistent grid sizes.
``BENCH_DRY_RUN=1`` checks it under the Triton interpreter on tiny shapes. A measurement, not
a code path of the operator.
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
from attnops.deformable.triton import _SIZES  # noqa: E402
from gpu_deformable import DEVICE, DTYPES, SHAPES, do_bench, make_inputs, rel_err  # noqa: E402


@triton.jit(do_not_specialize=_SIZES + ["n_tiles"])
def _fwd_scratch_kernel(value_ptr, shapes_ptr, loc_ptr, attn_ptr, out_ptr, wscr_ptr, iscr_ptr,
                        S, Q, M, L, P, LP, n_qblocks, n_tiles,
                        D: tl.constexpr, BLOCK_Q: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr,
                        LP_POW2: tl.constexpr):
    """Persistent programs over tiles (query block, head, batch): phase 1 writes the tile's
    sample geometry to the program's scratch, phase 2 gathers and sums from it."""
    pid = tl.program_id(0)
    nprog = tl.num_programs(0)
    # this program's scratch: [BLOCK_Q, LP_POW2] samples x (4 weights) and x (row, width|masks)
    wscr = wscr_ptr + pid.to(tl.int64) * (BLOCK_Q * LP_POW2 * 4)
    wscr_b = wscr + BLOCK_Q * LP_POW2 * 2  # second plane: (w10, w11)
    iscr = iscr_ptr + pid.to(tl.int64) * (BLOCK_Q * LP_POW2 * 2)
    lq = tl.arange(0, BLOCK_Q)
    j = tl.arange(0, LP_POW2)
    j_ok = j < LP
    lvl_j = j // P
    # per column: level height, width, first row
    h_j = tl.zeros([LP_POW2], dtype=tl.int32)
    w_j = tl.zeros([LP_POW2], dtype=tl.int32)
    start_j = tl.zeros([LP_POW2], dtype=tl.int32)
    start = 0
    for lvl in range(L):
        h = tl.load(shapes_ptr + 2 * lvl).to(tl.int32)
        w = tl.load(shapes_ptr + 2 * lvl + 1).to(tl.int32)
        sel = lvl_j == lvl
        h_j = tl.where(sel, h, h_j)
        w_j = tl.where(sel, w, w_j)
        start_j = tl.where(sel, start, start_j)
        start += h * w
    wf = w_j.to(tl.float32)[None, :]
    hf = h_j.to(tl.float32)[None, :]
    d = tl.arange(0, BLOCK_D)
    d_mask3 = (d < D)[None, None, :]
    d3 = d[None, None, :]
    row_stride = M * D
    k2 = tl.arange(0, 2)
    for tile in range(pid, n_tiles, nprog):
        qb = tile % n_qblocks
        rest = tile // n_qblocks
        m = (rest % M).to(tl.int64)
        b = (rest // M).to(tl.int64)
        q = qb * BLOCK_Q + lq
        q_mask = q < Q
        first = (b * Q + qb * BLOCK_Q) * M + m
        lrow = lq * M
        # ---- phase 1: geometry of all [BLOCK_Q, LP] samples, one per thread
        valid = q_mask[:, None] & j_ok[None, :]
        sample = lrow[:, None] * LP + j[None, :]
        a = tl.load(attn_ptr + first * LP + sample, mask=valid, other=0.0).to(tl.float32)
        xy = tl.load(loc_ptr + first * (2 * LP) + (2 * sample)[:, :, None] + k2[None, None, :],
                     mask=valid[:, :, None], other=0.0)
        x, y = tl.split(xy)
        px = x.to(tl.float32) * wf - 0.5
        py = y.to(tl.float32) * hf - 0.5
        x0f = tl.floor(px)
        y0f = tl.floor(py)
        fx = px - x0f
        fy = py - y0f
        in_x0 = (x0f >= 0) & (x0f < wf)
        in_x1 = (x0f >= -1) & (x0f < wf - 1)
        in_y0 = (y0f >= 0) & (y0f < hf)
        in_y1 = (y0f >= -1) & (y0f < hf - 1)
        x0 = tl.where(in_x0 | in_x1, x0f, 0.0).to(tl.int32)
        y0 = tl.where(in_y0 | in_y1, y0f, 0.0).to(tl.int32)
        s00 = start_j[None, :] + y0 * w_j[None, :] + x0
        bits = ((valid & in_y0 & in_x0).to(tl.int32) | ((valid & in_y0 & in_x1).to(tl.int32) << 1)
                | ((valid & in_y1 & in_x0).to(tl.int32) << 2) | ((valid & in_y1 & in_x1).to(tl.int32) << 3)
                | (w_j[None, :] << 4))
        a0 = a * (1.0 - fy)
        a1 = a * fy
        pos = (lq[:, None] * LP_POW2 + j[None, :])[:, :, None] * 2 + k2[None, None, :]
        tl.store(wscr + pos, tl.join(a0 * (1.0 - fx), a0 * fx))
        tl.store(wscr_b + pos, tl.join(a1 * (1.0 - fx), a1 * fx))
        tl.store(iscr + pos, tl.join(s00, bits))
        tl.debug_barrier()
        # ---- phase 2: gathers, chunks of BLOCK_P samples of any level
        value_base = value_ptr + (b * S * M + m) * D
        acc = tl.zeros([BLOCK_Q, BLOCK_P, BLOCK_D], dtype=tl.float32)
        for c0 in range(0, LP, BLOCK_P):
            c = c0 + tl.arange(0, BLOCK_P)
            slot = lq[:, None] * LP_POW2 + c[None, :]
            spos = slot[:, :, None] * 2 + k2[None, None, :]
            w00, w01 = tl.split(tl.load(wscr + spos))
            w10, w11 = tl.split(tl.load(wscr_b + spos))
            iv = tl.load(iscr + spos)
            r00, bb = tl.split(iv)
            o00 = (r00 * row_stride)[:, :, None] + d3
            o10 = ((r00 + (bb >> 4)) * row_stride)[:, :, None] + d3
            v00 = tl.load(value_base + o00, mask=((bb & 1) != 0)[:, :, None] & d_mask3, other=0.0)
            v01 = tl.load(value_base + o00 + row_stride, mask=((bb & 2) != 0)[:, :, None] & d_mask3, other=0.0)
            v10 = tl.load(value_base + o10, mask=((bb & 4) != 0)[:, :, None] & d_mask3, other=0.0)
            v11 = tl.load(value_base + o10 + row_stride, mask=((bb & 8) != 0)[:, :, None] & d_mask3, other=0.0)
            acc += w00[:, :, None] * v00.to(tl.float32)
            acc += w01[:, :, None] * v01.to(tl.float32)
            acc += w10[:, :, None] * v10.to(tl.float32)
            acc += w11[:, :, None] * v11.to(tl.float32)
        tl.store(out_ptr + first * D + (lrow[:, None] * D + d[None, :]), tl.sum(acc, axis=1).to(out_ptr.dtype.element_ty),
                 mask=q_mask[:, None] & (d < D)[None, :])
        tl.debug_barrier()  # the next tile rewrites the scratch


def forward_scratch(value, shapes, loc, attn, block_q=16, block_p=2, num_warps=4, programs=None):
    """(B, Q, M * D) in value's dtype; ``programs`` persistent programs (default one per tile)."""
    kernels.KernelConfig(block_q, block_p, num_warps)  # powers of two, or a ValueError saying so
    if programs is not None and (isinstance(programs, bool) or not isinstance(programs, int) or programs < 1):
        raise ValueError(f"programs must be a positive int or None, got {programs!r}")
    B, S, M, D = value.shape
    Q, L, P = loc.shape[1], loc.shape[3], loc.shape[4]
    LP = L * P
    lpp = triton.next_power_of_2(LP)
    n_qblocks = triton.cdiv(Q, block_q)
    n_tiles = n_qblocks * M * B
    if programs is None:
        programs = n_tiles
    programs = min(programs, n_tiles)
    out = torch.empty(B, Q, M * D, dtype=value.dtype, device=value.device)
    wscr = torch.empty(programs * block_q * lpp * 4, dtype=torch.float32, device=value.device)
    iscr = torch.empty(programs * block_q * lpp * 2, dtype=torch.int32, device=value.device)
    _fwd_scratch_kernel[(programs,)](value, shapes, loc, attn, out, wscr, iscr, S, Q, M, L, P, LP, n_qblocks, n_tiles,
                                      D=D, BLOCK_Q=block_q, BLOCK_P=block_p, BLOCK_D=triton.next_power_of_2(D),
                                      LP_POW2=lpp, num_warps=num_warps)
    return out


def main() -> int:
    if not torch.cuda.is_available() and not DRY_RUN:
        print("no CUDA device: nothing to do (BENCH_DRY_RUN=1 checks the kernel on a CPU)")
        return 1
    if DRY_RUN:  # tiny shapes, float64 production forward as the reference
        levels = [(3, 4), (1, 2)]
        worst = 0.0
        for P, programs, bq, bp in ((2, None, 4, 2), (2, 3, 4, 2), (3, 2, 2, 4)):
            value, loc, attn = make_inputs(levels, 2, None, 2, 4, P, "encoder", torch.float32)
            loc = loc + 0.3 * torch.randn_like(loc)  # some samples outside [0, 1]
            shapes = torch.tensor(levels)
            want = kernels.ms_deform_attn_forward_triton(value.double(), shapes, loc.double(), attn.double())
            got = forward_scratch(value, shapes, loc, attn, block_q=bq, block_p=bp, programs=programs)
            worst = max(worst, rel_err(got, want))
        print(f"scratch forward vs production (float64), worst relative error {worst:.1e}")
        return 0 if worst < 1e-6 else 1
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    print(f"{torch.cuda.get_device_name()}, {sms} SMs, torch {torch.__version__}, triton {triton.__version__}")
    print("| shape | dtype | variant | ms | x production | rel err vs production |")
    print("|---|---|---|---:|---:|---:|")
    for shape in ("ycbv-enc b8 P4", "coco-enc b2 P4", "ycbv-enc b8 P16"):
        levels, B, Q, M, D, P, kind = SHAPES[shape]
        for dtype_name in ("fp32", "bf16"):
            value, loc, attn = make_inputs(levels, B, Q, M, D, P, kind, DTYPES[dtype_name])
            shapes_t = torch.tensor(levels, device=DEVICE)
            want = kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn)
            base = do_bench(lambda: kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn))
            cfg = kernels.forward_config(loc.shape[1], P, D, value.dtype)
            print(f"| {shape} | {dtype_name} | production {cfg.block_q}x{cfg.block_p} | {base:.3f} | 1.00 | 0 |")
            for bq, bp in ((16, 2), (32, 1), (8, 4)):
                for per_sm in (4, 8, 16):
                    def run(bq=bq, bp=bp, per_sm=per_sm):
                        return forward_scratch(value, shapes_t, loc, attn, block_q=bq, block_p=bp,
                                               programs=sms * per_sm)
                    err = rel_err(run(), want)
                    ms = do_bench(run)
                    print(f"| {shape} | {dtype_name} | scratch {bq}x{bp}, {per_sm}/SM | {ms:.3f} | {base / ms:.2f} | "
                          f"{err:.1e} |", flush=True)
            del value, loc, attn, want
            torch.cuda.empty_cache()
    return 0


if __name__ == "__main__":
    sys.exit(main())
