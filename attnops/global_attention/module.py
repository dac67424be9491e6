"""``GlobalAttention``: projections around the global attention functional core."""

from __future__ import annotations

import torch
from torch import nn

from ..checks import check_channels, check_heads, check_ndim
from ..registry import operator_module, registry
from .functional import OPERATOR, global_attention

__all__ = ["GlobalAttention"]


@operator_module(OPERATOR)
class GlobalAttention(nn.Module):
    """Multi-head attention with q/k/v/output projections (``nn.MultiheadAttention``-like,
    batch first), computed by the ``"global"`` operator.

    Args:
        d_model: token width C.
        n_heads: number of heads; must divide ``d_model``.
        dropout: dropout on the output (after the output projection). The attention weights
            are not dropped: the functional core is deterministic for every implementation.
        bias: whether the four projections have a bias.
        impl: implementation name, checked once here; ``"auto"`` picks per call.
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        dropout: float = 0.0,
        bias: bool = True,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        check_heads(d_model, n_heads)
        if impl != "auto":
            registry.implementation("global", impl)  # unknown names fail here, not mid-forward
        self.d_model, self.n_heads, self.impl = d_model, n_heads, impl
        self.q_proj = nn.Linear(d_model, d_model, bias=bias)
        self.k_proj = nn.Linear(d_model, d_model, bias=bias)
        self.v_proj = nn.Linear(d_model, d_model, bias=bias)
        self.out_proj = nn.Linear(d_model, d_model, bias=bias)
        self.dropout = nn.Dropout(dropout)
        for proj in (self.q_proj, self.k_proj, self.v_proj, self.out_proj):
            nn.init.xavier_uniform_(proj.weight)  # per projection; biases start at zero
            if proj.bias is not None:
                nn.init.zeros_(proj.bias)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, C) → (B, heads, N, C / heads)."""
        B, N, _ = x.shape
        return x.view(B, N, self.n_heads, self.d_model // self.n_heads).transpose(1, 2)

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor | None = None,
        value: torch.Tensor | None = None,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend from ``query`` to ``key``/``value``.

        Args:
            query: (B, Nq, C).
            key: (B, Nk, C); defaults to ``query`` (self-attention).
            value: (B, Nk, C); defaults to ``key``.
            key_padding_mask: (B, Nk) bool, True = ignore that key; or None.

        Returns:
            (B, Nq, C).
        """
        key = query if key is None else key
        value = key if value is None else value
        for name, t in (("query", query), ("key", key), ("value", value)):
            check_ndim(name, t, 3, "(B, N, C)")
            check_channels(name, t, self.d_model)
        if value.shape[:2] != key.shape[:2]:
            raise ValueError(
                f"value must have the (B, Nk) of key {tuple(key.shape[:2])}, got shape {tuple(value.shape)}"
            )
        B, Nq, C = query.shape
        out = global_attention(
            self._heads(self.q_proj(query)),
            self._heads(self.k_proj(key)),
            self._heads(self.v_proj(value)),
            key_padding_mask,
            impl=self.impl,
        )  # (B, heads, Nq, C / heads)
        return self.dropout(self.out_proj(out.transpose(1, 2).reshape(B, Nq, C)))
