"""Shifted-window attention through ``F.scaled_dot_product_attention``.

Same semantics as :mod:`.reference` (and its region/padding mask), computed differently:

* pad + roll + window partition become **one gather** per tensor (a precomputed index), and
  the inverse one gather back; padded window slots gather an arbitrary real token instead of
  zeros — the mask hides them as keys and their query outputs are dropped, so they get exactly
  zero attention weight and zero gradient;
* the windows are folded into the head dimension, so the (heads*nW, N, N) mask + bias
  broadcasts over the batch and the inputs are 4-D, as the fused kernels (CPU flash,
  memory-efficient) require;
* the index maps and the region/padding mask depend only on (H, W, w, s, device, dtype), so
  they are built once and cached (as Swin keeps ``attn_mask`` and ``relative_position_index``
  as buffers): rebuilding them costs some thirty small kernels per call, which on a GPU
  dominates the attention itself at detection sizes.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from ..registry import implementation
from ..tolerances import SDPA_TOLERANCES
from .reference import padded_size, relative_position_index, window_attention_allowed


def window_gather_index(
    H: int, W: int, window_size: int, shift_size: int, device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Index maps between the (H, W) token map and the padded, rolled windows.

    Returns:
        source: (nW*N,) long, the row-major token index that each window slot holds
            (padded slots hold token 0: masked as keys, cropped as queries).
        slot: (H*W,) long, the window slot of each token (window-major, then row-major
            inside the window): the inverse, to bring the output back.
    """
    w, s = window_size, shift_size
    Hp, Wp = padded_size(H, w), padded_size(W, w)
    # after rolling by -s, token (i, j) sits at (a, b) = ((i - s) mod Hp, (j - s) mod Wp); the
    # dividend is kept non-negative (+ Hp): Inductor (torch 2.11-2.13) fails to compile the
    # scatter below from a mod of a possibly negative tensor ("AssertionError: (VR[-int_oo, oo],
    # VR[-int_oo, -1])"), which broke torch.compile of every model with this implementation
    a = (torch.arange(H, device=device) + (Hp - s)) % Hp  # (H,)
    b = (torch.arange(W, device=device) + (Wp - s)) % Wp  # (W,)
    window = (a[:, None] // w) * (Wp // w) + b[None, :] // w  # (H, W)
    inside = (a[:, None] % w) * w + b[None, :] % w  # (H, W)
    slot = (window * (w * w) + inside).flatten()  # (H*W,)
    source = torch.zeros(Hp * Wp, dtype=torch.long, device=device)
    source[slot] = torch.arange(H * W, device=device)
    return source, slot


def _build_tables(
    H: int, W: int, w: int, s: int, device: torch.device, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """(source, slot, mask, rel_index): the gather indices, the additive region/padding mask
    (nW, N, N) of 0 / -inf in ``dtype`` (None when nothing is masked) and Swin's (N, N)
    relative position index."""
    source, slot = window_gather_index(H, W, w, s, device)
    mask = None
    if s or H % w or W % w:
        allowed = window_attention_allowed(H, W, w, s, device)  # (nW, N, N)
        mask = torch.zeros(allowed.shape, dtype=dtype, device=device)
        mask = mask.masked_fill(~allowed, float("-inf"))
    return source, slot, mask, relative_position_index(w, device)


@functools.lru_cache(maxsize=64)
def _cached_tables(H: int, W: int, w: int, s: int, device: torch.device, dtype: torch.dtype):
    # normal tensors even when first asked for under inference_mode, so that later training
    # steps can save them for backward; never modified in place by their users
    with torch.inference_mode(False), torch.no_grad():
        return _build_tables(H, W, w, s, device, dtype)


def _tables(H: int, W: int, w: int, s: int, device: torch.device, dtype: torch.dtype):
    if torch.compiler.is_compiling():  # traced into the graph instead; Inductor folds them
        return _build_tables(H, W, w, s, device, dtype)
    return _cached_tables(H, W, w, s, device, dtype)


@implementation(
    "shifted_window",
    "sdpa",
    priority={"cpu": 10, "cuda": 10},
    tolerances=SDPA_TOLERANCES,
    description="reference windowing + one F.scaled_dot_product_attention with an additive mask",
)
def shifted_window_attention_sdpa(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    window_size: int,
    shift_size: int = 0,
    rel_pos_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """q, k, v (B, heads, H, W, d), rel_pos_bias (heads, (2w-1)**2) or None → (B, heads, H, W, d)."""
    B, heads, H, W, d = q.shape
    w, s = window_size, shift_size
    N = w * w
    source, slot, mask, rel_index = _tables(H, W, w, s, q.device, q.dtype)
    nW = source.numel() // N

    def windows(x: torch.Tensor) -> torch.Tensor:  # (B, heads, H, W, d) → (B, heads*nW, N, d)
        return x.flatten(2, 3).index_select(2, source).view(B, heads * nW, N, d)

    if rel_pos_bias is not None:
        bias = rel_pos_bias[:, rel_index][:, None]  # (heads, 1, N, N)
        mask = bias if mask is None else mask + bias  # (heads, nW or 1, N, N)
    if mask is not None:
        # 4-D (1, heads*nW, N, N): the shape the CPU flash kernel accepts; broadcast over B
        mask = mask.expand(heads, nW, N, N).reshape(1, heads * nW, N, N)
    out = F.scaled_dot_product_attention(windows(q), windows(k), windows(v), attn_mask=mask)
    # reshape, not view: CUDA's kernels may return (B, N, heads*nW, d) memory order
    return out.reshape(B, heads, nW * N, d).index_select(2, slot).view(B, heads, H, W, d)
