"""The global-attention family's inputs: :class:`GlobalInputs` and its checks."""

from __future__ import annotations

import torch

from ..checks import Inputs, check_floating, check_ndim, check_same_device, check_shape, inputs_dataclass

__all__ = ["GlobalInputs"]


@inputs_dataclass
class GlobalInputs(Inputs):
    """Validated inputs of one global-attention call: q (B, heads, Nq, d), k and v
    (B, heads, Nk, d) of q's dtype and device, key_padding_mask (B, Nk) bool or None."""

    q: torch.Tensor
    k: torch.Tensor
    v: torch.Tensor
    key_padding_mask: torch.Tensor | None = None

    @classmethod
    def validate(cls, q, k, v, key_padding_mask=None) -> GlobalInputs:
        """Raise ``ValueError`` naming the argument if the tensors don't fit together."""
        check_ndim("q", q, 4, "(B, heads, Nq, d)")
        check_ndim("k", k, 4, "(B, heads, Nk, d)")
        check_ndim("v", v, 4, "(B, heads, Nk, d)")
        for name, t in (("q", q), ("k", k), ("v", v)):
            check_floating(name, t)
        B, heads, _, d = q.shape
        check_shape("k", k, (B, heads, None, d), "(B, heads, Nk, d) with B, heads, d of q")
        if k.shape[2] == 0:
            raise ValueError(f"k must hold at least one key (Nk >= 1), got shape {tuple(k.shape)}")
        check_shape("v", v, tuple(k.shape), "(B, heads, Nk, d), the shape of k")
        for name, t in (("k", k), ("v", v)):
            if t.dtype != q.dtype:
                raise ValueError(f"{name} must have the dtype of q ({q.dtype}), got {t.dtype}")
        check_same_device(q=q, k=k, v=v, key_padding_mask=key_padding_mask)
        if key_padding_mask is not None:
            check_ndim("key_padding_mask", key_padding_mask, 2, "(B, Nk)")
            if key_padding_mask.dtype != torch.bool:
                raise ValueError(
                    f"key_padding_mask must be a bool tensor (True = ignore the key), got {key_padding_mask.dtype}"
                )
            check_shape("key_padding_mask", key_padding_mask, (B, k.shape[2]), "(B, Nk)")
        return cls(q, k, v, key_padding_mask)
