"""``ShiftedWindowAttention`` (projections + bias table) and ``SwinBlock`` (pre-norm block)."""

from __future__ import annotations

import torch
from torch import nn

from ..checks import check_channels, check_heads, check_ndim
from ..registry import operator_module, registry
from .functional import OPERATOR, shifted_window_attention
from .inputs import check_window_args

__all__ = ["ShiftedWindowAttention", "SwinBlock"]


def relative_position_bias_table(n_heads: int, window_size: int) -> nn.Parameter:
    """Swin's relative position bias table, (n_heads, (2w-1)**2), trunc-normal std 0.02."""
    table = nn.Parameter(torch.empty(n_heads, (2 * window_size - 1) ** 2))
    nn.init.trunc_normal_(table, std=0.02)
    return table


@operator_module(OPERATOR)
class ShiftedWindowAttention(nn.Module):
    """Swin's window attention layer on a (B, H, W, C) map.

    Owns the fused qkv projection, the output projection and the relative position bias
    table ``relative_position_bias_table`` of shape (n_heads, (2w-1)**2) — note: the
    transpose of the ``((2w-1)**2, n_heads)`` layout in Swin/timm checkpoints.

    Args:
        d_model: channels C; ``n_heads`` must divide it.
        n_heads: attention heads.
        window_size: side w of the square windows.
        shift_size: cyclic shift in [0, w); Swin alternates 0 and w // 2.
        qkv_bias: whether the qkv projection has a bias.
        impl: implementation of the ``"shifted_window"`` operator, checked once here.
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        window_size: int = 7,
        shift_size: int = 0,
        qkv_bias: bool = True,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        check_heads(d_model, n_heads)
        check_window_args(window_size, shift_size)
        if impl != "auto":
            registry.implementation("shifted_window", impl)  # unknown names fail here
        self.d_model, self.n_heads, self.impl = d_model, n_heads, impl
        self.window_size, self.shift_size = window_size, shift_size
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=qkv_bias)
        self.proj = nn.Linear(d_model, d_model)
        self.relative_position_bias_table = relative_position_bias_table(n_heads, window_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, H, W, C) → (B, H, W, C)."""
        check_ndim("x", x, 4, "(B, H, W, C)")
        check_channels("x", x, self.d_model)
        B, H, W, C = x.shape
        qkv = self.qkv(x).view(B, H, W, 3, self.n_heads, C // self.n_heads)
        q, k, v = qkv.permute(3, 0, 4, 1, 2, 5)  # each (B, heads, H, W, C / heads)
        out = shifted_window_attention(
            q,
            k,
            v,
            self.window_size,
            self.shift_size,
            self.relative_position_bias_table,
            impl=self.impl,
        )  # (B, heads, H, W, C / heads)
        return self.proj(out.permute(0, 2, 3, 1, 4).reshape(B, H, W, C))

    def extra_repr(self) -> str:
        return (
            f"d_model={self.d_model}, n_heads={self.n_heads}, window_size={self.window_size}, "
            f"shift_size={self.shift_size}, impl={self.impl!r}"
        )


def block_mlp(d_model: int, mlp_ratio: float) -> nn.Sequential:
    """The transformer block MLP (C → mlp_ratio·C → C, GELU) shared by Swin and early fusion."""
    if not mlp_ratio > 0:
        raise ValueError(f"mlp_ratio must be > 0, got {mlp_ratio!r}")
    hidden = max(1, round(d_model * mlp_ratio))
    return nn.Sequential(nn.Linear(d_model, hidden), nn.GELU(), nn.Linear(hidden, d_model))


class SwinBlock(nn.Module):
    """Pre-norm Swin block on (B, H, W, C): ``x + attn(norm(x))``, then ``x + mlp(norm(x))``.

    Args:
        d_model, n_heads, window_size, shift_size, impl: as :class:`ShiftedWindowAttention`.
        mlp_ratio: hidden width of the MLP as a multiple of ``d_model``.
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        window_size: int = 7,
        shift_size: int = 0,
        mlp_ratio: float = 4.0,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = ShiftedWindowAttention(d_model, n_heads, window_size, shift_size, impl=impl)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = block_mlp(d_model, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, H, W, C) → (B, H, W, C)."""
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))
