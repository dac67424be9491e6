"""Global (dense) multi-head attention: every query attends to every key.

Functional core::

    global_attention(q, k, v, key_padding_mask=None, impl="auto") -> (B, heads, Nq, d)

with q (B, heads, Nq, d), k and v (B, heads, Nk, d) of one floating dtype and device, and
``key_padding_mask`` (B, Nk) bool, True = the key is padding and is ignored (the convention of
``nn.MultiheadAttention`` and DETR).

**All keys masked.** If every key of an image is padding, softmax over no keys is 0/0. Rather
than return NaN silently, both implementations return **zeros** for that image, with zero
(finite) gradients: such an image carries no information, and a zero attention output lets a
residual block pass its input through unchanged.

Implementations: ``reference`` (explicit softmax, readable) and ``sdpa``
(``F.scaled_dot_product_attention``, the default under ``impl="auto"``). The module
:class:`GlobalAttention` owns the q/k/v/output projections.
"""

from __future__ import annotations

import torch

from ..checks import check_floating, check_ndim, check_same_device, check_shape
from ..tolerances import REFERENCE_TOLERANCES, SDPA_TOLERANCES
from ..registry import Implementation, Operator, register_implementation, register_operator, select
from .reference import global_attention_reference
from .sdpa import global_attention_sdpa

# attnops/__init__.py re-exports this, so ``attnops.global_attention`` is the function;
# the package itself stays importable: ``from attnops.global_attention import GlobalAttention``.
__all__ = ["GlobalAttention", "global_attention"]

OPERATOR = "global"


def _check_inputs(q, k, v, key_padding_mask) -> None:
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
                f"key_padding_mask must be a bool tensor (True = ignore the key), "
                f"got {key_padding_mask.dtype}"
            )
        check_shape("key_padding_mask", key_padding_mask, (B, k.shape[2]), "(B, Nk)")


def global_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    key_padding_mask: torch.Tensor | None = None,
    impl: str = "auto",
) -> torch.Tensor:
    """Multi-head attention ``softmax(q kᵀ / √d) v`` over all keys.

    Args:
        q: (B, heads, Nq, d) queries.
        k: (B, heads, Nk, d) keys, same dtype and device as q.
        v: (B, heads, Nk, d) values.
        key_padding_mask: (B, Nk) bool, True = ignore that key; or None.
        impl: ``"auto"`` (fastest that supports the inputs), ``"reference"`` or ``"sdpa"``.

    Returns:
        (B, heads, Nq, d). An image whose keys are all masked gets zeros (see the module doc).

    Raises:
        ValueError: malformed inputs (the message names the argument), or a named
            implementation that cannot run them.
    """
    _check_inputs(q, k, v, key_padding_mask)
    inputs = {"q": q, "k": k, "v": v, "key_padding_mask": key_padding_mask}
    return select(OPERATOR, impl, inputs).fn(**inputs)


# The module calls the functional core, so it is imported after it is defined.
from .module import GlobalAttention  # noqa: E402


register_operator(
    Operator(
        name=OPERATOR,
        description="dense multi-head attention softmax(QKᵀ/√d)V with key padding mask",
        function=global_attention,
        module=GlobalAttention,
    )
)
register_implementation(
    Implementation(
        operator=OPERATOR,
        name="reference",
        fn=global_attention_reference,
        priority={"cpu": 0, "cuda": 0},
        description="explicit softmax in the input dtype; readable ground truth",
        tolerances=REFERENCE_TOLERANCES,
    )
)
register_implementation(
    Implementation(
        operator=OPERATOR,
        name="sdpa",
        fn=global_attention_sdpa,
        priority={"cpu": 10, "cuda": 10},
        description="F.scaled_dot_product_attention (flash / memory-efficient / CPU kernels)",
        tolerances=SDPA_TOLERANCES,
    )
)
