"""The four encoders, chosen by attnops operator family through a small registry.

Every encoder has one interface::

    memory, queries = encoder(levels, pad_masks, queries=None, query_pos=None)

* ``levels``: list of ``L`` channel-last maps ``(B, H_l, W_l, C)`` from :class:`PatchEmbedding`;
* ``pad_masks``: list of ``L`` bool maps ``(H_l, W_l)``, True where a token covers only the
  padding added to reach a multiple of the largest stride (or None: no padding);
* ``queries``/``query_pos``: ``(B, Nq, d)`` object queries and their positional embedding,
  used only by the early-fusion encoder, which returns them updated (the others return
  ``queries`` unchanged);
* ``memory``: a :class:`EncoderMemory` the decoder cross-attends to.

Operators are attnops modules built with the configured ``impl``. Each encoder is declared by
one builder function, ``@register_encoder(family)``, that builds the patch embedding and the
encoder from a :class:`~posehead.models.config.PoseHeadConfig`; ``config.encoder`` names it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

import attnops

from .embedding import EncoderMemory, PatchEmbedding, feed_forward, flatten_levels

if TYPE_CHECKING:  # annotations only: the config imports this module for list_encoders()
    from .config import PoseHeadConfig

__all__ = [
    "DeformableEncoder",
    "EarlyFusionEncoder",
    "GlobalEncoder",
    "SwinEncoder",
    "build_encoder",
    "list_encoders",
    "register_encoder",
]

#: ``config → (patch embedding, encoder)``, built in that order.
EncoderBuilder = Callable[["PoseHeadConfig"], "tuple[PatchEmbedding, nn.Module]"]

_ENCODERS: dict[str, EncoderBuilder] = {}


def register_encoder(family: str) -> Callable[[EncoderBuilder], EncoderBuilder]:
    """Declare the builder of the encoder made from attnops operator ``family``."""

    def register(builder: EncoderBuilder) -> EncoderBuilder:
        if family in _ENCODERS:
            raise ValueError(f"an encoder for operator family {family!r} is already registered")
        _ENCODERS[family] = builder
        return builder

    return register


def list_encoders() -> tuple[str, ...]:
    """Operator families with an encoder, in registration order."""
    return tuple(_ENCODERS)


def build_encoder(config: PoseHeadConfig) -> tuple[PatchEmbedding, nn.Module]:
    """The patch embedding and encoder of ``config.encoder``."""
    if config.encoder not in _ENCODERS:
        raise ValueError(f"no encoder for operator family {config.encoder!r}; encoders: {', '.join(_ENCODERS)}")
    return _ENCODERS[config.encoder](config)


class GlobalEncoderLayer(nn.Module):
    """DETR's post-norm encoder layer; position added to queries and keys of every layer."""

    def __init__(self, d: int, n_heads: int, ffn_dim: int, dropout: float, impl: str) -> None:
        super().__init__()
        self.self_attn = attnops.GlobalAttention(d, n_heads, dropout=0.0, impl=impl)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = feed_forward(d, ffn_dim, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, pos: Tensor, padding_mask: Tensor | None) -> Tensor:
        q = x + pos
        x = self.norm1(x + self.dropout(self.self_attn(q, q, x, key_padding_mask=padding_mask)))
        return self.norm2(x + self.dropout(self.ffn(x)))


