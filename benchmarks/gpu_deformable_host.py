"""Host time of deformable attention at the decoder shape: where a small call's time goes.

Run on the GPU machine, from the repository root: ``python -m benchmarks.gpu_deformable_host``
(under a minute). At ``ycbv-dec b8 Q60`` (60 queries, the four YCB-V levels, 8 heads x 32, 4
points; fp32 unless ``BENCH_DTYPE``) and, for contrast, ``ycbv-enc b8 P4`` (the list-shapes
call and the reference only):

1. **wall per call**: 500 back-to-back calls, one synchronisation at the end, divided by 500
   — what a decoder layer loop pays — for the forward and for forward + ``autograd.grad``;
2. **kernel time**: CUDA-event median of the same call (``triton.testing.do_bench``), so wall
   minus kernel is the host's share where the host is the bound;
3. **profile**: ``torch.profiler`` self CPU time of the top entries over 100 forward+backward
   calls of the public call, per call;
4. **CUDA graph**: forward + backward captured once with ``torch.cuda.graph`` and replayed on
   new inputs copied into the captured buffers; the replay must equal an eager call;
5. **chained calls**: ``k`` calls on their own inputs (a decoder's ``k`` layers) and one
   ``autograd.grad`` over all of them, for ``k = 1`` and ``k = 6``. ``(T_6 − T_1) / 5`` is what one
   more call adds to a backward that runs anyway (what a DETR decoder pays per layer), and
   ``T_1`` minus that is what every ``autograd.grad`` pays once whatever it differentiates. The
   same for ``x * 2`` on a tensor of the output's size, the cheapest node autograd can run.

Variants: the public call ``attnops.ms_deform_attn(impl="triton")`` with spatial shapes as a
list and as a device tensor, the list call again with Triton's own launch path instead of
``attnops.triton_launch``'s cached one (what the cached launch buys) and validated and selected
on every call instead of remembered (``attnops.deformable.call_cache``: what that buys), the
``attnops::ms_deform_attn`` op called directly, and the ``reference`` (``grid_sample``) as
PyTorch's own anchor. ``BENCH_DRY_RUN=1`` runs tiny shapes
on the CPU under the Triton interpreter (numbers meaningless, code paths not). The markdown
table comes last; ``$OUT/gpu_deformable_host.json`` gets every figure when ``OUT`` is set.
"""

from __future__ import annotations

import json
import os
import time

# first: in a dry run it sets TRITON_INTERPRET before Triton is imported
from .gpu_deformable_harness import DEVICE, DRY_RUN, SHAPES, device_name, do_bench, guarded, log, make_inputs

# isort: split
import torch

from attnops import ms_deform_attn
from attnops.deformable import shapes_as_tensor
from attnops.deformable.call_cache import call_cache
from attnops.triton_launch import cached_launches

from .common import autograd_breakdown, capture_cuda_graph

CALLS = 3 if DRY_RUN else 500
DTYPE = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[os.environ.get("BENCH_DTYPE", "fp32")]
RESULTS: dict = {"device": None, "rows": [], "profile": {}, "graph": {}, "chained": []}


def sync() -> None:
    if DEVICE == "cuda":
        torch.cuda.synchronize()


#: the public call with Triton's own launch path (``kernel[grid]``) instead of the cached one
PLAIN = "attnops list shapes, plain launches"
#: the public call validated and selected every call (``attnops.deformable.call_cache`` off)
VALIDATED = "attnops list shapes, validated every call"


#: the shapes timed with every variant; the others with ENCODER_VARIANTS only
DECODER_SHAPES = ("ycbv-dec b8 Q60",)
ENCODER_VARIANTS = ("attnops list shapes", "reference")


def variants(levels):
    """name → f(value, loc, attn) -> out, for the public call and the op."""
    shapes_t = shapes_as_tensor(levels, torch.device(DEVICE))
    cpu_kernel = "triton"  # CPU tensors (dry run) run the kernels under the interpreter
    return {
        "attnops list shapes": lambda v, loc, a: ms_deform_attn(v, levels, None, loc, a, impl="triton"),
        PLAIN: lambda v, loc, a: ms_deform_attn(v, levels, None, loc, a, impl="triton"),
        VALIDATED: lambda v, loc, a: ms_deform_attn(v, levels, None, loc, a, impl="triton"),
        "attnops tensor shapes": lambda v, loc, a: ms_deform_attn(v, shapes_t, None, loc, a, impl="triton"),
        "op direct": lambda v, loc, a: torch.ops.attnops.ms_deform_attn(v, shapes_t, loc, a, cpu_kernel, True),
        "reference": lambda v, loc, a: ms_deform_attn(v, levels, None, loc, a, impl="reference"),
    }


