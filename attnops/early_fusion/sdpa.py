"""Early-fusion attention through ``F.scaled_dot_product_attention`` over concatenated keys."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..registry import implementation
from ..tolerances import SDPA_TOLERANCES


@implementation(
    "early_fusion",
    "sdpa",
    priority={"cpu": 10, "cuda": 10},
    tolerances=SDPA_TOLERANCES,
    description="F.scaled_dot_product_attention over concatenated patch + query keys",
)
def early_fusion_attention_sdpa(
    q_obj: torch.Tensor,
    k_patch: torch.Tensor,
    v_patch: torch.Tensor,
    k_obj: torch.Tensor,
    v_obj: torch.Tensor,
    patch_padding_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """q_obj (B, heads, No, d) over keys concat(k_patch (B, heads, Np, d), k_obj (B, heads, No, d))
    → (B, heads, No, d); patch_padding_mask (B, Np) bool True = ignore."""
    k = torch.cat([k_patch, k_obj], dim=2)  # (B, heads, Np + No, d)
    v = torch.cat([v_patch, v_obj], dim=2)
    attn_mask = None
    if patch_padding_mask is not None:
        B, No = q_obj.shape[0], k_obj.shape[2]
        # SDPA's boolean mask: True = the key takes part; object keys always do
        objects = torch.ones(B, No, dtype=torch.bool, device=q_obj.device)
        attn_mask = torch.cat([~patch_padding_mask, objects], dim=1)[:, None, None, :]
    return F.scaled_dot_product_attention(q_obj, k, v, attn_mask=attn_mask)
