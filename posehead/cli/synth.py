"""``posehead synth``: write a synthetic BOP-format dataset (the embedded default benchmark)."""

from __future__ import annotations

import argparse
import sys

from ..data.synthetic import DEFAULT_CONFIG, SynthConfig, generate_dataset
from . import args as shared
from .args import non_negative_int, parse_size, positive_int

__all__ = ["DESCRIPTION", "HELP", "add_arguments", "run"]


HELP = "write a synthetic BOP-format dataset (the embedded default benchmark)"
DESCRIPTION = (
    "Render random scenes of 8 multi-coloured objects with a numpy z-buffer and write them "
    "in the BOP layout (models/, train_synt/, test/), deterministically for a seed."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    shared.add_out_argument(p, help="output folder (must be absent or empty)")
    shared.add_seed_argument(p, help="random seed; same seed, same bytes (default 0)")
    p.add_argument(
        "--images",
        type=non_negative_int,
        default=None,
        help="number of training images (split train_synt; default 400)",
    )
    p.add_argument(
        "--train-seed",
        type=non_negative_int,
        default=None,
        help="draw the training split from this seed instead (the test split stays --seed's)",
    )
    p.add_argument(
        "--test-images", type=non_negative_int, default=None, help="number of test images (split test; default 200)"
    )
    p.add_argument(
        "--size",
        type=parse_size,
        default=None,
        help="image HEIGHTxWIDTH in pixels, e.g. 96x128 (default); YCB-V's camera is scaled to it",
    )
    p.add_argument(
        "--objects",
        type=positive_int,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=None,
        help="objects per image, drawn uniformly in [MIN, MAX] (default 3 6; at most 8)",
    )
    shared.add_workers_argument(
        p,
        type=positive_int,
        default=None,
        help="render processes (default: every CPU core); output does not depend on it",
    )
    shared.add_quiet_argument(p)


def run(args: argparse.Namespace) -> int:
    try:
        config = SynthConfig(
            train_images=args.images if args.images is not None else DEFAULT_CONFIG.train_images,
            test_images=args.test_images if args.test_images is not None else DEFAULT_CONFIG.test_images,
            size=args.size or DEFAULT_CONFIG.size,
            seed=args.seed,
            train_seed=args.train_seed,
            objects_per_image=tuple(args.objects) if args.objects else DEFAULT_CONFIG.objects_per_image,
        )
        generate_dataset(args.out, config, workers=args.workers, progress=not args.quiet)
    except (ValueError, FileExistsError) as e:
        print(f"posehead synth: error: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote {config.train_images} {config.train_split} + {config.test_images} {config.test_split} images "
        f"of {config.size[0]}x{config.size[1]} to {args.out}"
    )
    return 0