def wall_us(fn, calls: int = CALLS) -> float:
    fn()
    fn()
    sync()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    sync()
    return (time.perf_counter() - start) / calls * 1e6


def measure_shape(name: str) -> None:
    levels, B, Q, M, D, P, kind = SHAPES[name]
    value, loc, attn = make_inputs(levels, B, Q, M, D, P, kind, DTYPE)
    value, loc, attn = (t.requires_grad_() for t in (value, loc, attn))
    grad = torch.randn(value.shape[0], loc.shape[1], M * D, device=DEVICE, dtype=DTYPE)
    for vname, f in variants(levels).items():
        if name not in DECODER_SHAPES and vname not in ENCODER_VARIANTS:
            continue  # host variants matter at the decoder shape; the encoder is for contrast

        def fwd(f=f):
            with torch.no_grad():
                return f(value, loc, attn)

        def fwd_bwd(f=f):
            return torch.autograd.grad(f(value, loc, attn), (value, loc, attn), grad)

        def fwd_bwd_one_thread(f=f):  # the backward on the calling thread: no device-thread hand-over
            with torch.autograd.set_multithreading_enabled(False):
                return fwd_bwd(f)

        calls = CALLS if vname != "reference" else (50 if DEVICE == "cuda" else 3)
        # the backward too: it launches inside autograd.grad
        with cached_launches(vname != PLAIN), call_cache(vname != VALIDATED):
            row = dict(
                shape=name,
                variant=vname,
                fwd_wall_us=wall_us(fwd, calls),
                fb_wall_us=wall_us(fwd_bwd, calls),
                fb_wall_threads_off_us=wall_us(fwd_bwd_one_thread, calls),
                fwd_kernel_us=1e3 * do_bench(fwd),
                fb_kernel_us=1e3 * do_bench(fwd_bwd),
            )
        RESULTS["rows"].append(row)
        log(
            f"{name} {vname}: fwd {row['fwd_wall_us']:.0f} us wall / {row['fwd_kernel_us']:.0f} us events, "
            f"fwd+bwd {row['fb_wall_us']:.0f} / {row['fb_kernel_us']:.0f}, "
            f"device threads off {row['fb_wall_threads_off_us']:.0f} us wall"
        )


def profile_decoder() -> None:
    levels, B, Q, M, D, P, kind = SHAPES["ycbv-dec b8 Q60"]
    value, loc, attn = (t.requires_grad_() for t in make_inputs(levels, B, Q, M, D, P, kind, DTYPE))
    grad = torch.randn(B, loc.shape[1], M * D, device=DEVICE, dtype=DTYPE)

    def step():
        out = ms_deform_attn(value, levels, None, loc, attn, impl="triton")
        return torch.autograd.grad(out, (value, loc, attn), grad)

    for _ in range(5):
        step()
    sync()
    n = 10 if DRY_RUN else 100
    acts = [torch.profiler.ProfilerActivity.CPU] + ([torch.profiler.ProfilerActivity.CUDA] if DEVICE == "cuda" else [])
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(n):
            step()
        sync()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:12]
    RESULTS["profile"] = {e.key: round(e.self_cpu_time_total / n, 1) for e in events}
    log("profile, self CPU us per forward+backward call:")
    for key, us in RESULTS["profile"].items():
        log(f"  {us:8.1f}  {key}")


def cuda_graph() -> None:
    """Capture forward + backward once; replay on new inputs; compare with eager."""
    if DEVICE != "cuda":
        RESULTS["graph"] = {"skipped": "no CUDA device"}
        log("cuda graph: skipped (no CUDA device)")
        return
    levels, B, Q, M, D, P, kind = SHAPES["ycbv-dec b8 Q60"]
    value, loc, attn = (t.requires_grad_() for t in make_inputs(levels, B, Q, M, D, P, kind, DTYPE))
    grad = torch.randn(B, loc.shape[1], M * D, device=DEVICE, dtype=DTYPE)

    def step():
        out = ms_deform_attn(value, levels, None, loc, attn, impl="triton")
        return (out, *torch.autograd.grad(out, (value, loc, attn), grad))

    graph, captured = capture_cuda_graph(step)
    new = make_inputs(levels, B, Q, M, D, P, kind, DTYPE, seed=1)
    with torch.no_grad():
        for t, n in zip((value, loc, attn), new):
            t.copy_(n)
    graph.replay()
    eager = step()
    err = max(((c - e).abs().max() / e.abs().max().clamp_min(1e-30)).item() for c, e in zip(captured, eager))
    replay_us = wall_us(graph.replay)
    RESULTS["graph"] = {"max_rel_err": err, "replay_wall_us": replay_us}
    log(f"cuda graph: forward+backward replay {replay_us:.1f} us per call, max rel err vs eager {err:.2e}")


