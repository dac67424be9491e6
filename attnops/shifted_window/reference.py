"""Shifted-window attention (Swin v1) written to be read, plus the window helpers the other
implementations reuse.

Order of operations, as Swin v1: pad the map at the bottom/right to multiples of the window,
roll it by ``-shift`` on H and W, cut ``w×w`` windows, attend inside each window (a query
only sees keys of its own *region* — tokens that the roll wrapped around are kept apart —
and never a padded key), add the relative position bias, merge, roll back, crop.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..registry import implementation
from ..tolerances import REFERENCE_TOLERANCES


def padded_size(n: int, window_size: int) -> int:
    """``n`` rounded up to a multiple of the window."""
    return -(-n // window_size) * window_size


def relative_position_index(window_size: int, device: torch.device | None = None) -> torch.Tensor:
    """(N, N) long, N = w*w: Swin's index into a ``(2w-1)**2`` bias table of the offset
    (Δrow, Δcol) = query minus key between two positions of a window (row-major)."""
    w = window_size
    rows, cols = torch.meshgrid(torch.arange(w, device=device), torch.arange(w, device=device), indexing="ij")
    rows, cols = rows.flatten(), cols.flatten()  # (N,)
    d_row = rows[:, None] - rows[None, :]  # (N, N) in [-(w-1), w-1]
    d_col = cols[:, None] - cols[None, :]
    return (d_row + w - 1) * (2 * w - 1) + (d_col + w - 1)


def relative_position_bias(table: torch.Tensor, window_size: int) -> torch.Tensor:
    """(heads, (2w-1)**2) table → (heads, N, N) bias for every query/key pair of a window."""
    index = relative_position_index(window_size, table.device)  # (N, N)
    return table[:, index]


def window_partition(x: torch.Tensor, window_size: int) -> torch.Tensor:
    """(B, heads, Hp, Wp, d) → (B, nW, heads, w*w, d); windows and positions row-major."""
    B, heads, Hp, Wp, d = x.shape
    w = window_size
    x = x.reshape(B, heads, Hp // w, w, Wp // w, w, d).permute(0, 2, 4, 1, 3, 5, 6)
    return x.reshape(B, (Hp // w) * (Wp // w), heads, w * w, d)


def window_merge(x: torch.Tensor, window_size: int, Hp: int, Wp: int) -> torch.Tensor:
    """Inverse of :func:`window_partition`: (B, nW, heads, w*w, d) → (B, heads, Hp, Wp, d)."""
    B, _, heads, _, d = x.shape
    w = window_size
    x = x.reshape(B, Hp // w, Wp // w, heads, w, w, d).permute(0, 3, 1, 4, 2, 5, 6)
    return x.reshape(B, heads, Hp, Wp, d)


def to_windows(x: torch.Tensor, window_size: int, shift_size: int) -> torch.Tensor:
    """(B, heads, H, W, d) → (B, nW, heads, w*w, d): pad to whole windows, roll, cut."""
    H, W = x.shape[2:4]
    Hp, Wp = padded_size(H, window_size), padded_size(W, window_size)
    x = F.pad(x, (0, 0, 0, Wp - W, 0, Hp - H))  # zeros at the bottom/right; masked below
    if shift_size:
        x = torch.roll(x, shifts=(-shift_size, -shift_size), dims=(2, 3))
    return window_partition(x, window_size)


def from_windows(x: torch.Tensor, window_size: int, shift_size: int, H: int, W: int) -> torch.Tensor:
    """Inverse of :func:`to_windows`: (B, nW, heads, w*w, d) → (B, heads, H, W, d)."""
    Hp, Wp = padded_size(H, window_size), padded_size(W, window_size)
    x = window_merge(x, window_size, Hp, Wp)
    if shift_size:
        x = torch.roll(x, shifts=(shift_size, shift_size), dims=(2, 3))
    return x[:, :, :H, :W]


def window_attention_allowed(
    H: int, W: int, window_size: int, shift_size: int, device: torch.device | None = None
) -> torch.Tensor:
    """(nW, N, N) bool: may query i of window n attend to key j of that window?

    Yes iff both are in the same Swin region and the key is a real (not padded) token. A
    padded query also sees itself, so that no softmax row is empty (its output is cropped).
    """
    w, s = window_size, shift_size
    Hp, Wp = padded_size(H, w), padded_size(W, w)
    # Swin's region labels, assigned on the rolled map: the last s rows/columns came round
    # from the top/left and must not mix with the w - s before them.
    region = torch.zeros(Hp, Wp, dtype=torch.long, device=device)
    if s:
        label = 0
        for rows in (slice(0, -w), slice(-w, -s), slice(-s, None)):
            for cols in (slice(0, -w), slice(-w, -s), slice(-s, None)):
                region[rows, cols] = label
                label += 1
    real = torch.zeros(Hp, Wp, dtype=torch.bool, device=device)
    real[:H, :W] = True  # padding is in original coordinates: roll it as the tokens are
    if s:
        real = torch.roll(real, shifts=(-s, -s), dims=(0, 1))
    region = window_partition(region[None, None, :, :, None], w).flatten(2)  # (1, nW, N)
    real = window_partition(real[None, None, :, :, None], w).flatten(2)  # (1, nW, N)
    same_region = region[0, :, :, None] == region[0, :, None, :]  # (nW, N, N)
    itself = torch.eye(w * w, dtype=torch.bool, device=device)
    return same_region & (real[0, :, None, :] | itself)


@implementation(
    "shifted_window",
    "reference",
    priority={"cpu": 0, "cuda": 0},
    tolerances=REFERENCE_TOLERANCES,
    description="pad, roll, window partition, explicit masked softmax; readable ground truth",
)
def shifted_window_attention_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    window_size: int,
    shift_size: int = 0,
    rel_pos_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """Swin's (shifted) window attention with an explicit softmax.

    Args:
        q, k, v: (B, heads, H, W, d).
        window_size: w, the side of the square windows.
        shift_size: s in [0, w), the cyclic shift.
        rel_pos_bias: (heads, (2w-1)**2) relative position bias table, or None.

    Returns:
        (B, heads, H, W, d).
    """
    B, heads, H, W, d = q.shape
    w, s = window_size, shift_size
    q, k, v = (to_windows(t, w, s) for t in (q, k, v))  # (B, nW, heads, N, d)
    scores = q @ k.transpose(-2, -1) / math.sqrt(d)  # (B, nW, heads, N, N)
    if rel_pos_bias is not None:
        scores = scores + relative_position_bias(rel_pos_bias, w)  # (heads, N, N)
    allowed = window_attention_allowed(H, W, w, s, q.device)  # (nW, N, N)
    scores = scores.masked_fill(~allowed[:, None], float("-inf"))
    out = scores.softmax(dim=-1) @ v  # (B, nW, heads, N, d)
    return from_windows(out, w, s, H, W)
