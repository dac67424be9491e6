"""Shifted-window attention (Swin v1): attention inside w×w windows of a 2-D token map.

Functional core::

    shifted_window_attention(q, k, v, window_size, shift_size=0, rel_pos_bias=None, impl="auto")

with q, k, v (B, heads, H, W, d) → (B, heads, H, W, d).

Semantics, as Swin v1 (and its detection code): the map is **first padded** at the bottom and
right to multiples of the window, **then rolled** by ``-shift_size`` on H and W; each window
attends within itself, a query seeing only keys of its own Swin region (tokens wrapped round by
the roll are kept apart) plus the relative position bias ``rel_pos_bias[h, index]`` (Swin's
``relative_position_index``); then the roll is undone and the padding cropped. Unlike Swin,
**padded keys are never attended**, so outputs at real positions do not depend on the padding.

Equivalently (what the tests check against, position by position): a query at (i, j) attends
exactly to the real keys (i', j') with ``(i'-s)//w == (i-s)//w`` and ``(j'-s)//w == (j-s)//w``
(floor division, s = shift_size), with bias for the offset (i-i', j-j').

A window as large as the map (or larger) is taken literally — the map is padded up to one
window and, with a shift, split into regions as above — rather than shrunk to ``min(H, W)``
with the shift dropped as Swin does: the bias table belongs to the given window size. Callers
who want Swin's behaviour shrink ``window_size`` and zero ``shift_size`` themselves.

``rel_pos_bias`` may have any floating dtype; it is cast to q's dtype (a float32 parameter
under autocast). Implementations: ``reference`` (explicit softmax) and ``sdpa`` (default).
"""

from __future__ import annotations

import torch

from ..checks import check_floating, check_ndim, check_positive_int, check_same_device, check_shape
from ..tolerances import REFERENCE_TOLERANCES, SDPA_TOLERANCES
from ..registry import Implementation, Operator, register_implementation, register_operator, select
from .reference import shifted_window_attention_reference
from .sdpa import shifted_window_attention_sdpa

__all__ = [
    "PatchMerging",
    "ShiftedWindowAttention",
    "SwinBlock",
    "SwinStages",
    "shifted_window_attention",
]

OPERATOR = "shifted_window"


def check_window_args(window_size: object, shift_size: object) -> None:
    """``window_size`` a positive int, ``shift_size`` an int in [0, window_size)."""
    check_positive_int("window_size", window_size)
    if isinstance(shift_size, bool) or not isinstance(shift_size, int):
        raise ValueError(f"shift_size must be an int in [0, window_size), got {shift_size!r}")
    if not 0 <= shift_size < window_size:
        raise ValueError(
            f"shift_size must be in [0, window_size={window_size}), got {shift_size} "
            "(Swin uses 0 and window_size // 2)"
        )


def _check_inputs(q, k, v, window_size, shift_size, rel_pos_bias) -> None:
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
            "rel_pos_bias", rel_pos_bias, (heads, side * side),
            f"(heads, (2*window_size-1)**2) for heads={heads}, window_size={window_size}",
        )


def shifted_window_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    window_size: int,
    shift_size: int = 0,
    rel_pos_bias: torch.Tensor | None = None,
    impl: str = "auto",
) -> torch.Tensor:
    """Swin (shifted) window attention; see the module doc for the exact semantics.

    Args:
        q, k, v: (B, heads, H, W, d) of one floating dtype and device; any H, W >= 1.
        window_size: w >= 1, side of the square windows.
        shift_size: s in [0, w), the cyclic shift (Swin alternates 0 and w // 2).
        rel_pos_bias: (heads, (2w-1)**2) relative position bias table, or None.
        impl: ``"auto"``, ``"reference"`` or ``"sdpa"``.

    Returns:
        (B, heads, H, W, d).

    Raises:
        ValueError: malformed inputs (naming the argument), or a named implementation that
            cannot run them.
    """
    _check_inputs(q, k, v, window_size, shift_size, rel_pos_bias)
    if rel_pos_bias is not None:
        rel_pos_bias = rel_pos_bias.to(q.dtype)
    inputs = {
        "q": q, "k": k, "v": v,
        "window_size": window_size, "shift_size": shift_size, "rel_pos_bias": rel_pos_bias,
    }
    return select(OPERATOR, impl, inputs).fn(**inputs)


# The modules call the functional core, so they are imported after it is defined.
from .module import ShiftedWindowAttention, SwinBlock  # noqa: E402
from .stages import PatchMerging, SwinStages  # noqa: E402


register_operator(
    Operator(
        name=OPERATOR,
        description="Swin (shifted) window attention with relative position bias",
        function=shifted_window_attention,
        module=ShiftedWindowAttention,
    )
)
register_implementation(
    Implementation(
        operator=OPERATOR,
        name="reference",
        fn=shifted_window_attention_reference,
        priority={"cpu": 0, "cuda": 0},
        description="pad, roll, window partition, explicit masked softmax; readable ground truth",
        tolerances=REFERENCE_TOLERANCES,
    )
)
register_implementation(
    Implementation(
        operator=OPERATOR,
        name="sdpa",
        fn=shifted_window_attention_sdpa,
        priority={"cpu": 10, "cuda": 10},
        description="reference windowing + one F.scaled_dot_product_attention with an additive mask",
        tolerances=SDPA_TOLERANCES,
    )
)
