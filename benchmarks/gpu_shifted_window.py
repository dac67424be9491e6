"""Shifted-window attention on one GPU: correctness of the Triton kernels, then timings.

Run on the GPU machine, from the repository root::

    python -m benchmarks.gpu_shifted_window --json gpu_shifted_window.json

(about 2-3 minutes on an H100, Triton compilation included). Steps, each guarded (a failure is
printed and the rest goes on):

1. correctness: ``triton`` (the kernels, outputs and gradients pre-filled with NaN, and the
   public call through autograd) and ``sdpa`` in fp32 and bf16, forward and the four
   gradients against the fp64 reference (relative norm error), at reduced batches of the
   timed shapes plus an odd one; and a bitwise-reproducibility check of the backward;
2. timings (median of CUDA-event timings after warm-up, ``triton.testing.do_bench``, L2
   flushed before each run) of the forward and forward+backward (gradients of q, k, v and the
   bias table) of ``reference``, ``sdpa`` and ``triton`` in bf16 and fp32, at the Swin-T
   stage-1 shape of a 480x640 image (B=8, 120x160 tokens, 3 heads x 32, window 7, shift 3)
   and at every Swin stage of posehead's ``model_a`` at its benchmark configuration
   (``posehead.models.BENCHMARK``: 96x128 images, batch 8, both shifts); plus the peak memory
   a forward allocates beyond its output (``torch.cuda.max_memory_allocated``) and, for the
   Triton launchers alone, the ratio to the DRAM floor (q, k, v read and the output written
   once, at the measured device-to-device copy bandwidth);
3. a sweep of the Triton blockings (windows per program x warps) at the Swin-T shape;
4. posehead ``model_a`` forward fps at batch 8 under bf16 autocast, the same weights with
   the ``sdpa`` and the ``triton`` shifted-window attention, eager (and ``triton-plain``:
   Triton's own launch path instead of ``attnops.triton_launch``'s cached one) and under CUDA
   graphs (``torch.compile(mode="reduce-overhead")``; eager only in a dry run).

``--budget-s`` (default 150) is the time after which optional work (the sweep, the reference
timings) is skipped. ``--dry-run`` smoke-tests the script on a CPU: Triton interpreter, tiny
shapes, fp32 only, one plain wall-clock run per timing (numbers meaningless, code paths not).
The markdown tables come last; ``--json PATH`` writes every number.
"""

from __future__ import annotations

import os
import sys

# first: a dry run needs TRITON_INTERPRET before Triton (or an attnops kernel) is imported
DRY_RUN = "--dry-run" in sys.argv[1:] or os.environ.get("BENCH_DRY_RUN") == "1"
if DRY_RUN:
    os.environ["TRITON_INTERPRET"] = "1"

# isort: split
import argparse  # noqa: E402
import contextlib  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402

import torch  # noqa: E402
import triton  # noqa: E402
from triton.testing import do_bench as _triton_do_bench  # noqa: E402

import attnops  # noqa: E402
from attnops.shifted_window import ShiftedWindowAttention  # noqa: E402
from attnops.shifted_window import triton_kernels as kernels  # noqa: E402
from attnops.shifted_window.reference import shifted_window_attention_reference  # noqa: E402
from posehead.models import BENCHMARK, build_model, get_config  # noqa: E402

from .common import autograd_breakdown, capture_cuda_graph, rel_err  # noqa: E402

DEVICE = "cpu" if DRY_RUN else "cuda"
F64 = torch.float64
DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32} if not DRY_RUN else {"fp32": torch.float32}
REL_TOL = {"fp32": 1e-5, "bf16": 1e-2}
#: "triton-op" is the same kernels through the torch.library op (the route torch.compile takes,
#: and every eager call's route before the eager autograd.Function): host cost side by side
#: "triton-plain" is "triton" with every kernel launched by plain ``kernel[grid]`` instead of
#: attnops.triton_launch.CachedKernel's cached runner: what the cached launch buys, side by side
IMPLS = ("reference", "sdpa", "triton", "triton-plain", "triton-op")
#: float32 only: the kernels with true-fp32 (IEEE, FMA-unit) tile products instead of the
#: default three-pass TF32 (attnops.shifted_window.triton_common.FP32_DOTS), side by side
FP32_ONLY_IMPLS = ("triton-ieee",)
#: also timed with autograd's device threads off and replayed from a CUDA graph
HOST_FREE_IMPLS = ("sdpa", "triton")
T0 = time.time()
RESULTS: dict = {"correctness": [], "timings": [], "sweep": [], "model_fps": [], "profiles": {}, "errors": []}


def log(msg: str) -> None:
    print(f"[{time.time() - T0:6.1f}s] {msg}", flush=True)


