"""ViDT's reconfigured attention module (RAM) and a pre-norm block around it."""

from __future__ import annotations

import torch
from torch import nn

from ..checks import check_channels, check_heads, check_ndim
from ..global_attention import global_attention
from ..registry import operator_module, registry
from ..shifted_window import check_window_args, shifted_window_attention
from ..shifted_window.module import block_mlp, relative_position_bias_table
from .functional import OPERATOR, early_fusion_attention

__all__ = ["EarlyFusionAttention", "EarlyFusionBlock"]


@operator_module(OPERATOR)
class EarlyFusionAttention(nn.Module):
    """ViDT's RAM: patch tokens and object-query tokens through ONE shared qkv projection.

    * patch tokens attend to patch tokens only: global attention, or Swin shifted-window
      attention when ``window_size`` is given (then the layer owns a relative position bias
      table (n_heads, (2w-1)**2), trunc-normal std 0.02);
    * object queries attend, with one softmax, to all patch tokens and to all object queries
      (the ``"early_fusion"`` operator).

    The output projection is shared too. Positional embeddings are the caller's: add them to
    the inputs. Patch tokens never see the object queries, so ``patches_out`` does not depend
    on ``queries``.

    Args:
        d_model: channels C; ``n_heads`` must divide it.
        n_heads: attention heads.
        window_size: None for global patch attention, else the Swin window side.
        shift_size: Swin shift in [0, window_size); must be 0 without windows.
        impl: implementation name used for every operator called (``"auto"``,
            ``"reference"``, ``"sdpa"``), checked once here.
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        window_size: int | None = None,
        shift_size: int = 0,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        check_heads(d_model, n_heads)
        if window_size is None:
            if shift_size != 0:
                raise ValueError(
                    f"shift_size must be 0 when window_size is None (global patch attention), got {shift_size!r}"
                )
        else:
            check_window_args(window_size, shift_size)
        if impl != "auto":
            families = ["early_fusion", "global" if window_size is None else "shifted_window"]
            for family in families:  # unknown names fail here, not mid-forward
                registry.implementation(family, impl)
        self.d_model, self.n_heads, self.impl = d_model, n_heads, impl
        self.window_size, self.shift_size = window_size, shift_size
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        if window_size is None:
            self.register_parameter("relative_position_bias_table", None)
        else:
            self.relative_position_bias_table = relative_position_bias_table(n_heads, window_size)

    def forward(self, patches: torch.Tensor, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """patches (B, H, W, C), queries (B, No, C) → (patches_out (B, H, W, C),
        queries_out (B, No, C))."""
        check_ndim("patches", patches, 4, "(B, H, W, C)")
        check_ndim("queries", queries, 3, "(B, No, C)")
        for name, t in (("patches", patches), ("queries", queries)):
            check_channels(name, t, self.d_model)
        if queries.shape[0] != patches.shape[0]:
            raise ValueError(
                f"queries must have the batch size of patches ({patches.shape[0]}), got shape {tuple(queries.shape)}"
            )
        B, H, W, C = patches.shape
        No, heads, hd = queries.shape[1], self.n_heads, C // self.n_heads
        qkv = self.qkv(patches).view(B, H, W, 3, heads, hd)
        q_patch, k_patch, v_patch = qkv.permute(3, 0, 4, 1, 2, 5)  # (B, heads, H, W, hd)
        qkv = self.qkv(queries).view(B, No, 3, heads, hd)
        q_obj, k_obj, v_obj = qkv.permute(2, 0, 3, 1, 4)  # (B, heads, No, hd)
        k_patch, v_patch = k_patch.flatten(2, 3), v_patch.flatten(2, 3)  # (B, heads, H*W, hd)

        if self.window_size is None:
            patch_out = global_attention(q_patch.flatten(2, 3), k_patch, v_patch, impl=self.impl)
        else:
            patch_out = shifted_window_attention(
                q_patch,
                k_patch.unflatten(2, (H, W)),
                v_patch.unflatten(2, (H, W)),
                self.window_size,
                self.shift_size,
                self.relative_position_bias_table,
                impl=self.impl,
            ).flatten(2, 3)  # (B, heads, H*W, hd)
        query_out = early_fusion_attention(q_obj, k_patch, v_patch, k_obj, v_obj, impl=self.impl)  # (B, heads, No, hd)

        patches_out = self.proj(patch_out.transpose(1, 2).reshape(B, H, W, C))
        queries_out = self.proj(query_out.transpose(1, 2).reshape(B, No, C))
        return patches_out, queries_out

    def extra_repr(self) -> str:
        return (
            f"d_model={self.d_model}, n_heads={self.n_heads}, window_size={self.window_size}, "
            f"shift_size={self.shift_size}, impl={self.impl!r}"
        )


class EarlyFusionBlock(nn.Module):
    """Pre-norm block over both token kinds, weights shared between them as in ViDT::

        p, q = attn(norm1(patches), norm1(queries));  patches += p;  queries += q
        patches += mlp(norm2(patches));                queries += mlp(norm2(queries))

    Args: as :class:`EarlyFusionAttention`, plus ``mlp_ratio`` (MLP hidden width / d_model).
    """

    def __init__(
        self,
        d_model: int,
        n_heads: int,
        window_size: int | None = None,
        shift_size: int = 0,
        mlp_ratio: float = 4.0,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = EarlyFusionAttention(d_model, n_heads, window_size, shift_size, impl=impl)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = block_mlp(d_model, mlp_ratio)

    def forward(self, patches: torch.Tensor, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """patches (B, H, W, C), queries (B, No, C) → same shapes."""
        p, q = self.attn(self.norm1(patches), self.norm1(queries))
        patches, queries = patches + p, queries + q
        patches = patches + self.mlp(self.norm2(patches))
        return patches, queries + self.mlp(self.norm2(queries))
