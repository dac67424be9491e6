"""Global attention through ``torch.nn.functional.scaled_dot_product_attention``.

Same semantics as :mod:`.reference`; PyTorch picks the fused kernel (flash, memory-efficient,
cuDNN or the CPU flash kernel) that fits the inputs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..registry import implementation
from ..tolerances import SDPA_TOLERANCES


@implementation(
    "global",
    "sdpa",
    priority={"cpu": 10, "cuda": 10},
    tolerances=SDPA_TOLERANCES,
    description="F.scaled_dot_product_attention (flash / memory-efficient / CPU kernels)",
)
def global_attention_sdpa(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    key_padding_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """q (B, heads, Nq, d), k/v (B, heads, Nk, d), key_padding_mask (B, Nk) bool True = ignore
    → (B, heads, Nq, d); an all-padding image gets zeros, as in the reference."""
    if key_padding_mask is None:
        return F.scaled_dot_product_attention(q, k, v)  # no mask: the flash kernels can run
    empty = key_padding_mask.all(dim=-1)  # (B,)
    # SDPA's boolean mask means the opposite of ours: True = the key takes part.
    # All-padding images keep every key (no 0/0) and are zeroed afterwards.
    keep = ~key_padding_mask | empty[:, None]  # (B, Nk)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=keep[:, None, None, :])
    return out.masked_fill(empty[:, None, None, None], 0.0)
