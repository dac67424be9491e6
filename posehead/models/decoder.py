"""The DETR decoder: object queries attend to themselves and to the encoder memory.

Cross-attention is one of :data:`CROSS_ATTENTIONS` (``PoseHeadConfig.decoder_cross_attention``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

import attnops

from .embedding import EncoderMemory, feed_forward

__all__ = ["CROSS_ATTENTIONS", "DecoderLayer", "PoseDecoder"]

#: attnops families the decoder's cross-attention can be built from.
CROSS_ATTENTIONS = ("global", "deformable")


class DecoderLayer(nn.Module):
    """Post-norm DETR decoder layer: query self-attention, cross-attention, FFN.

    Cross-attention is global (keys = memory tokens + positions) or multi-scale deformable
    (Deformable DETR: sampling around each query's reference point on every level).
    """

    def __init__(
        self,
        d: int,
        n_heads: int,
        ffn_dim: int,
        dropout: float,
        cross: str,
        n_levels: int,
        n_points: int,
        self_attn_impl: str = "auto",
        cross_attn_impl: str = "auto",
    ) -> None:
        super().__init__()
        self.cross = cross
        self.self_attn = attnops.GlobalAttention(d, n_heads, impl=self_attn_impl)
        if cross == "deformable":
            self.cross_attn: nn.Module = attnops.MSDeformAttn(d, n_levels, n_heads, n_points, impl=cross_attn_impl)
        else:
            self.cross_attn = attnops.GlobalAttention(d, n_heads, impl=cross_attn_impl)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = feed_forward(d, ffn_dim, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(self, tgt: Tensor, query_pos: Tensor, reference_points: Tensor | None, memory: EncoderMemory) -> Tensor:
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.dropout(self.self_attn(q, q, tgt)))
        if self.cross == "deformable":
            attn = self.cross_attn(
                tgt + query_pos,
                reference_points,
                memory.tokens,
                list(memory.shapes),
                memory.level_start_index,
                memory.padding_mask,
            )
        else:
            attn = self.cross_attn(
                tgt + query_pos, memory.tokens + memory.pos, memory.tokens, key_padding_mask=memory.padding_mask
            )
        tgt = self.norm2(tgt + self.dropout(attn))
        return self.norm3(tgt + self.dropout(self.ffn(tgt)))


class PoseDecoder(nn.Module):
    """A stack of :class:`DecoderLayer`; returns every layer's output for the per-layer heads.

    For deformable cross-attention each query's reference point is ``sigmoid(Linear(query_pos))``
    (Deformable DETR, single stage), shared by all levels and layers.
    """

    def __init__(
        self,
        d: int,
        n_heads: int,
        ffn_dim: int,
        num_layers: int,
        dropout: float,
        cross: str,
        n_levels: int,
        n_points: int,
        self_attn_impl: str = "auto",
        cross_attn_impl: str = "auto",
    ) -> None:
        super().__init__()
        self.n_levels = n_levels
        self.layers = nn.ModuleList(
            DecoderLayer(d, n_heads, ffn_dim, dropout, cross, n_levels, n_points, self_attn_impl, cross_attn_impl)
            for _ in range(num_layers)
        )
        self.reference_points = nn.Linear(d, 2) if cross == "deformable" else None
        if self.reference_points is not None:
            nn.init.xavier_uniform_(self.reference_points.weight)
            nn.init.zeros_(self.reference_points.bias)

    def initial_reference_points(self, query_pos: Tensor) -> Tensor | None:
        """``query_pos (B, Nq, d)`` → each query's reference point ``(B, Nq, 2)`` in [0, 1] as
        (x, y); None without deformable cross-attention."""
        return None if self.reference_points is None else self.reference_points(query_pos).sigmoid()

    def forward(
        self, tgt: Tensor, query_pos: Tensor, memory: EncoderMemory, reference_points: Tensor | None = None
    ) -> Tensor:
        """``tgt``, ``query_pos`` ``(B, Nq, d)`` → ``(num_layers, B, Nq, d)``.

        ``reference_points`` ``(B, Nq, 2)``: as :meth:`initial_reference_points` (computed here
        when not given; pass them in to reuse them, e.g. as the heads' anchors)."""
        ref = reference_points
        if ref is None:
            ref = self.initial_reference_points(query_pos)
        per_level = None if ref is None else ref[:, :, None, :].expand(-1, -1, self.n_levels, -1)
        outputs = []
        for layer in self.layers:
            tgt = layer(tgt, query_pos, per_level, memory)
            outputs.append(tgt)
        return torch.stack(outputs)
