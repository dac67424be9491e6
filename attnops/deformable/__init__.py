"""Multi-scale deformable attention (Deformable DETR's MSDA).

Functional core ``ms_deform_attn(value, spatial_shapes, level_start_index,
sampling_locations, attention_weights, impl="auto")`` with Deformable DETR's tensor
semantics, and ``MSDeformAttn``, the module that owns the projections. Implementations:

* ``"reference"``: one ``grid_sample`` per level, Deformable DETR's ``ms_deform_attn_core_pytorch``;
* ``"torch"``: ``embedding_bag`` gather-sum with a hand-written backward, the fast CPU path;
* ``"triton"``: Triton kernels behind ``torch.library`` (CUDA), registered by ``op.py``.
"""

import importlib.util

from ..registry import Implementation, Operator, register_implementation, register_operator
from .functional import ms_deform_attn
from .module import MSDeformAttn
from .reference import ms_deform_attn_reference
from .torch_cpu import TOLERANCES as _TORCH_TOLERANCES
from .torch_cpu import ms_deform_attn_torch
from .validate import (
    check_ms_deform_inputs,
    level_start_index_from_shapes,
    shapes_as_list,
    shapes_as_tensor,
)

__all__ = [
    "ms_deform_attn",
    "MSDeformAttn",
    "ms_deform_attn_reference",
    "ms_deform_attn_torch",
    "check_ms_deform_inputs",
]

register_operator(
    Operator(
        "deformable",
        "multi-scale deformable attention (Deformable DETR MSDA): bilinear samples at "
        "learned offsets, weighted per query",
        function=ms_deform_attn,
        module=MSDeformAttn,
    )
)
register_implementation(
    Implementation(
        operator="deformable",
        name="reference",
        fn=ms_deform_attn_reference,
        devices=("cpu", "cuda"),
        priority={"cpu": 0, "cuda": 0},
        description="grid_sample per level (Deformable DETR's ms_deform_attn_core_pytorch); the ground truth",
    )
)
register_implementation(
    Implementation(
        operator="deformable",
        name="torch",
        fn=ms_deform_attn_torch,
        devices=("cpu", "cuda"),
        priority={"cpu": 10, "cuda": 5},
        tolerances=_TORCH_TOLERANCES,
        description="embedding_bag gather-sum, hand-written sort-based backward; fp16/bf16 computed in fp32",
    )
)

if importlib.util.find_spec(__name__ + ".op"):
    from . import op  # noqa: F401  (Triton / torch.library implementation)