def guarded(label, fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except Exception as exc:  # one variant failing must not stop the others
        text = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
        log(f"FAILED {label}: {text}")
        RESULTS["errors"].append({"label": label, "error": text, "traceback": traceback.format_exc()[-3000:]})
        return None


def bench_ms(fn, heavy=False) -> float:
    """Median ms of ``fn()``: CUDA events after warm-up, L2 flushed (one wall-clock run in a dry run)."""
    if DRY_RUN:
        start = time.perf_counter()
        fn()
        return (time.perf_counter() - start) * 1e3
    return _triton_do_bench(fn, warmup=10 if heavy else 25, rep=50 if heavy else 100, return_mode="median")


# ----------------------------------------------------------------------------- shapes
def model_a_stages(batch: int) -> dict[str, tuple]:
    """(B, heads, H, W, d, window, shift) of every Swin block of posehead's model_a at the
    benchmark configuration, as its encoder builds them (posehead.models.encoders)."""
    c = get_config("model_a", **BENCHMARK)
    stride, w = c.strides[0], c.window_size
    assert isinstance(w, int)
    head_dim = c.d_model // c.n_heads
    H, W = c.image_size[0] // stride, c.image_size[1] // stride
    shapes = {}
    for i, dim in enumerate(c.swin_dims_resolved):
        if i:
            H, W = -(-H // 2), -(-W // 2)
        for shift in (0, w // 2):
            shapes[f"model_a s{i} {H}x{W} shift{shift}"] = (batch, max(1, dim // head_dim), H, W, head_dim, w, shift)
    return shapes


SWIN_T = {"swin-t stage1 480x640": (8, 3, 120, 160, 32, 7, 3)}
if DRY_RUN:
    SWIN_T = {"swin-t stage1 (dry)": (1, 2, 9, 11, 4, 4, 2)}
    MODEL_A = {"model_a s0 (dry)": (1, 2, 5, 6, 4, 7, 3), "model_a s3 (dry)": (1, 2, 3, 4, 4, 7, 0)}
else:
    MODEL_A = model_a_stages(8)
TIMED = {**SWIN_T, **MODEL_A}


def make_inputs(B, heads, H, W, d, w, dtype, seed=0):
    gen = torch.Generator(device=DEVICE).manual_seed(seed)
    q, k, v = (torch.randn(B, heads, H, W, d, generator=gen, device=DEVICE).to(dtype) for _ in range(3))
    table = (0.02 * torch.randn(heads, (2 * w - 1) ** 2, generator=gen, device=DEVICE)).to(dtype)
    return q, k, v, table


@contextlib.contextmanager
def fp32_dots(impl):
    """Run ``impl`` with its float32 dot precision ("triton-ieee": IEEE, else the default)."""
    from attnops.shifted_window import triton_common

    before = triton_common.FP32_DOTS
    triton_common.FP32_DOTS = "ieee" if impl == "triton-ieee" else before
    try:
        yield
    finally:
        triton_common.FP32_DOTS = before


@contextlib.contextmanager
def launch_mode(impl):
    """Run ``impl`` with plain Triton launches ("triton-plain") or cached ones (everything else)."""
    from attnops.triton_launch import cached_launches

    with cached_launches(impl != "triton-plain"):
        yield


def call(impl, q, k, v, w, s, table):
    if impl in ("triton-ieee", "triton-plain"):
        impl = "triton"
    if impl == "triton-op":
        return torch.ops.attnops.shifted_window_attention(q, k, v, w, s, table, "torch", True)
    return attnops.shifted_window_attention(q, k, v, w, s, table, impl=impl)


# ----------------------------------------------------------------------------- 0. bandwidth
def copy_bandwidth() -> float:
    """Device-to-device copy bandwidth, bytes read + written per second: the DRAM floor below."""
    n = 2**16 if DRY_RUN else 2**28  # 1 GiB of fp32
    src = torch.randn(n, device=DEVICE)
    dst = torch.empty_like(src)
    ms = bench_ms(lambda: dst.copy_(src))
    return 2 * n * 4 / (ms * 1e-3)


# ----------------------------------------------------------------------------- 1. correctness
def check_case(label, spec, dtype_name):
    B, heads, H, W, d, w, s = spec
    dtype = DTYPES[dtype_name]
    q, k, v, table = make_inputs(min(B, 2), heads, H, W, d, w, dtype, seed=1)
    grad_out = torch.randn_like(q)
    leaves = [t.detach().to(F64).requires_grad_() for t in (q, k, v, table)]
    ref = shifted_window_attention_reference(*leaves[:3], w, s, leaves[3])
    ref_grads = torch.autograd.grad(ref, leaves, grad_out.to(F64))
    ref = ref.detach()
    for impl in ("sdpa", "triton"):
        row = {"case": label, "dtype": dtype_name, "impl": impl}
        if impl == "triton":  # the kernels into NaN-filled outputs: every element must be written
            out = kernels.token_major_empty(*q.shape, dtype, DEVICE).fill_(math.nan)
            kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table, out=out)
            bufs = tuple(kernels.token_major_empty(*q.shape, dtype, DEVICE).fill_(math.nan) for _ in range(3))
            kern_grads = kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table, out=bufs)
            row["nan_left"] = int(out.isnan().sum()) + sum(int(g.isnan().sum()) for g in kern_grads)
        args = [t.clone().requires_grad_() for t in (q, k, v, table)]
        pub = call(impl, *args[:3], w, s, args[3])
        grads = torch.autograd.grad(pub, args, grad_out)
        if impl == "triton":
            row["public_matches_kernel"] = bool(torch.equal(pub, out)) and all(
                torch.equal(a, b) for a, b in zip(grads, kern_grads)
            )
        row["fwd"] = rel_err(pub, ref)
        for name, g, r in zip(("dq", "dk", "dv", "dbias"), grads, ref_grads):
            row[name] = rel_err(g, r)
        errs = [row[n] for n in ("fwd", "dq", "dk", "dv", "dbias")]
        tol = REL_TOL[dtype_name]
        row["ok"] = (
            all(e <= tol * 2 for e in errs) and row.get("nan_left", 0) == 0 and row.get("public_matches_kernel", True)
        )
        RESULTS["correctness"].append(row)
        log(
            f"check {label:<28} {dtype_name} {impl:<6} fwd {row['fwd']:.1e} dq {row['dq']:.1e} dk {row['dk']:.1e} "
            f"dv {row['dv']:.1e} dbias {row['dbias']:.1e} {'ok' if row['ok'] else 'FAIL'}"
        )


def determinism_check():
    B, heads, H, W, d, w, s = next(iter(SWIN_T.values()))
    q, k, v, table = make_inputs(B, heads, H, W, d, w, next(iter(DTYPES.values())))
    grad_out = torch.randn_like(q)
    runs = [kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table) for _ in range(3)]
    same = all(torch.equal(a, b) for other in runs[1:] for a, b in zip(runs[0], other))
    RESULTS["bitwise_reproducible_backward"] = same
    log(f"triton backward bitwise reproducible over 3 runs: {same}")


# ----------------------------------------------------------------------------- 2. timings
def forward_peak_extra_bytes(fn, out_bytes: int) -> int | None:
    """Peak memory one forward allocates beyond its output (None off CUDA)."""
    if DEVICE != "cuda":
        return None
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    before = torch.cuda.memory_allocated()
    out = fn()
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated() - before
    del out
    return peak - out_bytes


def time_variant(label, spec, dtype_name, impl):
    B, heads, H, W, d, w, s = spec
    q, k, v, table = make_inputs(B, heads, H, W, d, w, DTYPES[dtype_name])
    grad_out = torch.randn_like(q)
    leaves = [t.clone().requires_grad_() for t in (q, k, v, table)]

    def fwd():
        with torch.no_grad():
            return call(impl, q, k, v, w, s, table)

    def fwd_bwd():
        out = call(impl, *leaves[:3], w, s, leaves[3])
        return torch.autograd.grad(out, leaves, grad_out)

    heavy = impl == "reference"
    row = {"shape": label, "dtype": dtype_name, "impl": impl, "spec": spec}
    row["fwd_ms"] = bench_ms(fwd, heavy)
    row["fwd_bwd_ms"] = bench_ms(fwd_bwd, heavy)
    if impl in HOST_FREE_IMPLS:
        # the same call without autograd's device-thread hand-over, and without any host cost
        # (replayed from a CUDA graph): what the implementations cost where the host is not the bound
        def fwd_bwd_one_thread():
            with torch.autograd.set_multithreading_enabled(False):
                return fwd_bwd()

        row["fwd_bwd_threads_off_ms"] = bench_ms(fwd_bwd_one_thread)
        for key, fn in (("graph_fwd_ms", fwd), ("graph_fwd_bwd_ms", fwd_bwd)) if not DRY_RUN else ():
            replay = guarded(f"graph {label} {dtype_name} {impl} {key}", graphed, fn)
            if replay is not None:
                row[key] = bench_ms(replay)
    row["fwd_extra_bytes"] = forward_peak_extra_bytes(fwd, q.numel() * q.element_size())
    if impl in (
        "triton",
        "triton-ieee",
        "triton-plain",
    ):  # the launchers alone: the public call adds validation and dispatch
        row["kernel_fwd_ms"] = bench_ms(lambda: kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table))
        row["kernel_bwd_ms"] = bench_ms(
            lambda: kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table)
        )
    # the DRAM floor of the forward: q, k, v read once, the output written once, at copy speed
    row["fwd_floor_ms"] = 4 * q.numel() * q.element_size() / RESULTS["copy_bandwidth_Bps"] * 1e3
    RESULTS["timings"].append(row)
    extra = row["fwd_extra_bytes"]
    log(
        f"time {label:<28} {dtype_name} {impl:<9} fwd {row['fwd_ms']:8.3f} ms  fwd+bwd {row['fwd_bwd_ms']:8.3f} ms"
        + (f"  fwd extra {extra / 2**20:.1f} MiB" if extra is not None else "")
        + (f"  kernels {row['kernel_fwd_ms']:.3f} / {row['kernel_bwd_ms']:.3f} ms" if "kernel_fwd_ms" in row else "")
    )


