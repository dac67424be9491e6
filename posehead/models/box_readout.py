"""Box readout: the encoder features inside each predicted box, sampled on a ``k×k`` grid.

An object query's embedding is a weighted *sum* of encoder values: it keeps which features an
object has, but not where inside the object each one sits, and that layout is what its
orientation is read from. Measured on the embedded benchmark (CHANGELOG, issue 14): a
learned query cross-attending to a crop's feature map does not learn the rotation (median
error 111° after 3500 steps, random rotations give about 126°); the same features flattened in
their spatial order do (38°). So the pose heads may also see the features at a ``k×k`` grid of
points in each predicted box, flattened in order (RoIAlign's idea, one sample per cell).

The readout is added to the object embedding through a zero-initialised projection, so a
model that gets one starts out computing exactly what it computed without it.

Two sources (``box_readout_source``): ``"memory"``, the encoder's first level (stride 8 at the
benchmark size), read as is; ``"image"``, the normalised input pixels, read through a small
convolution stack (RoIAlign on the image, then a crop CNN): a probe on ground-truth crops
learned the rotation from pixels (40.8° median) better than from frozen stride-8 features
(67.7°).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["BoxReadout"]


class BoxReadout(nn.Module):
    """``k×k`` bilinear samples of a feature map in each box → a ``d_out`` residual for the heads.

    Args:
        d_feature: channels ``d`` of the feature map.
        d_out: width of the object embedding it is added to (``m · d_model``).
        grid: ``k``, samples per box side.
        conv: read the ``k×k`` samples through three 3×3 convolutions (``d_feature`` → 32 → 64
            → 64 channels, the last two of stride 2; ``k`` a multiple of 4) before the
            projection, for a source of few channels such as the image.
    """

    def __init__(self, d_feature: int, d_out: int, grid: int, conv: bool = False) -> None:
        super().__init__()
        if grid <= 0:
            raise ValueError(f"grid must be a positive int, got {grid}")
        if conv and grid % 4:
            raise ValueError(f"a convolutional readout needs a grid that is a multiple of 4, got {grid}")
        self.grid = grid
        self.conv = None
        width = grid * grid * d_feature
        if conv:
            self.conv = nn.Sequential(
                nn.Conv2d(d_feature, 32, 3, padding=1),
                nn.GELU(),
                nn.Conv2d(32, 64, 3, stride=2, padding=1),
                nn.GELU(),
                nn.Conv2d(64, 64, 3, stride=2, padding=1),
                nn.GELU(),
            )
            width = 64 * (grid // 4) ** 2
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, d_out)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, feature_map: Tensor, boxes: Tensor, valid: tuple[float, float] = (1.0, 1.0)) -> Tensor:
        """Sample ``feature_map (B, d, H_f, W_f)`` in ``boxes (B, N, 4)`` (normalised cxcywh of the
        image) → ``(B, N, d_out)``; see :meth:`sample`."""
        samples = self.sample(feature_map, boxes, valid).to(self.proj.weight.dtype)  # [B, N, k·k, d]
        if self.conv is not None:
            B, N, _, d = samples.shape
            k = self.grid
            crops = samples.reshape(B * N, k, k, d).permute(0, 3, 1, 2)  # [B·N, d, k, k]
            samples = self.conv(crops).reshape(B, N, self.proj.in_features)  # no -1: B or N may be 0
        return self.proj(self.norm(samples.flatten(2)))

    def sample(self, feature_map: Tensor, boxes: Tensor, valid: tuple[float, float] = (1.0, 1.0)) -> Tensor:
        """The ``k×k`` bilinear samples ``(B, N, k·k, d)`` of ``feature_map (B, d, H_f, W_f)`` at the
        cell centres of each box of ``boxes (B, N, 4)``, row-major (top row first).

        ``valid`` ``(h, w)``: the fraction of the map's height and width that the image covers
        (the map is padded at the bottom/right to a multiple of the patch stride). Samples
        outside the map read zeros. Boxes are not differentiated through (they are detached).
        """
        if feature_map.dim() != 4 or boxes.dim() != 3 or boxes.shape[-1] != 4 or boxes.shape[0] != feature_map.shape[0]:
            raise ValueError(
                f"expected feature_map (B, d, H, W) and boxes (B, N, 4), got {tuple(feature_map.shape)} "
                f"and {tuple(boxes.shape)}"
            )
        B, N, _ = boxes.shape
        k = self.grid
        boxes = boxes.detach().to(feature_map.dtype)
        cx, cy, w, h = boxes.unbind(-1)  # [B, N]
        cells = (torch.arange(k, device=boxes.device, dtype=boxes.dtype) + 0.5) / k - 0.5  # cell centres of a unit box
        xs = (cx[..., None] + cells * w[..., None]) * valid[1]  # [B, N, k] in [0, 1] of the map
        ys = (cy[..., None] + cells * h[..., None]) * valid[0]
        grid = torch.stack(
            (xs[:, :, None, :].expand(B, N, k, k), ys[:, :, :, None].expand(B, N, k, k)), dim=-1
        )  # [B, N, k (row), k (column), 2] as (x, y)
        grid = grid.reshape(B, N * k, k, 2) * 2 - 1  # grid_sample's [-1, 1]
        sampled = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        d = feature_map.shape[1]  # not -1: an empty batch (B = 0) leaves it ambiguous
        return sampled.view(B, d, N, k * k).permute(0, 2, 3, 1)  # [B, N, k·k, d] in row-major cell order

    def extra_repr(self) -> str:
        return f"grid={self.grid}, conv={self.conv is not None}"
