"""Early fusion (ViDT's reconfigured attention module, RAM): object queries join the encoder.

Functional core (the object-query side)::

    early_fusion_attention(q_obj, k_patch, v_patch, k_obj, v_obj,
                           patch_padding_mask=None, impl="auto") -> (B, heads, No, d)

Each object query attends, with **one softmax**, to the keys ``concat(k_patch, k_obj)``: the
patch tokens and every object query (itself included), i.e. global attention of ``q_obj``
over the concatenated keys and values. ``patch_padding_mask`` (B, Np) bool, True = ignore that
patch; object keys are never masked, so no softmax row is empty.

The patch tokens keep their own self-attention (global or shifted-window); the module
:class:`EarlyFusionAttention` computes both sides with one shared qkv projection, and
:class:`EarlyFusionBlock` adds the norms, MLP and residuals.

Layout: :mod:`.functional` (the call and the operator record), :mod:`.inputs`
(:class:`EarlyFusionInputs`, checked once), :mod:`.module`, one file per implementation.
"""

# functional first: it registers the operator the implementations below add themselves to
from .functional import early_fusion_attention
from .inputs import EarlyFusionInputs
from .module import EarlyFusionAttention, EarlyFusionBlock
from .reference import early_fusion_attention_reference
from .sdpa import early_fusion_attention_sdpa

__all__ = ["EarlyFusionAttention", "EarlyFusionBlock", "early_fusion_attention"]