class GlobalEncoder(nn.Module):
    """Global self-attention over all tokens of all levels (DETR; the baseline uses one level)."""

    def __init__(
        self,
        d: int,
        n_heads: int,
        ffn_dim: int,
        num_layers: int,
        n_levels: int,
        dropout: float = 0.0,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        self.level_embed = nn.Parameter(torch.randn(n_levels, d) * 0.02)
        self.layers = nn.ModuleList(GlobalEncoderLayer(d, n_heads, ffn_dim, dropout, impl) for _ in range(num_layers))

    def forward(self, levels, pad_masks, queries=None, query_pos=None):
        memory = flatten_levels(levels, pad_masks, self.level_embed)
        x = memory.tokens
        for layer in self.layers:
            x = layer(x, memory.pos, memory.padding_mask)
        return memory.replace(tokens=x), queries


def encoder_reference_points(
    shapes: Sequence[tuple[int, int]], n_levels: int, device: torch.device, dtype: torch.dtype
) -> Tensor:
    """Each token's centre, normalised to [0, 1], repeated for every level: ``(1, S, L, 2)`` (x, y)."""
    refs = []
    for H, W in shapes:
        y, x = torch.meshgrid(
            (torch.arange(H, device=device, dtype=dtype) + 0.5) / H,
            (torch.arange(W, device=device, dtype=dtype) + 0.5) / W,
            indexing="ij",
        )
        refs.append(torch.stack((x.flatten(), y.flatten()), -1))
    return torch.cat(refs, 0)[None, :, None, :].expand(1, -1, n_levels, 2)


class DeformableEncoderLayer(nn.Module):
    """Deformable DETR's encoder layer: multi-scale deformable self-attention + FFN, post-norm."""

    def __init__(
        self, d: int, n_heads: int, ffn_dim: int, n_levels: int, n_points: int, dropout: float, impl: str
    ) -> None:
        super().__init__()
        self.self_attn = attnops.MSDeformAttn(d, n_levels, n_heads, n_points, impl=impl)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = feed_forward(d, ffn_dim, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, pos: Tensor, reference_points: Tensor, memory: EncoderMemory) -> Tensor:
        attn = self.self_attn(  # shapes as Python ints: no device→host read per call
            x + pos, reference_points, x, list(memory.shapes), memory.level_start_index, memory.padding_mask
        )
        x = self.norm1(x + self.dropout(attn))
        return self.norm2(x + self.dropout(self.ffn(x)))


class DeformableEncoder(nn.Module):
    """Multi-resolution deformable encoder (Deformable DETR) over ``n_levels`` token maps."""

    def __init__(
        self,
        d: int,
        n_heads: int,
        ffn_dim: int,
        num_layers: int,
        n_levels: int,
        n_points: int = 4,
        dropout: float = 0.0,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        self.n_levels = n_levels
        self.level_embed = nn.Parameter(torch.randn(n_levels, d) * 0.02)
        self.layers = nn.ModuleList(
            DeformableEncoderLayer(d, n_heads, ffn_dim, n_levels, n_points, dropout, impl) for _ in range(num_layers)
        )

    def forward(self, levels, pad_masks, queries=None, query_pos=None):
        memory = flatten_levels(levels, pad_masks, self.level_embed)
        x = memory.tokens
        ref = encoder_reference_points(memory.shapes, self.n_levels, x.device, x.dtype).expand(x.shape[0], -1, -1, -1)
        for layer in self.layers:
            x = layer(x, memory.pos, ref, memory)
        return memory.replace(tokens=x), queries


class SwinEncoder(nn.Module):
    """Hierarchical shifted-window encoder (Swin) on one fine token map.

    ``attnops.SwinStages`` turns the stride-``s`` map into stages at strides ``s, 2s, 4s, …``;
    the stages listed in ``memory_stages`` are projected to ``d`` (Linear + LayerNorm) and
    flattened with sine + level positions for the decoder's cross-attention.
    """

    def __init__(
        self,
        in_dim: int,
        dims: Sequence[int],
        depths: Sequence[int],
        heads: Sequence[int],
        d: int,
        memory_stages: Sequence[int],
        window_size: int = 7,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        self.stages = attnops.SwinStages(in_dim, dims, depths, heads, window_size=window_size, impl=impl)
        self.memory_stages = tuple(memory_stages)
        self.proj = nn.ModuleList(nn.Sequential(nn.Linear(dims[i], d), nn.LayerNorm(d)) for i in self.memory_stages)
        self.level_embed = nn.Parameter(torch.randn(len(self.memory_stages), d) * 0.02)

    def forward(self, levels, pad_masks, queries=None, query_pos=None):
        outs = self.stages(levels[0])
        maps = [proj(outs[i]) for proj, i in zip(self.proj, self.memory_stages)]
        masks: list[Tensor | None] = []
        m = pad_masks[0]
        for x in maps:  # a coarse token is padding if all the fine tokens it merges are
            H, W = x.shape[1:3]
            if m is None or m.shape[0] % H or m.shape[1] % W:
                masks.append(None)  # nothing padded (or an irregular size): keep every token
            else:
                masks.append(m.view(H, m.shape[0] // H, W, m.shape[1] // W).all(3).all(1))
        return flatten_levels(maps, masks, self.level_embed), queries


class EarlyFusionEncoder(nn.Module):
    """ViDT-style encoder: the object queries pass through every block with the patch tokens.

    Positions (sine + level for patches, the learned query embedding for queries) are added
    once at the input, as the fused blocks have no positional arguments. Works on one level.
    """

    def __init__(
        self,
        d: int,
        n_heads: int,
        num_layers: int,
        mlp_ratio: float = 4.0,
        window_size: int | None = None,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        self.level_embed = nn.Parameter(torch.randn(1, d) * 0.02)
        self.blocks = nn.ModuleList(
            attnops.EarlyFusionBlock(
                d,
                n_heads,
                window_size=window_size,
                shift_size=0 if window_size is None or i % 2 == 0 else window_size // 2,
                mlp_ratio=mlp_ratio,
                impl=impl,
            )
            for i in range(num_layers)
        )
        self.norm_patches, self.norm_queries = nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, levels, pad_masks, queries=None, query_pos=None):
        if len(levels) != 1:
            raise ValueError(f"the early-fusion encoder works on one token map, got {len(levels)} levels")
        if queries is None or query_pos is None:
            raise ValueError("the early-fusion encoder needs the object queries and their positional embedding")
        memory = flatten_levels(levels, pad_masks, self.level_embed)
        B, H, W, d = levels[0].shape
        patches = levels[0] + memory.pos.view(1, H, W, d)
        q = queries + query_pos
        for block in self.blocks:
            patches, q = block(patches, q)
        return memory.replace(tokens=self.norm_patches(patches.flatten(1, 2))), self.norm_queries(q)


# --------------------------------------------------------------------------- builders


@register_encoder("global")
def build_global(c: PoseHeadConfig) -> tuple[PatchEmbedding, nn.Module]:
    patch_embed = PatchEmbedding(c.strides, c.d_model, c.stem_channels, stem_blocks=c.stem_blocks)
    return patch_embed, GlobalEncoder(
        c.d_model, c.n_heads, c.ffn_dim, c.encoder_layers, len(c.strides), c.dropout, c.impl_for("global")
    )


@register_encoder("shifted_window")
def build_shifted_window(c: PoseHeadConfig) -> tuple[PatchEmbedding, nn.Module]:
    d = c.d_model
    dims, depths = c.swin_dims_resolved, c.swin_depths_resolved
    head_dim = d // c.n_heads
    heads = tuple(max(1, dim // head_dim) for dim in dims)
    patch_embed = PatchEmbedding(
        c.strides, dims[0], c.stem_channels, pad_multiple=c.strides[0] * 2 ** (len(dims) - 1), stem_blocks=c.stem_blocks
    )
    assert isinstance(c.window_size, int)  # PoseHeadConfig requires it for this encoder
    encoder = SwinEncoder(
        dims[0],
        dims,
        depths,
        heads,
        d,
        c.memory_stages,
        c.window_size,
        c.impl_for("shifted_window"),
    )
    return patch_embed, encoder


@register_encoder("deformable")
def build_deformable(c: PoseHeadConfig) -> tuple[PatchEmbedding, nn.Module]:
    patch_embed = PatchEmbedding(c.strides, c.d_model, c.stem_channels, stem_blocks=c.stem_blocks)
    encoder = DeformableEncoder(
        c.d_model,
        c.n_heads,
        c.ffn_dim,
        c.encoder_layers,
        len(c.strides),
        c.n_points,
        c.dropout,
        c.impl_for("deformable"),
    )
    return patch_embed, encoder


@register_encoder("early_fusion")
def build_early_fusion(c: PoseHeadConfig) -> tuple[PatchEmbedding, nn.Module]:
    patch_embed = PatchEmbedding(c.strides, c.d_model, c.stem_channels, stem_blocks=c.stem_blocks)
    d = c.d_model
    return patch_embed, EarlyFusionEncoder(
        d, c.n_heads, c.encoder_layers, c.ffn_dim / d, c.window_size, c.impl_for("early_fusion")
    )
