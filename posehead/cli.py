"""Command line: ``posehead synth | train | evaluate`` (and ``report`` once it exists).

Each subcommand lives in its own module, which exposes ``add_subparser(subparsers)``: it adds
one parser to the argparse ``subparsers`` and sets ``func`` (called with the parsed args,
returns an exit code) with ``parser.set_defaults(func=...)``. To add a command, write the
module and list it in ``COMMAND_MODULES`` below — nothing else changes.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# The registration point: module path of every subcommand, in --help order. A module listed
# here that is not written yet (e.g. posehead.report before issue 6 lands) is skipped.
COMMAND_MODULES: tuple[str, ...] = (
    "posehead.cli",  # synth (below)
    "posehead.train",
    "posehead.evaluate",
    "posehead.report",
)


def parse_size(text: str) -> tuple[int, int]:
    """``"96x128"`` → (96, 128): image height x width in pixels."""
    try:
        h, w = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be HEIGHTxWIDTH like 96x128, got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"size must be at least 16x16 pixels, got {text!r}")
    return h, w


def _checked_number(cast, ok, expected: str, name: str):
    """An argparse ``type``: ``cast(text)``, accepted when ``ok(value)``; either failure says
    what was expected and what was given."""

    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {v}")
        return v

    parse.__name__ = parse.__qualname__ = name  # argparse names the type in some messages
    return parse


positive_int = _checked_number(int, lambda v: v > 0, "a positive integer", "positive_int")
non_negative_int = _checked_number(int, lambda v: v >= 0, "an integer >= 0", "non_negative_int")
positive_float = _checked_number(float, lambda v: v > 0, "a positive number", "positive_float")


def split_key_value(text: str, usage: str) -> tuple[str, str]:
    """``"KEY=VALUE"`` -> (KEY stripped, VALUE); ``usage`` begins the error for text without '='."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"{usage}, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), value


# ----------------------------------------------------------------------------- synth


def _run_synth(args: argparse.Namespace) -> int:
    from .data.synthetic import DEFAULT_CONFIG, SynthConfig, generate_dataset

    try:
        config = SynthConfig(
            train_images=args.images if args.images is not None else DEFAULT_CONFIG.train_images,
            test_images=args.test_images if args.test_images is not None else DEFAULT_CONFIG.test_images,
            size=args.size or DEFAULT_CONFIG.size,
            seed=args.seed,
            objects_per_image=tuple(args.objects) if args.objects else DEFAULT_CONFIG.objects_per_image,
        )
        generate_dataset(args.out, config, workers=args.workers, progress=not args.quiet)
    except (ValueError, FileExistsError) as e:
        print(f"posehead synth: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {config.train_images} {config.train_split} + {config.test_images} {config.test_split} images "
          f"of {config.size[0]}x{config.size[1]} to {args.out}")
    return 0


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="write a synthetic BOP-format dataset (the embedded default benchmark)",
        description="Render random scenes of 8 multi-coloured objects with a numpy z-buffer and write them "
        "in the BOP layout (models/, train_synt/, test/), deterministically for a seed.",
    )
    p.add_argument("--out", required=True, help="output folder (must be absent or empty)")
    p.add_argument("--seed", type=int, default=0, help="random seed; same seed, same bytes (default 0)")
    p.add_argument("--images", type=non_negative_int, default=None,
                   help="number of training images (split train_synt; default 400)")
    p.add_argument("--test-images", type=non_negative_int, default=None,
                   help="number of test images (split test; default 60)")
    p.add_argument("--size", type=parse_size, default=None,
                   help="image HEIGHTxWIDTH in pixels, e.g. 96x128 (default); YCB-V's camera is scaled to it")
    p.add_argument("--objects", type=positive_int, nargs=2, metavar=("MIN", "MAX"), default=None,
                   help="objects per image, drawn uniformly in [MIN, MAX] (default 3 6; at most 8)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="render processes (default: CPU count, at most 4); output does not depend on it")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_synth)


# ----------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posehead",
        description="posehead: multi-object 6D pose estimation with swappable attention operators.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = sys.modules[__name__] if name == __name__ or name == "posehead.cli" else importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # not written yet: leave the command out
                continue
            raise
        module.add_subparser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
