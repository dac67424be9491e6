"""The argument parsers every command uses: numbers, sizes and ``KEY=VALUE`` pairs.

Each is an argparse ``type`` whose error says what was expected and what was given.
"""

from __future__ import annotations

import argparse
import json

__all__ = [
    "non_negative_int",
    "parse_checkpoint",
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
