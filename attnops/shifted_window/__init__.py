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
under autocast). Implementations: ``reference`` (explicit softmax), ``sdpa`` (the default on
CPU) and ``triton`` (fused Triton kernels behind ``torch.library`` ops, :mod:`.triton`; the
default on CUDA; CPU tensors only under the Triton interpreter).

Layout: :mod:`.functional` (the call and the operator record), :mod:`.inputs`
(:class:`ShiftedWindowInputs`, checked once), :mod:`.module` and :mod:`.stages`, one file
per implementation.
"""

# functional first: it registers the operator the implementations below add themselves to
from .functional import shifted_window_attention
from .inputs import ShiftedWindowInputs, check_window_args
from .module import ShiftedWindowAttention, SwinBlock
from .reference import shifted_window_attention_reference
from .sdpa import shifted_window_attention_sdpa
from .stages import PatchMerging, SwinStages
from .triton import shifted_window_attention_triton

__all__ = [
    "PatchMerging",
    "ShiftedWindowAttention",
    "SwinBlock",
    "SwinStages",
    "shifted_window_attention",
]
