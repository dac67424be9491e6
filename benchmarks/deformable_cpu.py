"""CPU timings of the deformable attention core: ``"torch"`` against the ``"reference"``.

The ``ycbv-enc`` shape is a Deformable-DETR encoder layer on a 640x480 image: levels
(60, 80), (30, 40), (15, 20), (8, 10) (S = Q = 6380 tokens), 8 heads of 32 channels,
4 levels, 4 or 16 points, batch 1, float32. Sampling locations are encoder-like (each query
samples around its own pixel, a few pixels out) and uniform (anywhere); ``--locations`` picks.
Every table is headed by the CPU model, thread count and load it was measured at, and the
OpenMP wait policy: on a shared machine whose other core is busy, OpenMP's default active
wait makes every parallel op wait for a time slice (a 0.7 ms elementwise op took 6-8 ms at 2
threads, load 3.5, AMD EPYC), which punishes a path of many small ops far more than one of
a few large ones; ``OMP_WAIT_POLICY=PASSIVE`` (set before Python starts) measures the work
instead.

Both implementations are timed in one process and interleaved (one reference run, one torch
run, ...), so a change in machine load hits both alike; the ratio is of the medians::

    python -m benchmarks.deformable_cpu                  # 2 threads, points 4 and 16, both locations
    python -m benchmarks.deformable_cpu --threads 1 --points 4 --locations uniform --rounds 5
    python -m benchmarks.deformable_cpu --repeat 3       # each timed warm, after a run of itself
    OMP_WAIT_POLICY=PASSIVE python -m benchmarks.deformable_cpu   # on a shared, loaded machine
"""

from __future__ import annotations

import argparse
import os

import torch

from attnops.timing import environment

from .common import YCBV_LEVELS, deformable_calls, encoder_inputs, interleaved_medians, positive_int


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=positive_int, default=2)
    parser.add_argument("--points", type=positive_int, nargs="+", default=[4, 16])
    parser.add_argument("--rounds", type=positive_int, default=7)
    parser.add_argument("--locations", choices=["encoder", "uniform"], nargs="+", default=["encoder", "uniform"])
    parser.add_argument(
        "--repeat",
        type=positive_int,
        default=1,
        help="runs of each implementation back to back per round, the first dropped "
        "(default 1: strictly alternating, 'cold')",
    )
    parser.add_argument("--profile", action="store_true", help="also print torch.profiler's op table for 'torch'")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    for locations in args.locations:
        env = environment("cpu")
        print(
            f"CPU {env['device_name']}, {env['threads']} threads (cpu_count {env['cpu_count']}, "
            f"load {env.get('load_average_1min', '?')}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}), "
            f"torch {env['torch']}: ycbv-enc batch 1 fp32, "
            f"{locations} locations, median of {args.rounds} interleaved rounds"
            + (f" ({args.repeat} runs back to back, first dropped)" if args.repeat > 1 else " (one run each: cold)")
        )
        print(f"{'points':>6} {'pass':<17} {'reference ms':>12} {'torch ms':>9} {'torch/ref':>9} {'speed-up':>8}")
        for points in args.points:
            inputs = encoder_inputs(YCBV_LEVELS, heads=8, head_dim=32, points=points, locations=locations)
            calls = {impl: deformable_calls(*inputs, impl) for impl in ("reference", "torch")}
            for pass_, label in enumerate(("forward", "forward+backward")):
                med = interleaved_medians(
                    {impl: pair[pass_] for impl, pair in calls.items()}, args.rounds, repeat=args.repeat
                )
                ratio = med["torch"] / med["reference"]
                print(
                    f"{points:>6} {label:<17} {med['reference'] * 1e3:>12.1f} {med['torch'] * 1e3:>9.1f} "
                    f"{ratio:>9.3f} {1 / ratio:>7.1f}x",
                    flush=True,
                )
                if args.profile:
                    from torch.profiler import profile

                    with profile() as prof:
                        calls["torch"][pass_]()
                    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
        print(f"(load at the end: {environment('cpu').get('load_average_1min', '?')})")


if __name__ == "__main__":
    main()
