"""Host (Python) time of one deformable-attention call, kernels left out: where the time of a
small call goes before and after the launch.

The Triton launchers are replaced by stubs that only allocate their outputs, and the call runs
on CPU tensors under the Triton interpreter (which then interprets nothing). What is left is
the host path a CUDA call pays too: validation (``MSDeformInputs.validate``), selection
(``attnops.registry.select``), the implementation function, the route (the
``attnops::ms_deform_attn`` custom op with its generated autograd node and backward op, or the
eager ``autograd.Function`` around the launchers) and autograd. CPU-tensor-only checks (the
interpreter's dtype and ``cpu_kernel`` checks) are in the public row and the implementation
row, not in the route rows. At ``ycbv-dec b8 Q60`` (60 queries, the four YCB-V levels, 8
heads x 32, 4 points), one thread::

    python -m benchmarks.deformable_host_cpu
    python -m benchmarks.deformable_host_cpu --calls 2000 --rounds 9 --json host.json

Each row is the best of ``--rounds`` rounds of ``--calls`` back-to-back calls (best, not
median: on a shared machine the other jobs only ever add time). The table is headed by the CPU
model and load. A GPU host's own figures (wall against kernel time) come from
``python -m benchmarks.gpu_deformable_host``.
"""

from __future__ import annotations

import os

# first: the triton implementation takes CPU tensors only under the interpreter, which Triton
# reads when the kernels are defined
os.environ.setdefault("TRITON_INTERPRET", "1")

# isort: split
import argparse
import json
import time
from collections.abc import Callable

import torch

from attnops import ms_deform_attn
from attnops.deformable import triton as triton_impl
from attnops.deformable.call_cache import call_cache
from attnops.deformable.inputs import MSDeformInputs, shapes_on_device
from attnops.registry import select
from attnops.timing import environment

from .common import YCBV_LEVELS, positive_int


def stub_launchers() -> None:
    """Replace the Triton launchers (what both routes call) with output allocations."""
    kernels = triton_impl._kernels()

    def forward(value, shapes, loc, attn, **_):
        B, _, M, D = value.shape
        return torch.empty(B, loc.shape[1], M * D, dtype=value.dtype, device=value.device)

    def backward(grad_out, value, shapes, loc, attn, deterministic=False):
        return torch.empty_like(value), torch.empty_like(loc), torch.empty_like(attn)

    kernels.ms_deform_attn_forward_triton = forward
    kernels.ms_deform_attn_backward_triton = backward


def decoder_inputs(batch: int = 8, queries: int = 60, heads: int = 8, head_dim: int = 32, points: int = 4):
    """Random ``ycbv-dec`` inputs (value, list shapes, locations, weights), all requiring grad."""
    g = torch.Generator().manual_seed(0)
    levels = list(YCBV_LEVELS)
    S, L = sum(h * w for h, w in levels), len(levels)
    value = torch.randn(batch, S, heads, head_dim, generator=g).requires_grad_()
    loc = torch.rand(batch, queries, heads, L, points, 2, generator=g).requires_grad_()
    attn = torch.rand(batch, queries, heads, L, points, generator=g).softmax(-1).requires_grad_()
    return value, levels, loc, attn


def calls(value, levels, loc, attn) -> dict[str, Callable[[], object]]:
    """Every timed call, by row name."""
    inputs = MSDeformInputs.validate(value, levels, None, loc, attn)
    chosen = select("deformable", "triton", inputs)
    shapes = shapes_on_device(inputs.spatial_shapes, value.device)
    grads = (value, loc, attn)

    def public():
        return ms_deform_attn(value, levels, None, loc, attn, impl="triton")

    def public_validated():  # every call validated and selected (the call cache off)
        with call_cache(False):
            return public()

    def public_no_grad():  # inference: what the GPU tool's forward rows time
        with torch.no_grad():
            return public()

    def op_route():
        return torch.ops.attnops.ms_deform_attn(value, shapes, loc, attn, "triton", True)

    def eager_route():
        return triton_impl._EagerTritonMSDeformAttn.apply(value, shapes, loc, attn)

    def with_grad(fn):
        def run():
            out = fn()
            return torch.autograd.grad(out, grads, out)

        return run

    return {
        "validate (MSDeformInputs.validate)": lambda: MSDeformInputs.validate(value, levels, None, loc, attn),
        "select (registry, impl='triton')": lambda: select("deformable", "triton", inputs),
        "implementation function (fn(**inputs))": lambda: chosen.fn(**inputs),
        "route: custom op, forward": op_route,
        "route: eager autograd.Function, forward": eager_route,
        "public ms_deform_attn, forward": public,
        "the same, validated every call (call_cache(False))": public_validated,
        "public ms_deform_attn, forward under no_grad": public_no_grad,
        "route: custom op, forward + autograd.grad": with_grad(op_route),
        "route: eager autograd.Function, forward + autograd.grad": with_grad(eager_route),
        "public ms_deform_attn, forward + autograd.grad": with_grad(public),
        "the same, validated every call": with_grad(public_validated),
    }


def best_us(fn: Callable[[], object], n: int, rounds: int) -> float:
    for _ in range(min(n, 50)):
        fn()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=positive_int, default=1000, help="back-to-back calls per round")
    parser.add_argument("--rounds", type=positive_int, default=7)
    parser.add_argument("--json", metavar="PATH", help="also write every figure here")
    args = parser.parse_args(argv)
    if (
        args.json
        and os.path.dirname(os.path.abspath(args.json))
        and not os.path.isdir(os.path.dirname(os.path.abspath(args.json)))
    ):
        parser.error(f"--json: the folder of {args.json!r} does not exist")
    torch.set_num_threads(1)
    stub_launchers()
    rows = {name: best_us(fn, args.calls, args.rounds) for name, fn in calls(*decoder_inputs()).items()}
    env = environment("cpu")
    print(
        f"CPU {env['device_name']}, 1 thread, load {env.get('load_average_1min', '?')}, torch {env['torch']}: "
        f"deformable host time per call at ycbv-dec b8 Q60 fp32, Triton launchers stubbed, "
        f"best of {args.rounds} x {args.calls} calls"
    )
    print("| step | µs per call |\n|---|---:|")
    for name, us in rows.items():
        print(f"| {name} | {us:.1f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"environment": env, "calls": args.calls, "rounds": args.rounds, "us_per_call": rows}, f, indent=1
            )


if __name__ == "__main__":
    main()
