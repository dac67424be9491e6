"""``early_fusion_attention``: the early-fusion family's functional core, and its operator record."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, cast

import torch

from ..registry import Operator, register_operator, select
from .inputs import EarlyFusionInputs

__all__ = ["OPERATOR", "early_fusion_attention"]

OPERATOR = "early_fusion"


def early_fusion_attention(
    q_obj: torch.Tensor,
    k_patch: torch.Tensor,
    v_patch: torch.Tensor,
    k_obj: torch.Tensor,
    v_obj: torch.Tensor,
    patch_padding_mask: torch.Tensor | None = None,
    impl: str = "auto",
) -> torch.Tensor:
    """Object queries attend to patches and to each other with one softmax.

    Args:
        q_obj: (B, heads, No, d) object-query queries.
        k_patch, v_patch: (B, heads, Np, d) patch keys and values.
        k_obj, v_obj: (B, heads, No, d) object-query keys and values.
        patch_padding_mask: (B, Np) bool, True = ignore that patch; or None.
        impl: ``"auto"``, ``"reference"`` or ``"sdpa"``.

    Returns:
        (B, heads, No, d).
        Under ``torch.autocast(device, dtype)`` every implementation returns ``dtype``
        (float16/bfloat16), float32 inputs included: autocast runs the reference's matrix
        products and SDPA in ``dtype`` (tests/test_autocast.py).

    Raises:
        ValueError: malformed inputs (naming the argument), or a named implementation that
            cannot run them.
    """
    inputs = EarlyFusionInputs.validate(q_obj, k_patch, v_patch, k_obj, v_obj, patch_padding_mask)
    # Inputs reads as a mapping (keys, values, [name]) without subclassing Mapping
    return select(OPERATOR, impl, cast(Mapping[str, Any], inputs)).fn(**inputs.kwargs())


register_operator(
    Operator(
        name=OPERATOR,
        description="ViDT RAM: object queries attend to patches and each other, one softmax",
        function=early_fusion_attention,
    )
)