def breakdown_decoder() -> None:
    """The autograd layers and a Python profile of one decoder call (benchmarks.common)."""
    levels, B, Q, M, D, P, kind = SHAPES["ycbv-dec b8 Q60"]
    value, loc, attn = (t.requires_grad_() for t in make_inputs(levels, B, Q, M, D, P, kind, DTYPE))
    grad = torch.randn(B, loc.shape[1], M * D, device=DEVICE, dtype=DTYPE)
    result = autograd_breakdown(
        lambda: ms_deform_attn(value, levels, None, loc, attn, impl="triton"),
        (value, loc, attn),
        grad,
        DEVICE,
        calls=10 if DRY_RUN else 300,
    )
    RESULTS["breakdown"] = result
    for name, us in result["rows_us"].items():
        log(f"ycbv-dec b8 Q60 {name}: {us:.1f} us per call")
    log("python profile (device threads off), own us per forward+backward call:")
    for name, us in result["python_profile_us"]:
        log(f"  {us:8.1f}  {name}")


def chained_calls() -> None:
    """Forward + one ``autograd.grad`` over ``k`` calls, each on its own inputs (module docstring, 5)."""
    levels, B, Q, M, D, P, kind = SHAPES["ycbv-dec b8 Q60"]
    K = 6
    sets = [[t.requires_grad_() for t in make_inputs(levels, B, Q, M, D, P, kind, DTYPE, seed=i)] for i in range(K)]
    grad = torch.randn(B, sets[0][1].shape[1], M * D, device=DEVICE, dtype=DTYPE)
    xs = [torch.randn_like(grad).requires_grad_() for _ in range(K)]

    def attention(i):
        value, loc, attn = sets[i]
        return ms_deform_attn(value, levels, None, loc, attn, impl="triton")

    ops = {"attnops list shapes": (attention, sets), "x * 2": (lambda i: xs[i] * 2, [[x] for x in xs])}
    for name, (call, leaves) in ops.items():
        for threads in (True, False):

            def step(k, call=call, leaves=leaves, threads=threads):
                with torch.autograd.set_multithreading_enabled(threads):
                    outs = [call(i) for i in range(k)]
                    return torch.autograd.grad(outs, [t for s in leaves[:k] for t in s], [grad] * k)

            one, six = wall_us(lambda: step(1)), wall_us(lambda: step(K))
            per_call = (six - one) / (K - 1)
            row = dict(
                op=name, device_threads=threads, one_us=one, six_us=six, per_call_us=per_call, fixed_us=one - per_call
            )
            RESULTS["chained"].append(row)
            log(
                f"chained {name}, device threads {'on' if threads else 'off'}: 1 call {one:.1f} us, {K} calls "
                f"{six:.1f} us: {per_call:.1f} us a further call, {one - per_call:.1f} us once per autograd.grad"
            )


def main() -> int:
    RESULTS["device"] = device_name()
    log(f"deformable host time · {RESULTS['device']} · torch {torch.__version__} · {DTYPE}")
    for name in ("ycbv-dec b8 Q60", "ycbv-enc b8 P4"):
        guarded(f"timing {name}", measure_shape, name)
    guarded("profile", profile_decoder)
    guarded("breakdown", breakdown_decoder)
    guarded("cuda graph", cuda_graph)
    guarded("chained calls", chained_calls)
    if os.environ.get("OUT"):
        with open(os.path.join(os.environ["OUT"], "gpu_deformable_host.json"), "w") as f:
            json.dump(RESULTS, f, indent=1)
    print(
        "\n| shape | variant | fwd wall µs | fwd events µs | fwd+bwd wall µs | fwd+bwd events µs "
        "| fwd+bwd wall µs, device threads off |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in RESULTS["rows"]:
        print(
            f"| {r['shape']} | {r['variant']} | {r['fwd_wall_us']:.1f} | {r['fwd_kernel_us']:.1f} | "
            f"{r['fb_wall_us']:.1f} | {r['fb_kernel_us']:.1f} | {r['fb_wall_threads_off_us']:.1f} |"
        )
    print("\n| op | device threads | 1 call µs | 6 calls µs | a further call µs | once per `autograd.grad` µs |")
    print("|---|---|---:|---:|---:|---:|")
    for r in RESULTS["chained"]:
        print(
            f"| {r['op']} | {'on' if r['device_threads'] else 'off'} | {r['one_us']:.1f} | {r['six_us']:.1f} | "
            f"{r['per_call_us']:.1f} | {r['fixed_us']:.1f} |"
        )
    expected = len(variants([(1, 1)])) + len(ENCODER_VARIANTS)
    ok = len(RESULTS["rows"]) == expected and len(RESULTS["chained"]) == 4
    ok = ok and ("max_rel_err" in RESULTS["graph"] or DEVICE != "cuda")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
