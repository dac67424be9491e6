"""The early-fusion family's inputs: :class:`EarlyFusionInputs` and its checks."""

from __future__ import annotations

import torch

from ..checks import Inputs, check_floating, check_ndim, check_same_device, check_shape, inputs_dataclass

__all__ = ["EarlyFusionInputs"]


@inputs_dataclass
class EarlyFusionInputs(Inputs):
    """Validated inputs of one early-fusion call: q_obj, k_obj, v_obj (B, heads, No, d),
    k_patch, v_patch (B, heads, Np, d), one dtype and device; patch_padding_mask (B, Np)
    bool or None."""

    q_obj: torch.Tensor
    k_patch: torch.Tensor
    v_patch: torch.Tensor
    k_obj: torch.Tensor
    v_obj: torch.Tensor
    patch_padding_mask: torch.Tensor | None = None

    @classmethod
    def validate(cls, q_obj, k_patch, v_patch, k_obj, v_obj, patch_padding_mask=None) -> EarlyFusionInputs:
        """Raise ``ValueError`` naming the argument if the tensors don't fit together."""
        tensors = {"q_obj": q_obj, "k_patch": k_patch, "v_patch": v_patch, "k_obj": k_obj, "v_obj": v_obj}
        layouts = {
            "q_obj": "(B, heads, No, d)",
            "k_obj": "(B, heads, No, d)",
            "v_obj": "(B, heads, No, d)",
            "k_patch": "(B, heads, Np, d)",
            "v_patch": "(B, heads, Np, d)",
        }
        for name, t in tensors.items():
            check_ndim(name, t, 4, layouts[name])
            check_floating(name, t)
        B, heads, No, d = q_obj.shape
        check_shape("k_patch", k_patch, (B, heads, None, d), "(B, heads, Np, d) with B, heads, d of q_obj")
        check_shape("v_patch", v_patch, tuple(k_patch.shape), "(B, heads, Np, d), the shape of k_patch")
        check_shape("k_obj", k_obj, tuple(q_obj.shape), "(B, heads, No, d), the shape of q_obj")
        check_shape("v_obj", v_obj, tuple(q_obj.shape), "(B, heads, No, d), the shape of q_obj")
        for name, t in tensors.items():
            if t.dtype != q_obj.dtype:
                raise ValueError(f"{name} must have the dtype of q_obj ({q_obj.dtype}), got {t.dtype}")
        check_same_device(**tensors, patch_padding_mask=patch_padding_mask)
        if patch_padding_mask is not None:
            check_ndim("patch_padding_mask", patch_padding_mask, 2, "(B, Np)")
            if patch_padding_mask.dtype != torch.bool:
                raise ValueError(
                    "patch_padding_mask must be a bool tensor (True = ignore the patch), "
                    f"got {patch_padding_mask.dtype}"
                )
            check_shape("patch_padding_mask", patch_padding_mask, (B, k_patch.shape[2]), "(B, Np)")
        return cls(q_obj, k_patch, v_patch, k_obj, v_obj, patch_padding_mask)
