"""The transformers model families with a multi-scale deformable attention core, and where it is.

Read from transformers 5.27 (``transformers/models/*/modeling_*.py``); a family whose modeling
module an installed version lacks is skipped. Three ways of calling the core:

* ``"layer"``: a stateless ``MultiScaleDeformableAttention`` module, one copy per family, each
  decorated ``@use_kernel_forward_from_hub("MultiScaleDeformableAttention")`` (transformers'
  hook for the kernel hub), called by the family's attention module as
  ``self.attn(value, spatial_shapes, spatial_shapes_list, level_start_index,
  sampling_locations, attention_weights, im2col_step)``. Any class with that
  ``kernel_layer_name`` counts, so a family added after this table is routed per model too.
* ``"v1"``: a function ``multi_scale_deformable_attention(value, spatial_shapes_list,
  sampling_locations, attention_weights)`` that the attention module calls by its module-level
  name (the Mask2Former pixel decoder and its OneFormer copy).
* ``"v2"``: RT-DETR v2's ``multi_scale_deformable_attention_v2(value, spatial_shapes_list,
  sampling_locations, attention_weights, num_points_list, method)``, where the points of all
  levels share one axis (``(B, Q, M, sum(num_points_list), 2)``), levels may have different
  point counts and ``method="discrete"`` rounds to the nearest pixel instead of interpolating.
  RT-DETR v2 calls it by its module-level name; D-FINE and DEIMv2 keep it on each attention
  module (``self.ms_deformable_attn_core``, bound when the module is built).

Checked and left out, having no deformable core: DETR, Conditional DETR, DAB-DETR (dense
attention), DETA (removed from transformers 5). Other ``grid_sample`` users (EoMT, VideoMT,
SuperPoint, EfficientLoFTR, the Mask2Former/OneFormer point-sampled losses) sample points, not
deformable attention. MRA and YOSO only copy a log message that mentions it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Literal

from torch import nn

__all__ = ["FAMILIES", "Family", "LAYER_NAME", "deformable_modules"]

#: The kernel-hub layer name transformers gives its deformable attention core.
LAYER_NAME = "MultiScaleDeformableAttention"

Convention = Literal["layer", "v1", "v2"]


@dataclasses.dataclass(frozen=True)
class Family:
    """One model family and where its deformable attention core is.

    Attributes:
        name: the transformers model folder (``"deformable_detr"``); the modeling module is
            ``transformers.models.<name>.modeling_<name>``.
        title: the name people use (``"Deformable DETR"``).
        convention: how the core is called (see the module docstring).
        owner: the class whose instances a per-model route patches: the core layer itself
            (``"layer"``) or the attention module that calls the core function.
        function: the core function's module-level name (``"v1"``, ``"v2"``).
        attribute: the attribute of each ``owner`` instance holding the function, where the
            owner calls it through ``self`` instead of by its module-level name.
    """

    name: str
    title: str
    convention: Convention
    owner: str = LAYER_NAME
    function: str | None = None
    attribute: str | None = None

    @property
    def module(self) -> str:
        return f"transformers.models.{self.name}.modeling_{self.name}"


_V1 = "multi_scale_deformable_attention"
_V2 = "multi_scale_deformable_attention_v2"

#: Every family routed by :func:`~attnops.integrations.transformers.use_attnops`.
FAMILIES: tuple[Family, ...] = (
    Family("deformable_detr", "Deformable DETR", "layer"),
    Family("rt_detr", "RT-DETR", "layer"),
    Family("grounding_dino", "Grounding DINO", "layer"),
    Family("mm_grounding_dino", "MM Grounding DINO", "layer"),
    Family("omdet_turbo", "OmDet-Turbo", "layer"),
    Family("lw_detr", "LW-DETR", "layer"),
    Family("rf_detr", "RF-DETR", "layer"),
    Family("pp_doclayout_v2", "PP-DocLayoutV2", "layer"),
    Family("pp_doclayout_v3", "PP-DocLayoutV3", "layer"),
    Family("pp_doclayout_v4", "PP-DocLayoutV4", "layer"),
    Family("mask2former", "Mask2Former", "v1", "Mask2FormerPixelDecoderEncoderMultiscaleDeformableAttention", _V1),
    Family("oneformer", "OneFormer", "v1", "OneFormerPixelDecoderEncoderMultiscaleDeformableAttention", _V1),
    Family("rt_detr_v2", "RT-DETR v2", "v2", "RTDetrV2MultiscaleDeformableAttention", _V2),
    Family("d_fine", "D-FINE", "v2", "DFineMultiscaleDeformableAttention", _V2, "ms_deformable_attn_core"),
    Family("deimv2", "DEIMv2", "v2", "Deimv2MultiscaleDeformableAttention", _V2, "ms_deformable_attn_core"),
)

_BY_OWNER = {(family.module, family.owner): family for family in FAMILIES}


def _family_of(cls: type) -> Family | None:
    """The family whose core (or core-calling module) ``cls`` is, or a subclass of; else None."""
    for base in cls.__mro__:
        family = _BY_OWNER.get((base.__module__, base.__qualname__))
        if family is not None:
            return family
        if getattr(base, "kernel_layer_name", None) == LAYER_NAME and "kernel_layer_name" in vars(base):
            # a hub-kernel layer of a family this table does not list (a newer transformers)
            folder = base.__module__.rsplit(".", 1)[0].rsplit(".", 1)[-1]
            return Family(folder, folder, "layer", base.__qualname__)
    return None


def deformable_modules(model: nn.Module) -> Iterator[tuple[str, nn.Module, Family]]:
    """``(name, module, family)`` of every module of ``model`` that a route patches.

    These are the core layers (``"layer"`` families) and the attention modules that call the
    core function (``"v1"``, ``"v2"``), in ``model.named_modules()`` order. Imports nothing.
    """
    for name, module in model.named_modules():
        family = _family_of(type(module))
        if family is not None:
            yield name, module, family
