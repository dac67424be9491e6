"""Early fusion (ViDT's reconfigured attention module, RAM): object queries join the encoder.

Functional core (the object-query side)::

    early_fusion_attention(q_obj, k_patch, v_patch, k_obj, v_obj,
                           patch_padding_mask=None, impl="auto") -> (B, heads, No, d)

Each object query attends, with **one softmax**, to the keys ``concat(k_patch, k_obj)``: the
patch tokens and every object query (itself included), i.e. global attention of ``q_obj``
over the concatenated keys and values. ``patch_padding_mask`` (B, Np) bool, True = ignore that
patch; object keys are never masked, so no softmax row is empty.

The patch tokens keep their own self-attention (global or shifted-window); the module
:class:`EarlyFusionAttention` computes both sides with one shared qkv projection, and
:class:`EarlyFusionBlock` adds the norms, MLP and residuals.
"""

from __future__ import annotations

import torch

from ..checks import check_floating, check_ndim, check_same_device, check_shape
from ..tolerances import REFERENCE_TOLERANCES, SDPA_TOLERANCES
from ..registry import Implementation, Operator, register_implementation, register_operator, select
from .reference import early_fusion_attention_reference
from .sdpa import early_fusion_attention_sdpa

__all__ = ["EarlyFusionAttention", "EarlyFusionBlock", "early_fusion_attention"]

OPERATOR = "early_fusion"


def _check_inputs(q_obj, k_patch, v_patch, k_obj, v_obj, patch_padding_mask) -> None:
    tensors = {"q_obj": q_obj, "k_patch": k_patch, "v_patch": v_patch, "k_obj": k_obj, "v_obj": v_obj}
    layouts = {
        "q_obj": "(B, heads, No, d)", "k_obj": "(B, heads, No, d)", "v_obj": "(B, heads, No, d)",
        "k_patch": "(B, heads, Np, d)", "v_patch": "(B, heads, Np, d)",
    }
    for name, t in tensors.items():
        check_ndim(name, t, 4, layouts[name])
        check_floating(name, t)
    B, heads, No, d = q_obj.shape
    check_shape("k_patch", k_patch, (B, heads, None, d), "(B, heads, Np, d) with B, heads, d of q_obj")
    check_shape("v_patch", v_patch, tuple(k_patch.shape), "(B, heads, Np, d), the shape of k_patch")
    check_shape("k_obj", k_obj, tuple(q_obj.shape), "(B, heads, No, d), the shape of q_obj")
    check_shape("v_obj", v_obj, tuple(q_obj.shape), "(B, heads, No, d), the shape of q_obj")
    for name, t in tensors.items():
        if t.dtype != q_obj.dtype:
            raise ValueError(f"{name} must have the dtype of q_obj ({q_obj.dtype}), got {t.dtype}")
    check_same_device(**tensors, patch_padding_mask=patch_padding_mask)
    if patch_padding_mask is not None:
        check_ndim("patch_padding_mask", patch_padding_mask, 2, "(B, Np)")
        if patch_padding_mask.dtype != torch.bool:
            raise ValueError(
                "patch_padding_mask must be a bool tensor (True = ignore the patch), "
                f"got {patch_padding_mask.dtype}"
            )
        check_shape("patch_padding_mask", patch_padding_mask, (B, k_patch.shape[2]), "(B, Np)")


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

    Raises:
        ValueError: malformed inputs (naming the argument), or a named implementation that
            cannot run them.
    """
    _check_inputs(q_obj, k_patch, v_patch, k_obj, v_obj, patch_padding_mask)
    inputs = {
        "q_obj": q_obj, "k_patch": k_patch, "v_patch": v_patch, "k_obj": k_obj, "v_obj": v_obj,
        "patch_padding_mask": patch_padding_mask,
    }
    return select(OPERATOR, impl, inputs).fn(**inputs)


# The modules call the functional core, so they are imported after it is defined.
from .module import EarlyFusionAttention, EarlyFusionBlock  # noqa: E402


register_operator(
    Operator(
        name=OPERATOR,
        description="ViDT RAM: object queries attend to patches and each other, one softmax",
        function=early_fusion_attention,
        module=EarlyFusionAttention,
    )
)
register_implementation(
    Implementation(
        operator=OPERATOR,
        name="reference",
        fn=early_fusion_attention_reference,
        priority={"cpu": 0, "cuda": 0},
        description="two score blocks, one explicit softmax; readable ground truth",
        tolerances=REFERENCE_TOLERANCES,
    )
)
register_implementation(
    Implementation(
        operator=OPERATOR,
        name="sdpa",
        fn=early_fusion_attention_sdpa,
        priority={"cpu": 10, "cuda": 10},
        description="F.scaled_dot_product_attention over concatenated patch + query keys",
        tolerances=SDPA_TOLERANCES,
    )
)
