"""Global attention written to be read: ``softmax(q kᵀ / √d) v``, in the input dtype."""

from __future__ import annotations

import math

import torch

from ..registry import implementation
from ..tolerances import REFERENCE_TOLERANCES


@implementation(
    "global",
    "reference",
    priority={"cpu": 0, "cuda": 0},
    tolerances=REFERENCE_TOLERANCES,
    description="explicit softmax in the input dtype; readable ground truth",
)
def global_attention_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    key_padding_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Dense multi-head attention with an explicit softmax.

    Args:
        q: (B, heads, Nq, d) queries.
        k: (B, heads, Nk, d) keys.
        v: (B, heads, Nk, d) values.
        key_padding_mask: (B, Nk) bool, True = the key is padding and is ignored; or None.

    Returns:
        (B, heads, Nq, d). An image whose keys are all padding gets zeros.
    """
    scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])  # (B, heads, Nq, Nk)
    if key_padding_mask is not None:
        # A softmax over no keys is 0/0 = NaN. Let an all-padding image see its keys, and
        # zero its output below: output and gradients stay finite (the gradient is zero).
        empty = key_padding_mask.all(dim=-1)  # (B,)
        ignore = key_padding_mask & ~empty[:, None]  # (B, Nk)
        scores = scores.masked_fill(ignore[:, None, None, :], float("-inf"))
    out = scores.softmax(dim=-1) @ v  # (B, heads, Nq, d)
    if key_padding_mask is not None:
        out = out.masked_fill(empty[:, None, None, None], 0.0)
    return out
