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

Layout: :mod:`.functional` (the call and the operator record), :mod:`.inputs`
(:class:`GlobalInputs`, checked once), :mod:`.module`, one file per implementation.
"""

# functional first: it registers the operator the implementations below add themselves to
from .functional import global_attention
from .inputs import GlobalInputs
from .module import GlobalAttention
from .reference import global_attention_reference
from .sdpa import global_attention_sdpa

# attnops/__init__.py re-exports this, so ``attnops.global_attention`` is the function;
# the package itself stays importable: ``from attnops.global_attention import GlobalAttention``.
__all__ = ["GlobalAttention", "global_attention"]