def graphed(fn):
    """``fn`` captured once in a CUDA graph (:func:`benchmarks.common.capture_cuda_graph`); returns the replay."""
    return capture_cuda_graph(fn)[0].replay


# ----------------------------------------------------------------------------- 3. sweep
def sweep(label, spec, dtype_name, budget_s):
    """The launchers at every (warps, pipeline stages, windows per program) blocking."""
    B, heads, H, W, d, w, s = spec
    q, k, v, table = make_inputs(B, heads, H, W, d, w, DTYPES[dtype_name])
    grad_out = torch.randn_like(q)
    variants = [(4, 2)] if DRY_RUN else [(4, 1), (4, 2), (8, 1), (8, 2)]
    for (warps, stages), per_program in itertools.product(variants, (1, 2, 4) if DRY_RUN else (1, 2, 4, 8, 16)):
        if time.time() - T0 > budget_s:
            log("time budget reached: sweep cut short")
            return
        cfg = kernels.KernelConfig(windows_per_program=per_program, num_warps=warps, num_stages=stages)
        row = dict(shape=label, dtype=dtype_name, windows_per_program=per_program, num_warps=warps, num_stages=stages)
        row["fwd_ms"] = bench_ms(
            lambda cfg=cfg: kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table, config=cfg)
        )
        row["bwd_ms"] = bench_ms(
            lambda cfg=cfg: kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table, config=cfg)
        )
        RESULTS["sweep"].append(row)
        log(
            f"sweep {label} {dtype_name} warps {warps} stages {stages} windows/program {per_program:>2}: "
            f"fwd {row['fwd_ms']:.3f} bwd {row['bwd_ms']:.3f} ms"
        )


