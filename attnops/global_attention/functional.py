"""``global_attention``: the global family's functional core, and its operator record."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, cast

import torch

from ..registry import Operator, register_operator, select
from .inputs import GlobalInputs

__all__ = ["OPERATOR", "global_attention"]

OPERATOR = "global"


def global_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    key_padding_mask: torch.Tensor | None = None,
    impl: str = "auto",
) -> torch.Tensor:
    """Multi-head attention ``softmax(q kᵀ / √d) v`` over all keys.

    Args:
        q: (B, heads, Nq, d) queries.
        k: (B, heads, Nk, d) keys, same dtype and device as q.
        v: (B, heads, Nk, d) values.
        key_padding_mask: (B, Nk) bool, True = ignore that key; or None.
        impl: ``"auto"`` (fastest that supports the inputs), ``"reference"`` or ``"sdpa"``.

    Returns:
        (B, heads, Nq, d). An image whose keys are all masked gets zeros (see the module doc).
        Under ``torch.autocast(device, dtype)`` every implementation returns ``dtype``
        (float16/bfloat16), float32 inputs included: autocast runs the reference's matrix
        products and SDPA in ``dtype`` (tests/test_autocast.py).

    Raises:
        ValueError: malformed inputs (the message names the argument), or a named
            implementation that cannot run them.
    """
    inputs = GlobalInputs.validate(q, k, v, key_padding_mask)
    # Inputs reads as a mapping (keys, values, [name]) without subclassing Mapping
    return select(OPERATOR, impl, cast(Mapping[str, Any], inputs)).fn(**inputs.kwargs())


register_operator(
    Operator(
        name=OPERATOR,
        description="dense multi-head attention softmax(QKᵀ/√d)V with key padding mask",
        function=global_attention,
    )
)
