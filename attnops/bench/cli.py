"""``attnops bench``'s arguments and command."""

from __future__ import annotations

import argparse
import datetime
import json
import sys

import torch

from ..registry import registry
from ..timing import environment
from .run import parse_dtype, run_bench
from .shapes import describe_shapes, shape_names
from .table import format_table

__all__ = ["add_arguments", "main"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--shape",
        action="append",
        default=None,
        metavar="NAME",
        help=f"named shape, repeatable ({', '.join(shape_names())}; default small)",
    )
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="where to run (default cpu)")
    p.add_argument(
        "--dtype",
        action="append",
        default=None,
        metavar="DTYPE",
        help="float32 | bfloat16 | float16 | float64, repeatable (default float32; on cuda float32 and bfloat16)",
    )
    p.add_argument("--backward", action="store_true", help="also time forward+backward")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads(N) first")
    p.add_argument("--family", action="append", default=None, help="only this operator family (repeatable)")
    p.add_argument(
        "--impl",
        action="append",
        default=None,
        help="only this implementation (repeatable; the reference still runs as the baseline)",
    )
    p.add_argument("--batch", type=int, default=None, help="override the shape's batch size")
    p.add_argument(
        "--max-seconds",
        type=float,
        default=1.0,
        help="timed seconds per row, at least 3 runs after 2 warm-up runs (default 1)",
    )
    p.add_argument("--compile", action="store_true", help="torch.compile each call first")
    p.add_argument("--cuda-graph", action="store_true", help="time CUDA-graph replays (cuda, forward)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write every row and the settings as JSON")
    p.add_argument("--list-shapes", action="store_true", help="print the named shapes and exit")


def main(args: argparse.Namespace) -> int:
    if args.list_shapes:
        print(describe_shapes())
        return 0
    if args.device == "cuda" and not torch.cuda.is_available():
        print(
            f"attnops bench: error: --device cuda but CUDA is not available (torch {torch.__version__})",
            file=sys.stderr,
        )
        return 2
    if args.threads is not None:
        if args.threads < 1:
            print("attnops bench: error: --threads must be >= 1", file=sys.stderr)
            return 2
        torch.set_num_threads(args.threads)
    shapes = args.shape or ["small"]
    unknown = [s for s in shapes if s not in shape_names()]
    if unknown:
        print(f"attnops bench: error: unknown shape(s) {unknown}; known: {', '.join(shape_names())}", file=sys.stderr)
        return 2
    dtypes = args.dtype or (["float32", "bfloat16"] if args.device == "cuda" else ["float32"])
    try:
        for d in dtypes:
            parse_dtype(d)
        if args.family:
            for f in args.family:
                registry.get(f)
    except (ValueError, KeyError) as e:
        print(f"attnops bench: error: {e}", file=sys.stderr)
        return 2
    env = environment(args.device)
    when = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(
        f"attnops bench on {env['device_name']} ({args.device}); torch {env['torch']}; "
        f"{env['threads']} threads (of {env['cpu_count']} CPUs); {when}"
    )
    print(
        f"shapes: {', '.join(shapes)}; dtypes: {', '.join(dtypes)}; median of >= 3 runs after 2 warm-up, "
        f"~{args.max_seconds:g} s per row"
        + ("; torch.compile" if args.compile else "")
        + ("; CUDA graphs" if args.cuda_graph else "")
    )
    print(describe_shapes(shapes))
    rows = run_bench(
        shapes,
        args.device,
        dtypes,
        backward=args.backward,
        families=args.family,
        impls=args.impl,
        batch=args.batch,
        max_seconds=args.max_seconds,
        compile=args.compile,
        cuda_graph=args.cuda_graph,
        progress=lambda s: print(f"  running {s}", file=sys.stderr, flush=True),
    )
    print()
    print(format_table(rows))
    print(
        "\nFLOPs = 2 x multiply-adds (FlopCounterMode; deformable: attnops.flops formula); "
        "speed-up = reference median / median, same process; peak mem: CUDA max_memory_allocated above "
        "the inputs, CPU peak RSS growth after malloc_trim (approximate, see attnops.timing)."
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "settings": {
                        **env,
                        "date": when,
                        "shapes": shapes,
                        "dtypes": dtypes,
                        "backward": args.backward,
                        "max_seconds": args.max_seconds,
                        "compile": args.compile,
                        "cuda_graph": args.cuda_graph,
                    },
                    "rows": [r.to_dict() for r in rows],
                },
                f,
                indent=1,
            )
        print(f"wrote {args.json}")
    return 0
