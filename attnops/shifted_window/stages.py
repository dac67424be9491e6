"""Hierarchical Swin stages: ``PatchMerging`` and ``SwinStages`` (a local hierarchical encoder)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..checks import check_ndim, check_positive_int
from .module import SwinBlock

__all__ = ["PatchMerging", "SwinStages"]


class PatchMerging(nn.Module):
    """Swin's 2×2 patch merging: (B, H, W, d_in) → (B, ceil(H/2), ceil(W/2), d_out).

    Each 2×2 neighbourhood is concatenated (order (0,0), (1,0), (0,1), (1,1) as Swin/timm),
    layer-normed and projected without bias. An odd H or W gets one zero row/column at the
    bottom/right first.
    """

    def __init__(self, d_in: int, d_out: int) -> None:
        super().__init__()
        check_positive_int("d_in", d_in)
        check_positive_int("d_out", d_out)
        self.d_in = d_in
        self.norm = nn.LayerNorm(4 * d_in)
        self.reduction = nn.Linear(4 * d_in, d_out, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, H, W, d_in) → (B, ceil(H/2), ceil(W/2), d_out)."""
        check_ndim("x", x, 4, "(B, H, W, C)")
        if x.shape[-1] != self.d_in:
            raise ValueError(f"x must have C = d_in = {self.d_in} channels, got shape {tuple(x.shape)}")
        H, W = x.shape[1:3]
        x = F.pad(x, (0, 0, 0, W % 2, 0, H % 2))
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1)
        return self.reduction(self.norm(x))


class SwinStages(nn.Module):
    """Swin's hierarchy of stages on a (B, H, W, in_dim) token map.

    Stage 0 maps ``in_dim`` to ``dims[0]`` with a linear layer (identity if they are equal);
    stage i > 0 starts with a :class:`PatchMerging` (halving H and W). Each stage then has
    ``depths[i]`` :class:`SwinBlock` s whose shift alternates 0, ``window_size // 2``. Each
    stage's output goes through its own LayerNorm (as Swin's detection backbone), because the
    pre-norm blocks leave the residual stream unnormalised.

    Args:
        in_dim: channels of the input map.
        dims, depths, heads: per stage: channels, number of blocks, attention heads.
        window_size: window side of every block.
        impl: implementation of the ``"shifted_window"`` operator for every block.

    Forward: x (B, H, W, in_dim) → list of (B, H_i, W_i, dims[i]) with H_0 = H and
    H_i = ceil(H_{i-1} / 2) (W likewise).
    """

    def __init__(
        self,
        in_dim: int,
        dims: Sequence[int] = (96, 192, 384, 768),
        depths: Sequence[int] = (2, 2, 6, 2),
        heads: Sequence[int] = (3, 6, 12, 24),
        window_size: int = 7,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        check_positive_int("in_dim", in_dim)
        if not (len(dims) == len(depths) == len(heads) >= 1):
            raise ValueError(
                "dims, depths and heads must be non-empty and of one length (one entry per "
                f"stage), got {len(dims)}, {len(depths)}, {len(heads)}"
            )
        for i, depth in enumerate(depths):
            check_positive_int(f"depths[{i}]", depth)
        self.in_dim, self.dims = in_dim, tuple(dims)
        self.stages = nn.ModuleList()
        for i, (dim, depth, n_heads) in enumerate(zip(dims, depths, heads)):
            if i == 0:
                entry: nn.Module = nn.Identity() if in_dim == dim else nn.Linear(in_dim, dim)
            else:
                entry = PatchMerging(dims[i - 1], dim)
            blocks = [
                SwinBlock(dim, n_heads, window_size, 0 if j % 2 == 0 else window_size // 2, impl=impl)
                for j in range(depth)
            ]
            self.stages.append(nn.Sequential(entry, *blocks))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for dim in dims)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x (B, H, W, in_dim) → [(B, H_i, W_i, dims[i]) for each stage]."""
        check_ndim("x", x, 4, "(B, H, W, C)")
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"x must have C = in_dim = {self.in_dim} channels, got shape {tuple(x.shape)}")
        outs = []
        for stage, norm in zip(self.stages, self.norms):
            x = stage(x)
            outs.append(norm(x))
        return outs
