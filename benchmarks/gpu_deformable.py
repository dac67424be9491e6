"""Deformable attention on one GPU: correctness of every variant, then timings.

Run on the GPU machine, from the repository root: ``python -m benchmarks.gpu_deformable``
(about 5 minutes on an H100). Steps, each variant guarded (a failure is printed and the rest goes on):

1. measured device-to-device copy bandwidth (the DRAM roofline used below);
2. correctness: every implementation x dtype, forward and the three gradients against the
   fp64 reference (relative norm error), Triton outputs pre-filled with NaN (every element
   must be written), on a reduced batch of each shape plus an odd one;
3. timings (median of CUDA-event timings after warm-up, ``triton.testing.do_bench``, L2
   flushed before each run) of the forward and forward+backward of ``reference``
   (grid_sample), ``torch`` and ``triton`` (deterministic fixed-point and float-atomic
   grad_value), fp32/fp16/bf16; speed-up over the reference and, for the forward, the
   DRAM floor (value, locations and weights read once, output written once, at the copy
   bandwidth);
4. a sweep of Triton blockings (queries x points per program, warps).

``BENCH_SHAPES=name,name`` times a subset of the shapes; ``BENCH_SWEEP=0`` skips the sweep;
``BENCH_BUDGET_S`` (default 420) is the time after which optional work (the sweep, the slow
implementations' timings) is skipped; ``BENCH_DRY_RUN=1`` smoke-tests the script on a CPU.
The level tables are ``attnops.bench``'s (the ``ycbv-enc`` and ``coco-enc`` shapes).

Sampling locations are encoder-like (each query a pixel, its points a few pixels around
it, as a trained Deformable DETR's are), plus one uniform-random case for contrast. The
compact markdown tables come last; the full results go to ``$OUT/gpu_deformable.json``.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time

# first: in a dry run (BENCH_DRY_RUN=1) it sets TRITON_INTERPRET, which Triton reads as the kernels are defined
from .gpu_deformable_harness import (
    BUDGET_S,
    COCO,
    DEVICE,
    DRY_RUN,
    DTYPES,
    F64,
    REL_TOL,
    RESULTS,
    SHAPES,
    SWEEP,
    T0,
    TIMED_SHAPES,
    YCBV,
    bench_ms,
    device_name,
    do_bench,
    empty_cache,
    guarded,
    input_bytes,
    log,
    make_inputs,
)

# isort: split
import torch
import triton

import attnops
from attnops.deformable import triton_kernels as kernels
from attnops.deformable.reference import ms_deform_attn_reference, near_bilinear_kink

from .common import rel_err
from .gpu_deformable_sweep import sweep, sweep_lines


# ----------------------------------------------------------------------------- variants
def call(impl):
    """(forward fn, deterministic flag or None) for an implementation label."""
    if impl in ("triton-det", "triton-atomic"):
        return "triton", impl == "triton-det"
    return impl, None


class deterministic_mode:
    """use_deterministic_algorithms(True) without NaN-filling torch.empty (kernel cost only)."""

    def __init__(self, on):
        self.on = on

    def __enter__(self):
        self.was = torch.are_deterministic_algorithms_enabled()
        self.fill = torch.utils.deterministic.fill_uninitialized_memory
        if self.on is not None:
            torch.use_deterministic_algorithms(bool(self.on))
            torch.utils.deterministic.fill_uninitialized_memory = False

    def __exit__(self, *exc):
        torch.use_deterministic_algorithms(self.was)
        torch.utils.deterministic.fill_uninitialized_memory = self.fill


# ----------------------------------------------------------------------------- 1. bandwidth
def copy_bandwidth():
    n = 2**20 if DRY_RUN else 2**28  # 1 GiB of fp32
    src = torch.empty(n, device=DEVICE)
    src.normal_()
    dst = torch.empty_like(src)
    ms = do_bench(lambda: dst.copy_(src), warmup=25, rep=200, return_mode="median")
    bw = 2 * n * 4 / (ms * 1e-3)
    del src, dst
    empty_cache()
    return bw


# ----------------------------------------------------------------------------- 2. correctness
def check_case(label, levels, B, Q, M, D, P, kind, dtype_name, impls):
    """One fp64 reference, then every implementation against it."""
    dtype = DTYPES[dtype_name]
    value, loc, attn = make_inputs(levels, B, Q, M, D, P, kind, dtype)
    Qn = loc.shape[1]
    grad_out = torch.randn(B, Qn, M * D, device=DEVICE).to(dtype)
    # ground truth: the fp64 reference on the CPU (PyTorch's CPU grid_sample), moved back
    v64, l64, a64 = (t.detach().to("cpu", F64).requires_grad_() for t in (value, loc, attn))
    ref = ms_deform_attn_reference(v64, levels, None, l64, a64)
    ref_grads = torch.autograd.grad(ref, (v64, l64, a64), grad_out.to("cpu", F64))
    ref, ref_grads = ref.detach().to(DEVICE), tuple(g.to(DEVICE) for g in ref_grads)
    del v64, l64, a64
    if dtype_name == "fp32" and DEVICE == "cuda":
        # the same fp64 reference on the GPU (CUDA grid_sample), against the CPU one
        v64, l64, a64 = (t.detach().to(F64).requires_grad_() for t in (value, loc, attn))
        cuda_ref = ms_deform_attn_reference(v64, levels, None, l64, a64)
        cuda_grads = torch.autograd.grad(cuda_ref, (v64, l64, a64), grad_out.to(F64))
        errs = [rel_err(cuda_ref, ref)] + [rel_err(g, r) for g, r in zip(cuda_grads, ref_grads)]
        RESULTS.setdefault("cuda_fp64_reference_vs_cpu", []).append({"case": label, "errors": errs})
        log(f"fp64 reference CUDA vs CPU {label}: fwd {errs[0]:.1e} gv {errs[1]:.1e} gl {errs[2]:.1e} ga {errs[3]:.1e}")
        del v64, l64, a64, cuda_ref, cuda_grads
    # the location gradient jumps at integer pixel coordinates: samples within 1e-3 px of one
    # may legitimately land on the other side in float32; they are left out (and counted)
    kink = near_bilinear_kink(loc, levels).unsqueeze(-1)
    for impl in impls:
        if impl == "reference" and dtype_name != "fp32":
            continue  # the reference in half precision is its own (large) error source
        guarded(
            f"check {label} {dtype_name} {impl}",
            check_variant,
            label,
            levels,
            value,
            loc,
            attn,
            grad_out,
            ref,
            ref_grads,
            kink,
            dtype_name,
            impl,
        )
    del value, loc, attn, grad_out, ref, ref_grads, kink
    empty_cache()


def check_variant(label, levels, value, loc, attn, grad_out, ref, ref_grads, kink, dtype_name, impl):
    dtype = DTYPES[dtype_name]
    name, det = call(impl)
    row = {"case": label, "dtype": dtype_name, "impl": impl}
    if name == "triton":
        shapes_t = torch.tensor(levels, device=DEVICE)
        out = torch.full(ref.shape, math.nan, device=DEVICE, dtype=dtype)
        kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn, out=out)
        grads = tuple(torch.full_like(t, math.nan) for t in (value, loc, attn))
        kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=det, out=grads)
        row["nan_left"] = int(out.isnan().sum()) + sum(int(g.isnan().sum()) for g in grads)
        # and through the public function + autograd
        v, l, a = (t.clone().requires_grad_() for t in (value, loc, attn))
        with deterministic_mode(det):
            pub = attnops.ms_deform_attn(v, levels, None, l, a, impl="triton")
            pub_grads = torch.autograd.grad(pub, (v, l, a), grad_out)
        row["public_matches_kernel"] = bool(torch.equal(pub, out)) and all(
            rel_err(p, g) <= REL_TOL[dtype_name] for p, g in zip(pub_grads, grads)
        )
    else:
        v, l, a = (t.clone().requires_grad_() for t in (value, loc, attn))
        out = attnops.ms_deform_attn(v, levels, None, l, a, impl=name)
        grads = torch.autograd.grad(out, (v, l, a), grad_out)
    row["fwd"] = rel_err(out, ref)
    row["g_value"], row["g_attn"] = rel_err(grads[0], ref_grads[0]), rel_err(grads[2], ref_grads[2])
    row["g_loc"] = rel_err(grads[1] * ~kink, ref_grads[1] * ~kink)
    row["g_loc_all"] = rel_err(grads[1], ref_grads[1])
    row["kink_samples"] = f"{int(kink.sum())}/{kink.numel()}"
    tol = REL_TOL[dtype_name] if impl != "reference" else max(REL_TOL[dtype_name], 2e-2)
    errs = [row["fwd"], row["g_value"], row["g_loc"], row["g_attn"]]
    row["ok"] = all(e <= tol for e in errs) and row.get("nan_left", 0) == 0 and row.get("public_matches_kernel", True)
    RESULTS["correctness"].append(row)
    log(
        f"check {label:<18} {dtype_name} {impl:<13} fwd {row['fwd']:.1e} gv {row['g_value']:.1e} "
        f"gl {row['g_loc']:.1e} (all {row['g_loc_all']:.1e}, kinks {row['kink_samples']}) ga {row['g_attn']:.1e} "
        f"{'ok' if row['ok'] else 'FAIL'}"
    )


def determinism_check():
    B, M, D = (1, 2, 4) if DRY_RUN else (4, 8, 32)
    value, loc, attn = make_inputs(YCBV, B, None, M, D, 4, "encoder", torch.float32)
    grad_out = torch.randn(B, loc.shape[1], M * D, device=DEVICE)
    shapes_t = torch.tensor(YCBV, device=DEVICE)
    res = {}
    for det in (True, False):
        runs = [
            kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=det)[0]
            for _ in range(3)
        ]
        res["deterministic" if det else "atomic"] = all(torch.equal(runs[0], r) for r in runs[1:])
    RESULTS["bitwise_reproducible_grad_value"] = res
    log(f"grad_value bitwise reproducible over 3 runs: {res}")


# ----------------------------------------------------------------------------- 3. timings (4. the sweep: benchmarks.gpu_deformable_sweep)
def time_variant(shape_name, dtype_name, impl, copy_bw):
    levels, B, Q, M, D, P, kind = SHAPES[shape_name]
    dtype = DTYPES[dtype_name]
    value, loc, attn = make_inputs(levels, B, Q, M, D, P, kind, dtype)
    grad_out = torch.randn(B, loc.shape[1], M * D, device=DEVICE).to(dtype)
    name, det = call(impl)
    shapes_t = torch.tensor(levels, device=DEVICE)
    starts = attnops.deformable.level_start_index_from_shapes(levels, torch.device(DEVICE))
    spatial = shapes_t if name == "triton" else levels  # tensor: the Deformable DETR convention
    heavy = name == "reference"
    v, l, a = (t.clone().requires_grad_() for t in (value, loc, attn))

    def fwd():
        return attnops.ms_deform_attn(value, spatial, starts, loc, attn, impl=name)

    def fwd_bwd():
        out = attnops.ms_deform_attn(v, spatial, starts, l, a, impl=name)
        return torch.autograd.grad(out, (v, l, a), grad_out)

    row = {"shape": shape_name, "dtype": dtype_name, "impl": impl}
    with deterministic_mode(det), torch.no_grad():
        row["fwd_ms"] = bench_ms(fwd, heavy)
    with deterministic_mode(det):
        row["fwd_bwd_ms"] = bench_ms(fwd_bwd, heavy)
    if name == "triton":
        row["kernel_fwd_ms"] = bench_ms(lambda: kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn))
        row["kernel_bwd_ms"] = bench_ms(
            lambda: kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=det)
        )
    nbytes = input_bytes(value, loc, attn)
    row["floor_ms"] = nbytes / copy_bw * 1e3
    # against the floor: the kernel alone for triton (the public call adds ~tens of us of
    # Python: validation and dispatch), the whole call for the others
    row["x_floor"] = row.get("kernel_fwd_ms", row["fwd_ms"]) / row["floor_ms"]
    RESULTS["timings"].append(row)
    log(
        f"time {shape_name:<23} {dtype_name} {impl:<13} fwd {row['fwd_ms']:8.3f} ms  fwd+bwd {row['fwd_bwd_ms']:8.3f} ms"
        f"  floor {row['floor_ms']:.3f} ms (x{row['x_floor']:.2f})"
        + (f"  kernels {row['kernel_fwd_ms']:.3f} / {row['kernel_bwd_ms']:.3f} ms" if "kernel_fwd_ms" in row else "")
    )
    del value, loc, attn, v, l, a, grad_out
    empty_cache()


# ----------------------------------------------------------------------------- report
def tables(copy_bw):
    lines = [
        f"\n## deformable attention on {device_name()} (torch {torch.__version__}, "
        f"triton {triton.__version__}); copy bandwidth {copy_bw / 1e9:.0f} GB/s\n"
    ]
    bad = [r for r in RESULTS["correctness"] if not r["ok"]]
    lines.append(
        f"correctness: {len(RESULTS['correctness']) - len(bad)}/{len(RESULTS['correctness'])} variants ok "
        f"(rel. norm error vs fp64; tol fp32 1e-5, fp16 2e-3, bf16 1e-2; NaN-poisoned outputs)"
    )
    worst = {}
    for r in RESULTS["correctness"]:
        key = (r["dtype"], r["impl"])
        worst[key] = max(worst.get(key, 0.0), r["fwd"], r["g_value"], r["g_loc"], r["g_attn"])
    lines.append("worst rel err: " + ", ".join(f"{d}/{i} {e:.1e}" for (d, i), e in sorted(worst.items())))
    for r in bad:
        lines.append(f"  FAIL {r}")
    lines.append(f"bitwise reproducible grad_value (3 runs): {RESULTS.get('bitwise_reproducible_grad_value')}")
    lines.append("")
    lines.append(
        "(fwd, fwd+bwd: public ms_deform_attn call; x ref: speed-up over the reference; fwd/floor: forward "
        "time / DRAM floor, kernel only for triton; kern: launcher only)"
    )
    lines.append(
        "| shape | dtype | impl | fwd ms | fwd+bwd ms | fwd x ref | f+b x ref | fwd/floor | kern fwd | kern bwd |"
    )
    lines.append("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    refs = {(r["shape"], r["dtype"]): r for r in RESULTS["timings"] if r["impl"] == "reference"}
    for r in RESULTS["timings"]:
        ref = refs.get((r["shape"], r["dtype"]))
        sf = f"{ref['fwd_ms'] / r['fwd_ms']:.1f}" if ref else "-"
        sb = f"{ref['fwd_bwd_ms'] / r['fwd_bwd_ms']:.1f}" if ref else "-"
        kf = f"{r['kernel_fwd_ms']:.3f}" if "kernel_fwd_ms" in r else ""
        kb = f"{r['kernel_bwd_ms']:.3f}" if "kernel_bwd_ms" in r else ""
        lines.append(
            f"| {r['shape']} | {r['dtype']} | {r['impl']} | {r['fwd_ms']:.3f} | {r['fwd_bwd_ms']:.3f} | "
            f"{sf} | {sb} | {r['x_floor']:.2f} | {kf} | {kb} |"
        )
    lines.extend(sweep_lines())
    if RESULTS["errors"]:
        lines.append(f"\n{len(RESULTS['errors'])} variant(s) FAILED:")
        for e in RESULTS["errors"]:
            lines.append(f"- {e['label']}: {e['error'][:200]}")
    lines.append(f"\ntotal {time.time() - T0:.0f} s")
    return "\n".join(lines)


def main():
    if not torch.cuda.is_available() and not DRY_RUN:
        print("no CUDA device: nothing to do (BENCH_DRY_RUN=1 smoke-tests the script on a CPU)")
        return 1
    torch.manual_seed(0)
    RESULTS["env"] = dict(
        device=device_name(), torch=torch.__version__, triton=triton.__version__, python=platform.python_version()
    )
    log(f"{RESULTS['env']}")
    copy_bw = guarded("copy bandwidth", copy_bandwidth) or 3.0e12
    RESULTS["copy_bandwidth_Bps"] = copy_bw
    log(f"copy bandwidth {copy_bw / 1e9:.0f} GB/s")

    impls = ["reference", "torch", "triton-det", "triton-atomic"]
    checks = {
        "ycbv-enc b1 P4": (YCBV, 1, None, 8, 32, 4, "encoder"),
        "ycbv-enc b1 P16": (YCBV, 1, None, 8, 32, 16, "encoder"),
        "coco-enc b1 P4": (COCO, 1, None, 8, 32, 4, "encoder"),
        "ycbv-dec b2 Q60": (YCBV, 2, 60, 8, 32, 4, "decoder"),
        "odd D5 M1 L3 P3": ([(7, 1), (1, 9), (5, 6)], 3, None, 1, 5, 3, "uniform-wide"),
    }
    if DRY_RUN:
        checks = {k: (levels, 1, Q and 3, 2, 4, min(P, 2), kind) for k, (levels, B, Q, M, D, P, kind) in checks.items()}
        checks["odd D5 M1 L3 P3"] = ([(3, 1), (1, 4), (2, 3)], 1, None, 1, 5, 3, "uniform-wide")
    for label, spec in checks.items():
        for dtype_name in DTYPES:
            guarded(f"check {label} {dtype_name}", check_case, label, *spec, dtype_name, impls)
    guarded("determinism", determinism_check)

    for shape_name in TIMED_SHAPES:
        for dtype_name in DTYPES:
            for impl in impls:
                if shape_name.endswith("uniform") and impl in ("reference", "torch"):
                    continue
                if time.time() - T0 > BUDGET_S - 120 and impl in ("reference", "torch"):
                    continue
                guarded(f"time {shape_name} {dtype_name} {impl}", time_variant, shape_name, dtype_name, impl, copy_bw)

    sweeps = [
        ("ycbv-enc b8 P4", "fp32", True),
        ("ycbv-enc b8 P4", "bf16", True),
        ("ycbv-enc b8 P16", "bf16", False),
        ("ycbv-enc b8 P16", "fp32", False),
        ("coco-enc b2 P4", "fp32", False),
        ("coco-enc b2 P4", "bf16", False),
    ]
    for shape_name, dtype_name, with_backward in sweeps:
        if dtype_name not in DTYPES or shape_name not in TIMED_SHAPES or not SWEEP:
            continue
        if time.time() - T0 > BUDGET_S:
            log("time budget reached: sweep cut short")
            break
        guarded(f"sweep {shape_name} {dtype_name}", sweep, shape_name, dtype_name, with_backward)

    report = tables(copy_bw)
    out_dir = os.environ.get("OUT")
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "gpu_deformable.json"), "w") as f:
            json.dump(RESULTS, f, indent=1, default=str)
        if os.environ.get("BENCH_MD", "1") == "1":  # the tables also end the printed log
            with open(os.path.join(out_dir, "gpu_deformable.md"), "w") as f:
                f.write(report + "\n")
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