# ----------------------------------------------------------------------------- 4. model fps
def model_fps():
    from posehead.measure import measure_fps

    batch, size = (1, (32, 32)) if DRY_RUN else (8, tuple(BENCHMARK["image_size"]))
    torch.manual_seed(0)
    model = build_model("model_a", **BENCHMARK).eval()
    images = torch.rand(batch, 3, *size)
    K = torch.tensor([[500.0, 0, size[1] / 2], [0, 500.0, size[0] / 2], [0, 0, 1]]).expand(batch, 3, 3).clone()
    dtype = "float32" if DRY_RUN else "bfloat16"
    outputs = {}
    # eager, then CUDA graphs (torch.compile "reduce-overhead", what posehead's --compile flag
    # uses): eager Model-A is bound by its host launches, the graphs show what the kernels buy
    for mode in ("off",) if DRY_RUN else ("off", "reduce-overhead"):
        for impl in ("sdpa", "triton", "triton-plain") if mode == "off" else ("sdpa", "triton"):
            for m in model.modules():
                if isinstance(m, ShiftedWindowAttention):
                    m.impl = "triton" if impl == "triton-plain" else impl
            torch._dynamo.reset()  # a compiled model must not keep the other impl's graph
            with launch_mode(impl):
                r = measure_fps(model, images, K, DEVICE, dtype, max_seconds=0.2 if DRY_RUN else 3.0, compile=mode)
            if mode == "off" and impl != "triton-plain":
                with torch.no_grad(), torch.autocast(DEVICE, dtype=torch.bfloat16, enabled=not DRY_RUN):
                    outputs[impl] = model(images.to(DEVICE), K.to(DEVICE))["pred_logits"].float()
            row = {"impl": impl, "batch": batch, "dtype": dtype, "compile": mode, "fps": r["fps"]}
            row["median_ms"] = r["median_s"] * 1e3
            RESULTS["model_fps"].append(row)
            log(
                f"model_a forward batch {batch} {dtype} compile={mode} shifted_window={impl}: {r['fps']:.0f} fps "
                f"({row['median_ms']:.2f} ms)"
            )
    # the same weights either way: the class logits agree to the dtype's rounding
    diff = ((outputs["sdpa"] - outputs["triton"]).abs().max() / outputs["sdpa"].abs().max()).item()
    RESULTS["model_logits_rel_diff"] = diff
    log(f"model_a pred_logits sdpa vs triton: max |diff| / max |logit| {diff:.1e}")


# ----------------------------------------------------------------------------- 5. profiles
def _profile(fn, calls: int, top: int = 8) -> dict:
    """Self CPU and CUDA time per call of the ``top`` costliest events of ``fn`` (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile

    for _ in range(3):
        fn()
    if not DRY_RUN:
        torch.cuda.synchronize()
    activities = [ProfilerActivity.CPU] + ([] if DRY_RUN else [ProfilerActivity.CUDA])
    with profile(activities=activities) as prof:
        for _ in range(calls):
            fn()
        if not DRY_RUN:
            torch.cuda.synchronize()
    events = prof.key_averages()
    cpu = sorted(events, key=lambda e: -e.self_cpu_time_total)[:top]
    cuda_attr = "self_device_time_total" if hasattr(events[0], "self_device_time_total") else "self_cuda_time_total"
    dev = sorted(events, key=lambda e: -getattr(e, cuda_attr))[:top]
    total_dev = sum(getattr(e, cuda_attr) for e in events) / calls
    return {
        "self_cpu_us": [(e.key, e.self_cpu_time_total / calls) for e in cpu],
        "self_cuda_us": [(e.key, getattr(e, cuda_attr) / calls) for e in dev if getattr(e, cuda_attr) > 0],
        "total_cuda_us": total_dev,
    }


def _log_profile(name: str, prof: dict) -> None:
    RESULTS["profiles"][name] = prof
    log(f"profile {name}: kernels {prof['total_cuda_us']:.1f} us per call; self CPU us per call:")
    for key, us in prof["self_cpu_us"]:
        log(f"    {us:9.1f}  {key[:90]}")
    log("  self CUDA us per call:")
    for key, us in prof["self_cuda_us"]:
        log(f"    {us:9.1f}  {key[:90]}")


def _host_us(fn, calls: int = 300) -> float:
    """Host microseconds per back-to-back call of ``fn`` (no sync inside the loop: while the GPU
    keeps up, this is the Python and launch cost alone)."""
    for _ in range(5):
        fn()
    if not DRY_RUN:
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    host = (time.perf_counter() - start) / calls * 1e6
    if not DRY_RUN:
        torch.cuda.synchronize()
    return host


def _with_backward(body):
    """An autograd.Function: ``a * 1`` forward, ``body(grad)`` as its backward (run where
    autograd runs backwards: its CUDA device thread unless multithreading is off)."""

    class WithBackward(torch.autograd.Function):
        @staticmethod
        def forward(ctx, a):
            return a * 1

        @staticmethod
        def backward(ctx, g):
            return body(g)

    return WithBackward


def _OpsInBackward(n_ops: int):
    def body(g):
        for _ in range(n_ops):
            g = g + 0
        return g

    return _with_backward(body)


def _host_us_inside_a_backward(steps: dict, threads: bool, calls: int) -> dict:
    """name -> :func:`_host_us` of each step, timed inside one autograd backward: on autograd's
    CUDA device thread (``threads``) or on the calling thread. The hand-over is paid once per
    backward, so these are the steps' own costs on that thread."""
    found: dict = {}

    def body(g):
        found.update((name, _host_us(fn, calls)) for name, fn in steps.items())
        return g

    leaf = torch.randn(8, device=DEVICE, requires_grad=True)
    with torch.autograd.set_multithreading_enabled(threads):
        torch.autograd.grad(_with_backward(body).apply(leaf), leaf, torch.ones_like(leaf))
    return found


def _probe_function(backward_body):
    """An autograd.Function: the Triton forward (no bias), and ``backward_body(q, k, v, grad)``."""

    class Probe(torch.autograd.Function):
        @staticmethod
        def forward(ctx, q, k, v, w, s):
            ctx.save_for_backward(q, k, v)
            ctx.w, ctx.s = w, s
            return kernels.shifted_window_attention_forward_triton(q, k, v, w, s, None)

        @staticmethod
        def backward(ctx, grad):
            q, k, v = ctx.saved_tensors
            return (*backward_body(q, k, v, grad, ctx.w, ctx.s), None, None)

    return Probe


