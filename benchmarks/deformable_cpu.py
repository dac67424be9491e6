"""CPU timings of the deformable attention core: ``"torch"`` against the ``"reference"``.

The ``ycbv-enc`` shape is a Deformable-DETR encoder layer on a 640x480 image: levels
(60, 80), (30, 40), (15, 20), (8, 10) (S = Q = 6380 tokens), 8 heads of 32 channels,
4 levels, 4 or 16 points, batch 1, float32. Sampling locations are encoder-like (each query
samples around its own pixel, a few pixels out) or, with ``--locations uniform``, anywhere.

Both implementations are timed in one process and interleaved (one reference run, one torch
run, ...), so a change in machine load hits both alike; the ratio is of the medians::

    python benchmarks/deformable_cpu.py                 # 2 threads, points 4 and 16
    python benchmarks/deformable_cpu.py --threads 1 --points 4 --rounds 5
    python benchmarks/deformable_cpu.py --repeat 3    # each timed warm, after a run of itself
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from attnops.deformable import ms_deform_attn
from attnops.timing import environment

YCBV_ENC = [(60, 80), (30, 40), (15, 20), (8, 10)]


def make_inputs(points: int, locations: str, batch: int = 1, heads: int = 8, head_dim: int = 32, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    shapes = torch.tensor(YCBV_ENC)
    L = len(YCBV_ENC)
    S = sum(h * w for h, w in YCBV_ENC)
    value = torch.randn(batch, S, heads, head_dim, generator=g)
    if locations == "uniform":
        loc = torch.rand(batch, S, heads, L, points, 2, generator=g)
    else:
        # each query's reference point is its own pixel centre; points spread a few pixels
        centres = torch.cat(
            [
                torch.stack(torch.meshgrid((torch.arange(w) + 0.5) / w, (torch.arange(h) + 0.5) / h, indexing="xy"), -1).view(-1, 2)
                for h, w in YCBV_ENC
            ]
        )  # (S, 2) as (x, y)
        wh = shapes.flip(-1).float().view(1, 1, 1, L, 1, 2)
        loc = centres.view(1, S, 1, 1, 1, 2) + 2.0 * torch.randn(batch, S, heads, L, points, 2, generator=g) / wh
    weights = torch.rand(batch, S, heads, L, points, generator=g).softmax(-1)
    starts = torch.cat([torch.zeros(1, dtype=torch.long), (shapes[:, 0] * shapes[:, 1]).cumsum(0)[:-1]])
    return value, shapes, starts, loc, weights


def interleaved_medians(calls: dict, rounds: int, warmup: int = 1, repeat: int = 1) -> dict:
    """Median time of each call over ``rounds`` interleaved rounds.

    ``repeat=1``: one run of each call per round, so every run follows the other
    implementation (caches and the allocator's free memory as that one left them: "cold").
    ``repeat=K>1``: K runs of each call back to back per round, the first one dropped
    ("warm": the steady state of a call repeated, as inside one model's layer loop).
    """
    for call in calls.values():
        for _ in range(warmup):
            call()
    times = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            for i in range(repeat):
                t0 = time.perf_counter()
                call()
                if repeat == 1 or i > 0:
                    times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--points", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--locations", choices=["encoder", "uniform"], default="encoder")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs of each implementation back to back per round, the first dropped "
                             "(default 1: strictly alternating, 'cold')")
    parser.add_argument("--profile", action="store_true", help="also print torch.profiler's op table for 'torch'")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    env = environment("cpu")
    print(
        f"torch {env['torch']}, {env['device_name']}, {env['threads']} threads "
        f"(cpu_count {env['cpu_count']}, load {env.get('load_average_1min', '?')}), "
        f"ycbv-enc batch 1 fp32, {args.locations} locations, median of {args.rounds} interleaved rounds"
        + (f" ({args.repeat} runs back to back, first dropped)" if args.repeat > 1 else " (one run each: cold)")
    )
    print(f"{'points':>6} {'pass':<17} {'reference ms':>12} {'torch ms':>9} {'torch/ref':>9} {'speed-up':>8}")
    for points in args.points:
        value, shapes, starts, loc, weights = make_inputs(points, args.locations)

        def forward(impl):
            def run():
                with torch.no_grad():
                    return ms_deform_attn(value, shapes, starts, loc, weights, impl=impl)

            return run

        leaves = [t.clone().requires_grad_() for t in (value, loc, weights)]
        grad_out = torch.randn(value.shape[0], loc.shape[1], value.shape[2] * value.shape[3])

        def forward_backward(impl):
            def run():
                out = ms_deform_attn(leaves[0], shapes, starts, leaves[1], leaves[2], impl=impl)
                return torch.autograd.grad(out, leaves, grad_out)

            return run

        for label, make in (("forward", forward), ("forward+backward", forward_backward)):
            med = interleaved_medians({impl: make(impl) for impl in ("reference", "torch")}, args.rounds,
                                      repeat=args.repeat)
            ratio = med["torch"] / med["reference"]
            print(
                f"{points:>6} {label:<17} {med['reference'] * 1e3:>12.1f} {med['torch'] * 1e3:>9.1f} "
                f"{ratio:>9.3f} {1 / ratio:>7.1f}x"
            )
            if args.profile:
                from torch.profiler import profile

                with profile() as prof:
                    make("torch")()
                print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
