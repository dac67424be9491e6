"""Image → token levels → flattened memory: patch embedding, positional encodings, ``EncoderMemory``.

The shared layers of every encoder (timm's ``layers/``): :class:`PatchEmbedding` turns an image
into ``L`` channel-last token maps, :func:`flatten_levels` flattens them with sine + level
positions into the :class:`EncoderMemory` the decoder cross-attends to, and :func:`feed_forward`
is the transformer FFN.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from attnops.deformable.inputs import shapes_on_device, to_device_without_sync

__all__ = [
    "EncoderMemory",
    "PatchEmbedding",
    "StemBlock",
    "feed_forward",
    "flatten_levels",
    "sine_position_encoding",
]


@dataclasses.dataclass
class EncoderMemory:
    """Multi-resolution tokens, flattened level after level (Deformable DETR's layout).

    Attributes:
        tokens: ``(B, S, d)``, ``S = Σ H_l·W_l``.
        pos: ``(B or 1, S, d)`` sine position encoding + level embedding.
        spatial_shapes: ``(L, 2)`` int64 ``(H_l, W_l)``.
        level_start_index: ``(L,)`` int64 offset of each level in ``S``.
        padding_mask: ``(B, S)`` bool, True = padding token; None when there is none.
        shapes: the same ``(H_l, W_l)`` as Python ints, for host-side loops (no GPU sync).
    """

    tokens: Tensor
    pos: Tensor
    spatial_shapes: Tensor
    level_start_index: Tensor
    padding_mask: Tensor | None = None
    shapes: tuple[tuple[int, int], ...] = ()

    def replace(self, **changes: Any) -> EncoderMemory:
        return dataclasses.replace(self, **changes)


def sine_position_encoding(
    H: int, W: int, d: int, device: torch.device, dtype: torch.dtype, temperature: float = 10000.0
) -> Tensor:
    """DETR's 2D sine encoding ``(H, W, d)``: ``d/2`` channels for y, then ``d/2`` for x.

    Positions are normalised to ``(i + 0.5) / H · 2π`` (Deformable DETR's variant), so maps of
    different resolutions share one coordinate frame. ``d`` must be divisible by 4.
    """
    if d % 4:
        raise ValueError(f"d_model must be divisible by 4 for the sine position encoding, got {d}")
    npf = d // 2
    y = (torch.arange(H, device=device, dtype=torch.float32) + 0.5) / H * (2 * math.pi)
    x = (torch.arange(W, device=device, dtype=torch.float32) + 0.5) / W * (2 * math.pi)
    dim_t = temperature ** (2 * (torch.arange(npf, device=device, dtype=torch.float32) // 2) / npf)
    pos_y = y[:, None] / dim_t  # [H, npf]
    pos_x = x[:, None] / dim_t  # [W, npf]
    pos_y = torch.stack((pos_y[:, 0::2].sin(), pos_y[:, 1::2].cos()), dim=2).flatten(1)
    pos_x = torch.stack((pos_x[:, 0::2].sin(), pos_x[:, 1::2].cos()), dim=2).flatten(1)
    pos = torch.cat((pos_y[:, None, :].expand(H, W, npf), pos_x[None, :, :].expand(H, W, npf)), dim=-1)
    return pos.to(dtype)  # [H, W, d]


def flatten_levels(levels: Sequence[Tensor], pad_masks: Sequence[Tensor | None], level_embed: Tensor) -> EncoderMemory:
    """Flatten ``L`` maps ``(B, H_l, W_l, d)`` into an :class:`EncoderMemory` with positions.

    ``level_embed`` ``(L, d)`` is added to each level's sine encoding.
    """
    B, d = levels[0].shape[0], levels[0].shape[-1]
    device, dtype = levels[0].device, levels[0].dtype
    tokens, pos, masks = [], [], []
    for lvl, (x, m) in enumerate(zip(levels, pad_masks)):
        H, W = x.shape[1:3]
        tokens.append(x.flatten(1, 2))  # [B, H*W, d]
        pos.append((sine_position_encoding(H, W, d, device, dtype) + level_embed[lvl].to(dtype)).flatten(0, 1))
        masks.append(m.flatten() if m is not None else torch.zeros(H * W, dtype=torch.bool, device=device))
    hw = tuple((int(x.shape[1]), int(x.shape[2])) for x in levels)
    # cached per (shapes, device), no sync; graph constants under torch.compile
    shapes = shapes_on_device(hw, device)
    starts = to_device_without_sync(torch.tensor([sum(h * w for h, w in hw[:i]) for i in range(len(hw))]), device)
    any_pad = any(m is not None for m in pad_masks)
    mask = torch.cat(masks)[None].expand(B, -1) if any_pad else None
    return EncoderMemory(torch.cat(tokens, 1), torch.cat(pos, 0)[None], shapes, starts, mask, hw)


def feed_forward(d: int, hidden: int, dropout: float) -> nn.Sequential:
    """The transformer FFN: Linear → ReLU → Dropout → Linear (DETR)."""
    return nn.Sequential(nn.Linear(d, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(hidden, d))


# --------------------------------------------------------------------------- patch embedding


class StemBlock(nn.Module):
    """A residual block on the stem's stride-4 features ``(B, C, H, W)`` → the same shape:
    ``x + GN(conv(GELU(GN(conv(x)))))`` with two 3×3 convolutions.

    The last GroupNorm's scale and shift start at zero, so a new block is the identity (ResNet's
    zero-γ start): stem blocks added to trained weights leave the model computing what it did.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        groups = math.gcd(8, channels)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups, channels)
        nn.init.zeros_(self.norm2.weight)
        nn.init.zeros_(self.norm2.bias)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.norm2(self.conv2(F.gelu(self.norm1(self.conv1(x)))))