def device_thread_probe(spec, dtype) -> None:
    """Which part of a backward pays for autograd's device thread: the same forward, and a
    backward that returns ready gradients, only allocates them, only launches the kernel into
    ready buffers, or does both (the real one); each with device threads on and off."""
    B, heads, H, W, d, w, s = spec
    q, k, v, _ = make_inputs(B, heads, H, W, d, w, dtype)
    grad_out = torch.randn_like(q)
    leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    ready = kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, None)[:3]

    def alloc(q, k, v, g, w, s):
        return [kernels.token_major_empty(*q.shape, q.dtype, q.device) for _ in "qkv"]

    bodies = {
        "returns ready gradients": lambda q, k, v, g, w, s: ready,
        "allocates them only": alloc,
        "launches into ready buffers": lambda q, k, v, g, w, s: kernels.shifted_window_attention_backward_triton(
            g, q, k, v, w, s, None, out=ready
        )[:3],
        "allocates and launches (the real one)": lambda q, k, v, g, w, s: (
            kernels.shifted_window_attention_backward_triton(g, q, k, v, w, s, None)[:3]
        ),
    }
    RESULTS["device_thread_probe"] = {}
    for name, body in bodies.items():
        probe = _probe_function(body)
        for threads in (True, False):
            with torch.autograd.set_multithreading_enabled(threads):
                us = _host_us(
                    lambda probe=probe: torch.autograd.grad(probe.apply(*leaves, w, s), leaves, grad_out),
                    10 if DRY_RUN else 300,
                )
            RESULTS["device_thread_probe"][f"{name}, device threads {threads}"] = us
            log(f"probe: forward + a backward that {name}, device threads {'on' if threads else 'off'}: {us:.1f} us")


