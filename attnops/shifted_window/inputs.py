"""The shifted-window family's inputs: :class:`ShiftedWindowInputs` and its checks."""

from __future__ import annotations

import torch

from ..checks import (
    Inputs,
    check_floating,
    check_ndim,
    check_positive_int,
    check_same_device,
    check_shape,
    inputs_dataclass,
)

__all__ = ["ShiftedWindowInputs", "check_window_args"]


def check_window_args(window_size: object, shift_size: object) -> None:
    """``window_size`` a positive int, ``shift_size`` an int in [0, window_size)."""
    window_size = check_positive_int("window_size", window_size)
    if isinstance(shift_size, bool) or not isinstance(shift_size, int):
        raise ValueError(f"shift_size must be an int in [0, window_size), got {shift_size!r}")
    if not 0 <= shift_size < window_size:
        raise ValueError(
            f"shift_size must be in [0, window_size={window_size}), got {shift_size} (Swin uses 0 and window_size // 2)"
        )


@inputs_dataclass
class ShiftedWindowInputs(Inputs):
    """Validated inputs of one shifted-window call: q, k, v (B, heads, H, W, d) of one dtype
    and device, the window and shift sizes, and rel_pos_bias (heads, (2w-1)**2) cast to q's
    dtype, or None."""

    q: torch.Tensor
    k: torch.Tensor
    v: torch.Tensor
    window_size: int
    shift_size: int = 0
    rel_pos_bias: torch.Tensor | None = None

    @classmethod
    def validate(cls, q, k, v, window_size, shift_size=0, rel_pos_bias=None) -> ShiftedWindowInputs:
        """Raise ``ValueError`` naming the argument if the inputs don't fit together."""
        layout = "(B, heads, H, W, d)"
        for name, t in (("q", q), ("k", k), ("v", v)):
            check_ndim(name, t, 5, layout)
            check_floating(name, t)
        check_shape("k", k, tuple(q.shape), f"{layout}, the shape of q")
        check_shape("v", v, tuple(q.shape), f"{layout}, the shape of q")
        for name, t in (("k", k), ("v", v)):
            if t.dtype != q.dtype:
                raise ValueError(f"{name} must have the dtype of q ({q.dtype}), got {t.dtype}")
        check_same_device(q=q, k=k, v=v, rel_pos_bias=rel_pos_bias)
        check_window_args(window_size, shift_size)
        if rel_pos_bias is not None:
            heads, side = q.shape[1], 2 * window_size - 1
            check_ndim("rel_pos_bias", rel_pos_bias, 2, "(heads, (2*window_size-1)**2)")
            check_floating("rel_pos_bias", rel_pos_bias)
            check_shape(
                "rel_pos_bias",
                rel_pos_bias,
                (heads, side * side),
                f"(heads, (2*window_size-1)**2) for heads={heads}, window_size={window_size}",
            )
            rel_pos_bias = rel_pos_bias.to(q.dtype)
        return cls(q, k, v, window_size, shift_size, rel_pos_bias)