class PatchEmbedding(nn.Module):
    """Image ``(B, 3, H, W)`` → ``L`` token maps ``(B, H/s_l, W/s_l, d_out)``, one per stride.

    Each level is a linear projection of non-overlapping ``s×s`` patches (a convolution with
    kernel = stride), followed by LayerNorm. With ``stem_channels > 0`` a small conv stem
    (two 3×3 stride-2 convolutions, GroupNorm, GELU) first turns the image into stride-4
    features and the patches are taken from those (all strides must then be multiples of 4);
    ``stem_blocks`` residual :class:`StemBlock` s follow it at stride 4.

    The image is zero-padded at the bottom/right to a multiple of ``pad_multiple`` (default:
    the largest stride; a hierarchical encoder that halves further passes its coarsest
    stride); ``pad_masks[l]`` marks the tokens that cover only padding (None when nothing
    was padded).
    """

    def __init__(
        self,
        strides: Sequence[int],
        d_out: int,
        stem_channels: int = 0,
        in_channels: int = 3,
        pad_multiple: int | None = None,
        stem_blocks: int = 0,
    ) -> None:
        super().__init__()
        self.strides = tuple(int(s) for s in strides)
        if not self.strides or any(s <= 0 for s in self.strides):
            raise ValueError(f"strides must be positive ints, got {strides!r}")
        self.pad_multiple = pad_multiple if pad_multiple is not None else max(self.strides)
        if any(self.pad_multiple % s for s in self.strides):
            raise ValueError(f"pad_multiple must be a multiple of every stride {self.strides}, got {self.pad_multiple}")
        if stem_blocks and stem_channels <= 0:
            raise ValueError(f"stem_blocks needs a conv stem (stem_channels > 0), got stem_blocks={stem_blocks}")
        if stem_channels > 0:
            bad = [s for s in self.strides if s % 4]
            if bad:
                raise ValueError(
                    f"with a conv stem (stride 4) every stride must be a multiple of 4, got {self.strides}"
                )
            half = max(1, stem_channels // 2)
            self.stem: nn.Module = nn.Sequential(
                nn.Conv2d(in_channels, half, 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(math.gcd(8, half), half),
                nn.GELU(),
                nn.Conv2d(half, stem_channels, 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(math.gcd(8, stem_channels), stem_channels),
                nn.GELU(),
            )
            base, channels = 4, stem_channels
        else:
            self.stem = nn.Identity()
            base, channels = 1, in_channels
        # a separate module, so weights trained without blocks keep their keys (empty: no keys)
        self.stem_blocks = nn.Sequential(*(StemBlock(stem_channels) for _ in range(stem_blocks)))
        self.base_stride = base
        self.proj = nn.ModuleList(
            nn.Conv2d(channels, d_out, kernel_size=s // base, stride=s // base) for s in self.strides
        )
        self.norms = nn.ModuleList(nn.LayerNorm(d_out) for _ in self.strides)

    def forward(self, images: Tensor) -> tuple[list[Tensor], list[Tensor | None]]:
        """images ``(B, C, H, W)`` → (levels ``[(B, H_l, W_l, d)]``, pad_masks ``[(H_l, W_l)] | None``)."""
        B, _, H, W = images.shape
        s_max = self.pad_multiple
        Hp, Wp = math.ceil(H / s_max) * s_max, math.ceil(W / s_max) * s_max
        x = F.pad(images, (0, Wp - W, 0, Hp - H)) if (Hp, Wp) != (H, W) else images
        feats = self.stem_blocks(self.stem(x))
        levels: list[Tensor] = []
        masks: list[Tensor | None] = []
        for s, proj, norm in zip(self.strides, self.proj, self.norms):
            levels.append(norm(proj(feats).permute(0, 2, 3, 1)))  # [B, Hp/s, Wp/s, d]
            if (Hp, Wp) == (H, W):
                masks.append(None)
            else:  # a token is padding if its patch starts at or beyond the image edge
                rows = torch.arange(Hp // s, device=images.device) * s >= H
                cols = torch.arange(Wp // s, device=images.device) * s >= W
                masks.append(rows[:, None] | cols[None, :])
        return levels, masks
