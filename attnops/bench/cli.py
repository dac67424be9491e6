"""``attnops bench``'s arguments and command."""

from __future__ import annotations

import argparse
import datetime
import json
import os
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


def _check_arguments(args: argparse.Namespace) -> None:
    """Every argument that would otherwise fail late, or be silently ignored, checked before
    anything runs: ``ValueError`` saying what was expected and what was given."""
    if args.batch is not None and args.batch < 1:
        raise ValueError(f"--batch must be a positive integer (or left out for the shape's batch), got {args.batch}")
    if not args.max_seconds > 0:
        raise ValueError(f"--max-seconds must be positive, got {args.max_seconds:g}")
    if args.cuda_graph and args.device != "cuda":
        raise ValueError(f"--cuda-graph times CUDA-graph replays and needs --device cuda, got --device {args.device}")
    if args.impl:
        families = args.family or registry.list_operators()
        known = sorted({name for f in families for name in registry.list_implementations(f)})
        unknown = [name for name in args.impl if name not in known]
        if unknown:
            raise ValueError(
                f"unknown --impl {', '.join(map(repr, unknown))} for {', '.join(families)}; known: {', '.join(known)}"
            )
    if args.json:
        folder = os.path.dirname(os.path.abspath(args.json))
        if os.path.isdir(args.json):
            raise ValueError(f"--json must be a file path, got the folder {args.json!r}")
        if not os.path.isdir(folder):
            raise ValueError(f"--json {args.json!r}: folder {folder!r} does not exist; create it first")
        if not os.access(folder, os.W_OK) or (os.path.exists(args.json) and not os.access(args.json, os.W_OK)):
            raise ValueError(f"--json {args.json!r} is not writable")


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
        _check_arguments(args)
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
