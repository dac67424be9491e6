"""``shifted_window_attention``: the shifted-window family's functional core, and its operator record."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, cast

import torch

from ..registry import Operator, register_operator, select
from .inputs import ShiftedWindowInputs

__all__ = ["OPERATOR", "shifted_window_attention"]

OPERATOR = "shifted_window"


def shifted_window_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    window_size: int,
    shift_size: int = 0,
    rel_pos_bias: torch.Tensor | None = None,
    impl: str = "auto",
) -> torch.Tensor:
    """Swin (shifted) window attention; see the module doc for the exact semantics.

    Args:
        q, k, v: (B, heads, H, W, d) of one floating dtype and device; any H, W >= 1.
        window_size: w >= 1, side of the square windows.
        shift_size: s in [0, w), the cyclic shift (Swin alternates 0 and w // 2).
        rel_pos_bias: (heads, (2w-1)**2) relative position bias table, or None.
        impl: ``"auto"``, ``"reference"`` or ``"sdpa"``.

    Returns:
        (B, heads, H, W, d).
        Under ``torch.autocast(device, dtype)`` every implementation returns ``dtype``
        (float16/bfloat16), float32 inputs included: autocast runs the reference's matrix
        products and SDPA in ``dtype`` (tests/test_autocast.py).

    Raises:
        ValueError: malformed inputs (naming the argument), or a named implementation that
            cannot run them.
    """
    inputs = ShiftedWindowInputs.validate(q, k, v, window_size, shift_size, rel_pos_bias)
    # Inputs reads as a mapping (keys, values, [name]) without subclassing Mapping
    return select(OPERATOR, impl, cast(Mapping[str, Any], inputs)).fn(**inputs.kwargs())


register_operator(
    Operator(
        name=OPERATOR,
        description="Swin (shifted) window attention with relative position bias",
        function=shifted_window_attention,
    )
)
