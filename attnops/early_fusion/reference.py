"""Early-fusion attention (ViDT's RAM, object-query side) written to be read."""

from __future__ import annotations

import math

import torch

from ..registry import implementation
from ..tolerances import REFERENCE_TOLERANCES


@implementation(
    "early_fusion",
    "reference",
    priority={"cpu": 0, "cuda": 0},
    tolerances=REFERENCE_TOLERANCES,
    description="two score blocks, one explicit softmax; readable ground truth",
)
def early_fusion_attention_reference(
    q_obj: torch.Tensor,
    k_patch: torch.Tensor,
    v_patch: torch.Tensor,
    k_obj: torch.Tensor,
    v_obj: torch.Tensor,
    patch_padding_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Object queries attend to the patch tokens and to each other with ONE softmax.

    Args:
        q_obj: (B, heads, No, d) object-query queries.
        k_patch, v_patch: (B, heads, Np, d) patch keys and values.
        k_obj, v_obj: (B, heads, No, d) object-query keys and values.
        patch_padding_mask: (B, Np) bool, True = ignore that patch; or None.

    Returns:
        (B, heads, No, d).
    """
    scale = 1.0 / math.sqrt(q_obj.shape[-1])
    to_patches = q_obj @ k_patch.transpose(-2, -1) * scale  # (B, heads, No, Np)
    if patch_padding_mask is not None:
        to_patches = to_patches.masked_fill(patch_padding_mask[:, None, None, :], float("-inf"))
    to_objects = q_obj @ k_obj.transpose(-2, -1) * scale  # (B, heads, No, No)
    # One softmax over both key sets: patches and object queries compete for each query's
    # attention (not two softmaxes averaged). A query always sees itself: no row is empty.
    attn = torch.cat([to_patches, to_objects], dim=-1).softmax(dim=-1)
    attn_patches, attn_objects = attn.split([k_patch.shape[2], k_obj.shape[2]], dim=-1)
    return attn_patches @ v_patch + attn_objects @ v_obj
