"""Where the host time of one deformable attention call goes, at the decoder shape.

Run on the GPU machine: ``python benchmarks/deformable_host.py`` (under a minute). At
``ycbv-dec b8 Q60`` (60 queries, the ycbv value) the kernels take tens of microseconds and
the call is bound by its Python and launch overhead. This prints, per call, the host time
of each layer of the public ``attnops.ms_deform_attn`` path, each timed alone back to back
(``time.perf_counter`` over many calls, one synchronisation at the end, so the GPU never
holds the host back), and the GPU time of the two kernels (CUDA events):

* ``validate``: :func:`attnops.deformable.check_ms_deform_inputs` (metadata checks);
* ``select``: the registry's choice of implementation for the inputs;
* ``launch forward`` / ``launch backward``: the Triton launchers called directly;
* ``op forward`` / ``op backward``: ``torch.ops.attnops.ms_deform_attn`` under ``no_grad``
  (dispatch, the op's own validation, the launch), and the backward op called directly;
* ``public forward`` / ``public forward+backward``: the whole call, and with
  ``torch.autograd.grad``.

Then the top entries of a ``torch.profiler`` table of the public forward+backward (self CPU
time), and of a ``cProfile`` of it (Python functions, internal time). ``BENCH_DRY_RUN=1`` smoke-tests it on a CPU under the Triton interpreter (tiny
shapes; the numbers mean nothing).
"""

from __future__ import annotations

import cProfile
import os
import pstats
import sys
import time

DRY_RUN = os.environ.get("BENCH_DRY_RUN") == "1"
if DRY_RUN:
    os.environ["TRITON_INTERPRET"] = "1"

import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import attnops  # noqa: E402
from attnops.deformable import check_ms_deform_inputs, level_start_index_from_shapes  # noqa: E402
from attnops.deformable import triton as kernels  # noqa: E402
from attnops.registry import select  # noqa: E402
from gpu_deformable import DEVICE, SHAPES, do_bench, make_inputs  # noqa: E402

SHAPE = "ycbv-dec b8 Q60"


def host_us(fn, calls: int) -> float:
    """Host microseconds per call of ``fn``, run ``calls`` times back to back after a warm-up."""
    for _ in range(max(3, calls // 10)):
        fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    elapsed = time.perf_counter() - start
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return elapsed / calls * 1e6


def main() -> int:
    if not torch.cuda.is_available() and not DRY_RUN:
        print("no CUDA device: nothing to do (BENCH_DRY_RUN=1 smoke-tests the script on a CPU)")
        return 1
    calls = 3 if DRY_RUN else 500
    levels, B, Q, M, D, P, kind = SHAPES[SHAPE]
    value, loc, attn = make_inputs(levels, B, Q, M, D, P, kind, torch.float32)
    grad_out = torch.randn(B, loc.shape[1], M * D, device=DEVICE)
    shapes_t = torch.tensor(levels, device=DEVICE)
    starts = level_start_index_from_shapes(levels, torch.device(DEVICE))
    v, l, a = (t.clone().requires_grad_() for t in (value, loc, attn))
    inputs = {"value": value, "sampling_locations": loc, "attention_weights": attn,
              "spatial_shapes": shapes_t, "level_start_index": starts}

    def public_forward():
        with torch.no_grad():
            return attnops.ms_deform_attn(value, shapes_t, starts, loc, attn, impl="triton")

    def public_forward_backward():
        out = attnops.ms_deform_attn(v, shapes_t, starts, l, a, impl="triton")
        return torch.autograd.grad(out, (v, l, a), grad_out)

    def op_forward():
        with torch.no_grad():
            return torch.ops.attnops.ms_deform_attn(value, shapes_t, loc, attn)

    steps = {
        "validate": lambda: check_ms_deform_inputs(value, shapes_t, starts, loc, attn),
        "select": lambda: select("deformable", "triton", inputs),
        "launch forward": lambda: kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn),
        "launch backward": lambda: kernels.ms_deform_attn_backward_triton(
            grad_out, value, shapes_t, loc, attn, deterministic=False),
        "op forward": op_forward,
        "op backward": lambda: torch.ops.attnops.ms_deform_attn_backward(grad_out, value, shapes_t, loc, attn, False),
        "public forward": public_forward,
        "public forward+backward": public_forward_backward,
    }
    name = "CPU (dry run)" if DRY_RUN else torch.cuda.get_device_name()
    print(f"{name}, torch {torch.__version__}, {SHAPE}, fp32, host time per call over {calls} calls")
    print("| step | host us / call |")
    print("|---|---:|")
    for label, fn in steps.items():
        print(f"| {label} | {host_us(fn, calls):.1f} |", flush=True)
    fwd_kernel = do_bench(lambda: kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn))
    bwd_kernel = do_bench(lambda: kernels.ms_deform_attn_backward_triton(
        grad_out, value, shapes_t, loc, attn, deterministic=False))
    print(f"GPU time (CUDA events, median): forward kernel {fwd_kernel * 1e3:.1f} us, "
          f"backward kernels {bwd_kernel * 1e3:.1f} us")

    activities = [torch.profiler.ProfilerActivity.CPU]
    with torch.profiler.profile(activities=activities) as prof:
        for _ in range(calls):
            public_forward_backward()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))

    profile = cProfile.Profile()
    profile.enable()
    for _ in range(calls):
        public_forward_backward()
    profile.disable()
    pstats.Stats(profile, stream=sys.stdout).sort_stats("tottime").print_stats(20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