def host_breakdown():
    """Host time of each layer of a small call (model_a's stage-0 shape, bf16), so the closing
    note can say where an eager forward+backward's host time goes."""
    from attnops.shifted_window import triton_backward as tb
    from attnops.shifted_window import triton_common as tc
    from attnops.shifted_window import triton_forward as tf

    label, spec = list(MODEL_A.items())[1] if not DRY_RUN else list(MODEL_A.items())[0]
    B, heads, H, W, d, w, s = spec
    dtype = torch.bfloat16 if not DRY_RUN else torch.float32
    q, k, v, table = make_inputs(B, heads, H, W, d, w, dtype)
    grad_out = torch.randn_like(q)
    leaves = [t.clone().requires_grad_() for t in (q, k, v, table)]
    out = kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table)
    cfg_f = tc.forward_config(B * -(-H // w) * -(-W // w), heads, w, q.dtype)
    sizes_f, meta_f, groups_f = tc._common_args(q, w, s, (q, k, v, out), cfg_f)
    args_f = (q, k, v, table, out, *q.stride(), *k.stride(), *v.stride(), *out.stride(), *sizes_f)
    dq, dk, dv = (tc.token_major_empty(B, heads, H, W, d, q.dtype, q.device) for _ in range(3))
    cfg_b = tc.backward_config(B * -(-H // w) * -(-W // w), heads, w, q.dtype)
    sizes_b, meta_b, groups_b = tc._common_args(q, w, s, (q, k, v, grad_out, dq), cfg_b)
    N = w * w
    partial = torch.zeros(groups_b, heads, N * N + 1, dtype=torch.float32, device=q.device)
    args_b = (q, k, v, table, grad_out, dq, dk, dv, partial)
    args_b += (*q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dq.stride(), *sizes_b)

    def public_fwd():
        with torch.no_grad():
            return call("triton", q, k, v, w, s, table)

    def fwd_bwd():
        o = call("triton", *leaves[:3], w, s, leaves[3])
        return torch.autograd.grad(o, leaves, grad_out)

    x = torch.randn(4, device=DEVICE, requires_grad=True)
    rows = {
        "public forward, no_grad (validate, select, eager route)": public_fwd,
        "public forward + autograd.grad": fwd_bwd,
        "forward launcher": lambda: kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table),
        "forward kernel[grid](...) alone": lambda: tf._swin_attn_fwd_kernel[(groups_f * heads,)](
            *args_f, HAS_BIAS=True, **meta_f
        ),
        "forward CachedKernel launch (what the launcher uses)": lambda: tf._swin_attn_fwd_launch[(groups_f * heads,)](
            *args_f, HAS_BIAS=True, **meta_f
        ),
        "backward launcher": lambda: kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table),
        "backward kernel[grid](...) alone": lambda: tb._swin_attn_bwd_kernel[(groups_b * heads,)](
            *args_b, HAS_BIAS=True, **meta_b
        ),
        "bias gradient from the partial sums": lambda: tb.bias_grad_from_pairs(partial.sum(0), w),
        "three token-major empties": lambda: [
            tc.token_major_empty(B, heads, H, W, d, q.dtype, q.device) for _ in "qkv"
        ],
        "autograd.grad of x * 2 (autograd's floor)": lambda: torch.autograd.grad(x * 2, x, x),
        # controls for the inside-a-backward rows: Python alone, and one CUDA runtime query
        "pure Python, sum(range(1000))": lambda: sum(range(1000)),
        "torch.cuda.current_stream()": torch.cuda.current_stream if not DRY_RUN else lambda: None,
    }
    # a candidate: Triton's compiled kernel launched directly (no argument binding, no
    # specialisation key, no cache lookup per call), checked against the launcher first
    try:
        fn_f = tf._swin_attn_fwd_kernel
        compiled = fn_f[(groups_f * heads,)](*args_f, HAS_BIAS=True, **meta_f)
        constexprs = dict(meta_f, HAS_BIAS=True)
        full = list(args_f) + [constexprs[name] for name in fn_f.arg_names[len(args_f) :]]
        runner = compiled[(groups_f * heads, 1, 1)]
        want = out.clone()
        out.fill_(float("nan"))
        runner(*full)
        same = bool(torch.equal(out, want))
        log(f"host {label} CompiledKernel runner writes the launcher's output bit for bit: {same}")
        if same:
            rows["forward CompiledKernel runner (candidate)"] = lambda: runner(*full)
    except Exception as exc:  # a Triton version without this path: the other rows stand
        log(f"host {label} CompiledKernel runner unavailable: {type(exc).__name__}: {exc}")
    RESULTS["host_breakdown"] = {"shape": label, "dtype": str(dtype)}
    for name, fn in rows.items():
        us = _host_us(fn, 20 if DRY_RUN else 300)
        RESULTS["host_breakdown"][name] = us
        log(f"host {label} {name}: {us:.1f} us per call")
    # the launch rows again inside a backward: is a launch itself slower on autograd's device thread?
    launch_rows = {n: f for n, f in rows.items() if "autograd" not in n and not n.startswith("public")}
    for threads in (True, False):
        for name, us in _host_us_inside_a_backward(launch_rows, threads, 20 if DRY_RUN else 300).items():
            RESULTS["host_breakdown"][f"{name}, inside a backward, device threads {threads}"] = us
            log(f"host {label} {name}, inside a backward, device threads {'on' if threads else 'off'}: {us:.1f} us")
    result = autograd_breakdown(
        lambda: call("triton", *leaves[:3], w, s, leaves[3]), leaves, grad_out, DEVICE, calls=10 if DRY_RUN else 300
    )
    RESULTS["host_breakdown"]["autograd"] = result
    for name, us in result["rows_us"].items():
        log(f"host {label} {name}: {us:.1f} us per call")
    no_bias = autograd_breakdown(
        lambda: call("triton", *leaves[:3], w, s, None), leaves[:3], grad_out, DEVICE, calls=10 if DRY_RUN else 300
    )
    RESULTS["host_breakdown"]["autograd_no_bias"] = no_bias
    for name, us in no_bias["rows_us"].items():
        log(f"host {label} no bias: {name}: {us:.1f} us per call")
    device_thread_probe(spec, dtype)
    # does a backward's host time grow with its op count only on autograd's device thread?
    for n_ops in (1, 8):
        y = torch.randn(64, device=DEVICE, requires_grad=True)
        ops = _OpsInBackward(n_ops)
        for threads in (True, False):
            with torch.autograd.set_multithreading_enabled(threads):
                us = _host_us(lambda ops=ops, y=y: torch.autograd.grad(ops.apply(y), y, y), 10 if DRY_RUN else 300)
            RESULTS["host_breakdown"][f"backward of {n_ops} small ops, device threads {threads}"] = us
            log(f"host backward of {n_ops} small torch ops, device threads {'on' if threads else 'off'}: {us:.1f} us")
    log("python profile (device threads off), own us per forward+backward call:")
    for name, us in result["python_profile_us"]:
        log(f"  {us:8.1f}  {name}")


def profiles():
    """Where a small call's host time goes (the op route against the eager route), and what a
    model_a forward spends its kernel time on."""
    label, spec = list(MODEL_A.items())[1] if not DRY_RUN else list(MODEL_A.items())[0]
    B, heads, H, W, d, w, s = spec
    q, k, v, table = make_inputs(B, heads, H, W, d, w, torch.bfloat16 if not DRY_RUN else torch.float32)
    grad_out = torch.randn_like(q)
    leaves = [t.clone().requires_grad_() for t in (q, k, v, table)]
    for impl in ("triton", "triton-op", "sdpa"):

        def fwd_bwd(impl=impl):
            out = call(impl, *leaves[:3], w, s, leaves[3])
            return torch.autograd.grad(out, leaves, grad_out)

        _log_profile(f"{label} fwd+bwd {impl}", _profile(fwd_bwd, 20))
    batch, size = (1, (32, 32)) if DRY_RUN else (8, tuple(BENCHMARK["image_size"]))
    torch.manual_seed(0)
    model = build_model("model_a", **BENCHMARK).eval().to(DEVICE)
    images = torch.rand(batch, 3, *size, device=DEVICE)
    K = torch.tensor([[500.0, 0, size[1] / 2], [0, 500.0, size[0] / 2], [0, 0, 1]], device=DEVICE).expand(batch, 3, 3)
    for m in model.modules():
        if isinstance(m, ShiftedWindowAttention):
            m.impl = "triton"

    def forward():
        with torch.no_grad(), torch.autocast(DEVICE, dtype=torch.bfloat16, enabled=not DRY_RUN):
            return model(images, K)

    _log_profile(f"model_a forward b{batch} bf16 triton", _profile(forward, 5, top=12))


def launch_once():
    """Each Triton kernel launched once at Swin-T stage 1 (bf16, then fp32), for Nsight Compute:
    ``ncu --kernel-name regex:_swin_attn --section SpeedOfLight --section Occupancy
    --section ComputeWorkloadAnalysis python -m benchmarks.gpu_shifted_window --parts once``."""
    ((label, spec),) = SWIN_T.items()
    B, heads, H, W, d, w, s = spec
    for dtype_name in DTYPES:
        q, k, v, table = make_inputs(B, heads, H, W, d, w, DTYPES[dtype_name])
        kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table)
        kernels.shifted_window_attention_backward_triton(torch.randn_like(q), q, k, v, w, s, table)
        if not DRY_RUN:
            torch.cuda.synchronize()
        log(f"once {label} {dtype_name}: forward and backward kernels launched")


# ----------------------------------------------------------------------------- report
def model_attention_share() -> dict | None:
    """Amdahl's bound on what the window kernel can buy model_a: the graphed forwards of its
    eight window-attention calls (one per model_a stage and shift, batch 8, bf16) against the
    graphed model_a forward, sdpa and triton (None until both parts have run)."""
    rows = {(r["shape"], r["impl"]): r for r in RESULTS["timings"] if r["dtype"] == "bf16" and "graph_fwd_ms" in r}
    model = {r["impl"]: r["median_ms"] for r in RESULTS["model_fps"] if r["compile"] == "reduce-overhead"}
    try:
        sums = {impl: sum(rows[(label, impl)]["graph_fwd_ms"] for label in MODEL_A) for impl in ("sdpa", "triton")}
        m_sdpa, m_triton = model["sdpa"], model["triton"]
    except KeyError:
        return None
    share = dict(sdpa_ms=sums["sdpa"], triton_ms=sums["triton"], model_sdpa_ms=m_sdpa, model_triton_ms=m_triton)
    share["bound"] = m_sdpa / (m_sdpa - sums["sdpa"] + sums["triton"])
    share["measured"] = m_sdpa / m_triton
    RESULTS["model_attention_share"] = share
    return share


def device_name() -> str:
    return "CPU (dry run)" if DRY_RUN else torch.cuda.get_device_name()


def tables() -> str:
    lines = [
        f"\n## shifted-window attention on {device_name()} (torch {torch.__version__}, triton {triton.__version__}); "
        f"copy bandwidth {RESULTS['copy_bandwidth_Bps'] / 1e9:.0f} GB/s\n"
    ]
    rows = RESULTS["correctness"]
    bad = [r for r in rows if not r["ok"]]
    lines.append(
        f"correctness: {len(rows) - len(bad)}/{len(rows)} variants ok (rel. norm error of the output and "
        "dq, dk, dv, dbias vs fp64; tol fp32 2e-5, bf16 2e-2; triton outputs NaN-poisoned)"
    )
    worst: dict = {}
    for r in rows:
        key = (r["dtype"], r["impl"])
        worst[key] = max(worst.get(key, 0.0), *(r[n] for n in ("fwd", "dq", "dk", "dv", "dbias")))
    lines.append("worst rel err: " + ", ".join(f"{d}/{i} {e:.1e}" for (d, i), e in sorted(worst.items())))
    lines.extend(f"  FAIL {r}" for r in bad)
    lines.append(f"triton backward bitwise reproducible (3 runs): {RESULTS.get('bitwise_reproducible_backward')}\n")
    lines.append(
        "(public shifted_window_attention calls; x sdpa: speed-up over sdpa; fwd extra: peak memory a forward "
        "allocates beyond its output; kern: the triton launchers alone)\n"
    )
    lines.append(
        "| shape | dtype | impl | fwd ms | fwd+bwd ms | fwd x sdpa | f+b x sdpa | fwd extra MiB "
        "| kern fwd / bwd ms | kern fwd / floor |"
    )
    lines.append("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    base = {(r["shape"], r["dtype"]): r for r in RESULTS["timings"] if r["impl"] == "sdpa"}
    for r in RESULTS["timings"]:
        b = base.get((r["shape"], r["dtype"]))
        sf = f"{b['fwd_ms'] / r['fwd_ms']:.2f}" if b else "-"
        sb = f"{b['fwd_bwd_ms'] / r['fwd_bwd_ms']:.2f}" if b else "-"
        extra = "-" if r["fwd_extra_bytes"] is None else f"{r['fwd_extra_bytes'] / 2**20:.1f}"
        kern = f"{r['kernel_fwd_ms']:.3f} / {r['kernel_bwd_ms']:.3f}" if "kernel_fwd_ms" in r else ""
        floor = f"{r['kernel_fwd_ms'] / r['fwd_floor_ms']:.1f}" if "kernel_fwd_ms" in r else ""
        lines.append(
            f"| {r['shape']} | {r['dtype']} | {r['impl']} | {r['fwd_ms']:.3f} | {r['fwd_bwd_ms']:.3f} | "
            f"{sf} | {sb} | {extra} | {kern} | {floor} |"
        )
    host_free = [r for r in RESULTS["timings"] if "fwd_bwd_threads_off_ms" in r]
    if host_free:
        lines.append(
            "\n(where the host is not the bound: forward+backward with autograd's device threads off, and "
            "forward / forward+backward replayed from a CUDA graph; x sdpa as above)\n"
        )
        lines.append(
            "| shape | dtype | impl | f+b threads off ms | x sdpa | graph fwd ms | x sdpa | graph f+b ms | x sdpa |"
        )
        lines.append("|---|---|---|---:|---:|---:|---:|---:|---:|")
        free_base = {(r["shape"], r["dtype"]): r for r in host_free if r["impl"] == "sdpa"}
        for r in host_free:
            b = free_base.get((r["shape"], r["dtype"]), {})
            cells = []
            for key in ("fwd_bwd_threads_off_ms", "graph_fwd_ms", "graph_fwd_bwd_ms"):
                mine, theirs = r.get(key), b.get(key)
                cells.append("-" if mine is None else f"{mine:.3f}")
                cells.append(f"{theirs / mine:.2f}" if mine and theirs else "-")
            lines.append(f"| {r['shape']} | {r['dtype']} | {r['impl']} | " + " | ".join(cells) + " |")
    share = model_attention_share()
    if share:
        lines.append(
            f"\nmodel_a's eight window-attention calls (bf16, graph forward rows above): sdpa {share['sdpa_ms']:.3f} ms, "
            f"triton {share['triton_ms']:.3f} ms, of a graphed model_a forward of {share['model_sdpa_ms']:.3f} ms "
            f"(sdpa): swapping the kernel can make model_a at most {share['bound']:.2f}x faster; measured "
            f"{share['measured']:.2f}x (graphs, triton {share['model_triton_ms']:.3f} ms)"
        )
    if RESULTS["sweep"]:
        lines.append("\n| sweep shape | dtype | warps | stages | windows/program | kernel fwd ms | kernel bwd ms |")
        lines.append("|---|---|---:|---:|---:|---:|---:|")
        for r in RESULTS["sweep"]:
            lines.append(
                f"| {r['shape']} | {r['dtype']} | {r['num_warps']} | {r['num_stages']} | {r['windows_per_program']} "
                f"| {r['fwd_ms']:.3f} | {r['bwd_ms']:.3f} |"
            )
    if RESULTS["model_fps"]:
        lines.append("\n| model | batch | dtype | compile | shifted_window impl | fps | ms / batch |")
        lines.append("|---|---:|---|---|---|---:|---:|")
        for r in RESULTS["model_fps"]:
            lines.append(
                f"| model_a (BENCHMARK) | {r['batch']} | {r['dtype']} | {r['compile']} | {r['impl']} | {r['fps']:.0f} "
                f"| {r['median_ms']:.2f} |"
            )
        lines.append(
            f"\npred_logits sdpa vs triton: max |diff| / max |logit| {RESULTS.get('model_logits_rel_diff', math.nan):.1e}"
        )
    if RESULTS["errors"]:
        lines.append(f"\n{len(RESULTS['errors'])} variant(s) FAILED:")
        lines.extend(f"- {e['label']}: {e['error'][:200]}" for e in RESULTS["errors"])
    lines.append(f"\ntotal {time.time() - T0:.0f} s")
    return "\n".join(lines)


PARTS = ("checks", "time", "sweep", "model", "host", "profiles", "once")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.gpu_shifted_window", description=__doc__.split("\n")[0])
    parser.add_argument("--json", metavar="PATH", help="write every result to this JSON file")
    parser.add_argument("--budget-s", type=float, default=150.0, help="skip optional work after this many seconds")
    parser.add_argument("--dry-run", action="store_true", help="smoke-test on a CPU (Triton interpreter, tiny shapes)")
    parser.add_argument(
        "--parts",
        default=",".join(p for p in PARTS if p != "once"),
        help=f"comma-separated subset of {','.join(PARTS)} (default all but once, the launches for ncu)",
    )
    parser.add_argument(
        "--impls",
        default=",".join(IMPLS + FP32_ONLY_IMPLS),
        help="comma-separated implementations the time part runs (default all)",
    )
    args = parser.parse_args(argv)
    args.impls = [i.strip() for i in args.impls.split(",") if i.strip()]
    if set(args.impls) - set(IMPLS + FP32_ONLY_IMPLS):
        known = ",".join(IMPLS + FP32_ONLY_IMPLS)
        parser.error(
            f"--impls: expected names of {known}, got {','.join(sorted(set(args.impls) - set(known.split(','))))}"
        )
    args.parts = {p.strip() for p in args.parts.split(",") if p.strip()}
    if args.parts - set(PARTS):
        parser.error(f"--parts: expected names of {','.join(PARTS)}, got {','.join(sorted(args.parts - set(PARTS)))}")
    if args.json:  # fail now, not after the run
        with open(args.json, "a"):
            pass
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if not DRY_RUN and not torch.cuda.is_available():
        print("no CUDA device: nothing to do (--dry-run smoke-tests the script on a CPU)")
        return 1
    torch.manual_seed(0)
    RESULTS["env"] = dict(
        device=device_name(), torch=torch.__version__, triton=triton.__version__, python=platform.python_version()
    )
    log(f"{RESULTS['env']}")
    RESULTS["copy_bandwidth_Bps"] = guarded("copy bandwidth", copy_bandwidth) or 3.0e12
    log(f"copy bandwidth {RESULTS['copy_bandwidth_Bps'] / 1e9:.0f} GB/s")
    checks = {**SWIN_T, **dict(list(MODEL_A.items())[:2]), "odd d5 w4 s2": (2, 3, 9, 13, 5, 4, 2)}
    if DRY_RUN:
        checks["odd d5 w4 s2"] = (1, 2, 5, 7, 5, 4, 2)
    if "checks" in args.parts:
        for label, spec in checks.items():
            for dtype_name in DTYPES:
                guarded(f"check {label} {dtype_name}", check_case, label, spec, dtype_name)
        guarded("determinism", determinism_check)
    if "time" in args.parts:
        for label, spec in TIMED.items():
            for dtype_name in DTYPES:
                for impl in IMPLS + (FP32_ONLY_IMPLS if dtype_name == "fp32" else ()):
                    if impl not in args.impls:
                        continue
                    if impl == "reference" and time.time() - T0 > args.budget_s - 60:
                        continue
                    with fp32_dots(impl), launch_mode(impl):
                        guarded(f"time {label} {dtype_name} {impl}", time_variant, label, spec, dtype_name, impl)
    if "sweep" in args.parts:
        for label, spec in SWIN_T.items():
            for dtype_name in DTYPES:
                if time.time() - T0 > args.budget_s:
                    log("time budget reached: sweep skipped")
                    break
                guarded(f"sweep {label} {dtype_name}", sweep, label, spec, dtype_name, args.budget_s)
    if "model" in args.parts:
        guarded("model fps", model_fps)
    if "host" in args.parts:
        guarded("host breakdown", host_breakdown)
    if "profiles" in args.parts:
        guarded("profiles", profiles)
    if "once" in args.parts:
        guarded("launch once", launch_once)
    report = tables()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(RESULTS, f, indent=1, default=str)
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
