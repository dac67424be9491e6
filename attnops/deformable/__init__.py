"""Multi-scale deformable attention (Deformable DETR's MSDA).

Functional core ``ms_deform_attn(value, spatial_shapes, level_start_index,
sampling_locations, attention_weights, impl="auto")`` with Deformable DETR's tensor
semantics (:mod:`.functional`, inputs checked once into :class:`MSDeformInputs`), and
``MSDeformAttn``, the module that owns the projections (:mod:`.module`). Implementations,
one file each:

* ``"reference"`` (:mod:`.reference`): one ``grid_sample`` per level, Deformable DETR's
  ``ms_deform_attn_core_pytorch``;
* ``"torch"`` (:mod:`.torch`): ``embedding_bag`` gather-sum with a hand-written backward, the
  fast CPU path: the CPU kernels of the ``torch.library`` ops of :mod:`.op`;
* ``"triton"`` (:mod:`.triton`): Triton kernels (:mod:`.triton_kernels`), the CUDA kernels of
  the same ops (CPU tensors under the Triton interpreter).
"""

# functional first: it registers the operator the implementations below add themselves to
from .functional import ms_deform_attn
from .inputs import (
    MSDeformInputs,
    check_ms_deform_inputs,
    level_start_index_from_shapes,
    shapes_as_list,
    shapes_as_tensor,
)
from .module import MSDeformAttn
from .op import CPU_KERNELS  # registers attnops::ms_deform_attn and its backward
from .reference import ms_deform_attn_reference
from .torch import ms_deform_attn_torch
from .triton import ms_deform_attn_triton

__all__ = [
    "ms_deform_attn",
    "MSDeformAttn",
    "ms_deform_attn_reference",
    "ms_deform_attn_torch",
    "check_ms_deform_inputs",
]
