"""Which step of a Triton launch is slow on autograd's CUDA device thread?

A backward that makes one Triton launch costs ~430 µs more on autograd's device thread than on
the calling thread (H100, ``benchmarks.gpu_shifted_window --parts host``), of which the
hand-over explains ~145 µs. This script times each step of a launch (``kernel[grid]``,
``attnops.triton_launch.CachedKernel``, Triton's compiled runner and its parts, a few torch
calls) in a loop of ``CALLS`` calls, per call, on the calling thread and inside an autograd
backward with device threads on (the backward runs on autograd's device thread) and off (it
runs on the calling thread). The hand-over is paid once per backward, so the figures are each
step's own cost on each thread. Last, the device-thread loop again with a 10× shorter GIL
switch interval (does a GIL hand-over matter?).

Run on the GPU machine, from the repository root (under a minute)::

    python -m benchmarks.gpu_launch_thread

``BENCH_DRY_RUN=1`` runs it on the CPU under the Triton interpreter (no device thread there:
the code paths, not the numbers). The markdown table comes last.
"""

from __future__ import annotations

import os
import sys
import threading
import time

DRY_RUN = os.environ.get("BENCH_DRY_RUN") == "1"
if DRY_RUN:
    os.environ["TRITON_INTERPRET"] = "1"

# isort: split
import torch  # noqa: E402
import triton  # noqa: E402
import triton.language as tl  # noqa: E402

from attnops.triton_launch import CachedKernel  # noqa: E402

DEVICE = "cpu" if DRY_RUN else "cuda"
CALLS = 5 if DRY_RUN else 200
N = 4096


@triton.jit
def _add_one(x_ptr, y_ptr, n, BLOCK: tl.constexpr):
    i = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    tl.store(y_ptr + i, tl.load(x_ptr + i, mask=i < n) + 1, mask=i < n)


def launch_steps() -> dict:
    """name -> a call of no arguments: the steps of a launch of ``_add_one`` and some anchors."""
    x = torch.randn(N, device=DEVICE)
    y = torch.empty_like(x)
    grid = (N // 1024,)
    cached = CachedKernel(_add_one)
    compiled = _add_one[grid](x, y, N, BLOCK=1024)
    steps = {
        "kernel[grid](...)": lambda: _add_one[grid](x, y, N, BLOCK=1024),
        "CachedKernel[grid](...)": lambda: cached[grid](x, y, N, BLOCK=1024),
        "torch add_": lambda: y.add_(1.0),
        "torch.empty": lambda: torch.empty(N, device=DEVICE),
        "perf_counter()": time.perf_counter,
        "python: sum(range(50))": lambda: sum(range(50)),
    }
    if DRY_RUN:
        return steps
    from triton.runtime import driver

    runner = compiled[(grid[0], 1, 1)]
    stream = driver.active.get_current_stream(torch.cuda.current_device())
    steps["torch.cuda.current_device()"] = torch.cuda.current_device
    steps["compiled runner(*args, BLOCK)"] = lambda: runner(x, y, N, 1024)
    steps["driver.active.get_current_device()"] = lambda: driver.active.get_current_device()
    steps["driver.active.get_current_stream(d)"] = lambda: driver.active.get_current_stream(0)
    steps["compiled.launch_metadata(...)"] = lambda: compiled.launch_metadata((grid[0], 1, 1), stream, x, y, N, 1024)
    try:  # the C launcher itself, stream fixed (Triton 3.x layout; skipped where it differs)
        run, function, packed = compiled.run, compiled.function, compiled.packed_metadata
        run(grid[0], 1, 1, stream, function, packed, None, None, None, x, y, N, 1024)
        steps["compiled.run (C launcher)"] = lambda: run(
            grid[0], 1, 1, stream, function, packed, None, None, None, x, y, N, 1024
        )
    except Exception as exc:
        print(f"no C-launcher step: {type(exc).__name__}: {exc}")
    return steps


def per_call_us(fn, calls: int = CALLS) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def in_backward(steps: dict, threads: bool) -> tuple[str, dict]:
    """Each step timed inside one backward; returns (the thread it ran on, name -> µs)."""
    found: dict = {}

    class Probe(torch.autograd.Function):
        @staticmethod
        def forward(ctx, a):
            return a * 1

        @staticmethod
        def backward(ctx, g):
            found.clear()
            found["thread"] = threading.current_thread().name
            for name, fn in steps.items():
                found[name] = per_call_us(fn)
            return g

    leaf = torch.randn(8, device=DEVICE, requires_grad=True)
    with torch.autograd.set_multithreading_enabled(threads):
        for _ in range(2):  # the second is kept: first-use costs out of the way
            torch.autograd.grad(Probe.apply(leaf), leaf, torch.ones_like(leaf))
    thread = found.pop("thread")
    return thread, dict(found)


def main() -> int:
    device = "CPU (dry run)" if DRY_RUN else torch.cuda.get_device_name()
    print(f"launch steps by thread · {device} · torch {torch.__version__} · triton {triton.__version__}")
    steps = launch_steps()
    columns = {"calling thread": {name: per_call_us(fn) for name, fn in steps.items()}}
    for threads in (True, False):
        thread, found = in_backward(steps, threads)
        columns[f"backward, device threads {'on' if threads else 'off'} ({thread})"] = found
    before = sys.getswitchinterval()
    sys.setswitchinterval(before / 10)
    try:
        thread, found = in_backward(steps, True)
    finally:
        sys.setswitchinterval(before)
    columns[f"device threads on, switch interval {before / 10 * 1e3:.1f} ms ({thread})"] = found
    print("Python threads:", [t.name for t in threading.enumerate()])
    print("\n| step, µs per call | " + " | ".join(columns) + " |")
    print("|---|" + "---:|" * len(columns))
    for name in steps:
        print(f"| {name} | " + " | ".join(f"{col.get(name, float('nan')):.2f}" for col in columns.values()) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
