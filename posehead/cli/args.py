"""The arguments the commands share, each defined once, and the parsers behind them.

The ``add_*_argument(p, ...)`` functions add one flag that several commands take (``--out``,
``--data``, ``--set``, ``--device``, ``--amp``, ``--image-size``, ``--batch-size``,
``--workers``, ``--seed``, ``--quiet``, and the training recipe's ``--lr``, ``--warmup-steps``,
``--train-split``, ``--test-split``, ``--eval-images``, ``--min-visib-fract``) with its name and
metavar fixed here; a command passes the help text (and default, or number check) that differ
between commands.

The parsers (``parse_size``, ``positive_int``, ...) are argparse ``type``s whose error says
what was expected and what was given.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

import torch

from ..recipe import COMPILE_MODES

__all__ = [
    "AMP_MODES",
    "add_amp_argument",
    "add_compile_argument",
    "add_batch_size_argument",
    "add_data_argument",
    "add_device_argument",
    "add_eval_images_argument",
    "add_image_size_argument",
    "add_loss_arguments",
    "add_lr_argument",
    "add_min_visib_fract_argument",
    "add_out_argument",
    "add_quiet_argument",
    "add_seed_argument",
    "add_set_argument",
    "add_test_split_argument",
    "add_train_split_argument",
    "add_warmup_steps_argument",
    "add_workers_argument",
    "non_negative_int",
    "parse_checkpoint",
    "parse_device",
    "parse_override",
    "parse_size",
    "positive_float",
    "positive_int",
    "split_key_value",
]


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


def parse_override(text: str) -> tuple[str, object]:
    """``"KEY=VALUE"`` → (KEY, VALUE parsed as JSON, or the bare string when it is not JSON)."""
    key, value = split_key_value(text, "--set takes KEY=VALUE (e.g. --set d_model=64)")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value  # a bare string, e.g. impl=reference
    return key, parsed


def parse_checkpoint(text: str) -> tuple[str, str]:
    """``"MODEL=PATH"`` → (MODEL, PATH), for ``posehead report --checkpoint``."""
    return split_key_value(text, "--checkpoint takes MODEL=PATH (e.g. model_b=runs/b/last.pt)")


#: ``--amp``'s choices (``posehead.recipe.TrainConfig.amp``)
AMP_MODES = ("auto", "bf16", "fp16", "off")


def add_out_argument(p: argparse.ArgumentParser, help: str, default: str | None = None) -> None:
    """``--out``: the output folder; required unless the command has a ``default``."""
    p.add_argument("--out", required=default is None, default=default, help=help)


def add_data_argument(p: argparse.ArgumentParser, help: str) -> None:
    """``--data``: a BOP dataset folder (default None: the command's own choice, said in ``help``)."""
    p.add_argument("--data", default=None, help=help)


def add_set_argument(p: argparse.ArgumentParser, help: str) -> None:
    """``--set KEY=VALUE`` (repeatable): model overrides, collected as ``args.overrides``."""
    p.add_argument(
        "--set", dest="overrides", type=parse_override, action="append", default=[], metavar="KEY=VALUE", help=help
    )


def add_loss_arguments(p: argparse.ArgumentParser, note: str = "") -> None:
    """``--loss-weight NAME=VALUE`` and ``--matcher-cost NAME=VALUE`` (repeatable), into
    ``loss_weights`` / ``matcher_costs`` lists of (name, value) pairs."""
    p.add_argument(
        "--loss-weight",
        dest="loss_weights",
        type=parse_override,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="loss weight override, NAME a posehead.losses.LossWeights field "
        f"(ce, bbox, giou, keypoints, cross_ratio, rotation, translation), e.g. --loss-weight ce=2{note}",
    )
    p.add_argument(
        "--matcher-cost",
        dest="matcher_costs",
        type=parse_override,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=f"Hungarian matching cost override: class (default 1), bbox (5), giou (2), e.g. --matcher-cost class=5{note}",
    )


def parse_device(text: str) -> str:
    """``--device``'s text, checked to be ``auto`` or a device torch names (``cpu``, ``cuda``,
    ``cuda:1``, ...): ``torch.device("tpu")`` raises RuntimeError where the command uses it."""
    if text != "auto":
        try:
            torch.device(text)
        except (RuntimeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected auto, cpu, cuda or cuda:N, got {text!r}") from None
    return text


def add_device_argument(p: argparse.ArgumentParser, help: str, default: str | None = "auto") -> None:
    """``--device``: auto, cpu, cuda, cuda:N."""
    p.add_argument("--device", type=parse_device, default=default, help=help)


def add_amp_argument(p: argparse.ArgumentParser, help: str, default: str | None = "auto") -> None:
    """``--amp``: the autocast mode on GPU, one of ``AMP_MODES``."""
    p.add_argument("--amp", choices=AMP_MODES, default=default, help=help)


def add_compile_argument(p: argparse.ArgumentParser, help: str, default: str | None = "off") -> None:
    """``--compile``: a ``torch.compile`` mode or ``off``, one of ``posehead.recipe.COMPILE_MODES``."""
    p.add_argument("--compile", choices=COMPILE_MODES, default=default, help=help)


def add_image_size_argument(p: argparse.ArgumentParser, help: str = "resize images to HEIGHTxWIDTH") -> None:
    """``--image-size HEIGHTxWIDTH`` (default None: the command's own size)."""
    p.add_argument("--image-size", type=parse_size, default=None, help=help)


def add_batch_size_argument(p: argparse.ArgumentParser, help: str, default: int | None = None) -> None:
    """``--batch-size``: a positive number of images."""
    p.add_argument("--batch-size", type=positive_int, default=default, help=help)


def add_workers_argument(
    p: argparse.ArgumentParser, help: str, default: int | None = 0, type: Callable[[str], Any] = int
) -> None:
    """``--workers``: data loader (or render) processes; ``type`` is the command's number check."""
    p.add_argument("--workers", type=type, default=default, help=help)


def add_seed_argument(p: argparse.ArgumentParser, help: str, default: int | None = 0) -> None:
    """``--seed``: an integer seed."""
    p.add_argument("--seed", type=int, default=default, help=help)


def add_quiet_argument(p: argparse.ArgumentParser, help: str = "no progress bar") -> None:
    """``--quiet``: no progress output."""
    p.add_argument("--quiet", action="store_true", help=help)


def add_lr_argument(p: argparse.ArgumentParser, help: str) -> None:
    """``--lr``: the peak learning rate (default None: the recipe's)."""
    p.add_argument("--lr", type=positive_float, default=None, help=help)


def add_warmup_steps_argument(p: argparse.ArgumentParser, help: str, type: Callable[[str], Any] = int) -> None:
    """``--warmup-steps``: linear warm-up steps (default None: the recipe's)."""
    p.add_argument("--warmup-steps", type=type, default=None, help=help)


def add_train_split_argument(p: argparse.ArgumentParser, help: str, default: str | None = None) -> None:
    """``--train-split``: the training split folder(s), comma-separated."""
    p.add_argument("--train-split", default=default, help=help)


def add_test_split_argument(p: argparse.ArgumentParser, help: str, default: str | None = None) -> None:
    """``--test-split``: the split evaluated."""
    p.add_argument("--test-split", default=default, help=help)


def add_eval_images_argument(p: argparse.ArgumentParser, help: str) -> None:
    """``--eval-images``: evaluate on the first N test images (default None: all)."""
    p.add_argument("--eval-images", type=positive_int, default=None, help=help)


def add_min_visib_fract_argument(p: argparse.ArgumentParser, help: str, default: float | None = None) -> None:
    """``--min-visib-fract``: instances less visible than this fraction are ignored."""
    p.add_argument("--min-visib-fract", type=float, default=default, help=help)
