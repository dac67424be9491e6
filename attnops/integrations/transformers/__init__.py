"""Hugging Face transformers models with attnops' deformable attention, in one line::

    from attnops.integrations.transformers import use_attnops
    route = use_attnops(model)   # model's deformable attention now runs attnops.ms_deform_attn
    route.remove()               # transformers' own code again (or: with use_attnops(model): ...)

``use_attnops()`` without a model routes every family globally, for models built before and
after; ``restore_transformers()`` undoes every route. ``impl="torch"`` (or any name from
``attnops.list_implementations("deformable")``) fixes the implementation; ``"auto"`` picks the
fastest per call. Tested per family (``tests/test_integration_transformers.py``): outputs and
gradients match transformers' in float64 within the implementation's declared tolerances, and
in float32 are as close to float64 as transformers' own. The core returns the dtype
transformers' does (under bf16 autocast: float32, see :mod:`.cores`).

Families (:data:`FAMILIES`, :mod:`.families` says how each calls its core): Deformable DETR,
RT-DETR, Grounding DINO, MM Grounding DINO, OmDet-Turbo, LW-DETR, RF-DETR, PP-DocLayoutV2/V3/V4
(the ``MultiScaleDeformableAttention`` layer), Mask2Former, OneFormer (a module function), RT-DETR
v2, D-FINE, DEIMv2 (RT-DETR v2's function; ``method="discrete"`` stays transformers'). A model
with none of these raises ``ValueError``. For the ``kernels`` library, :func:`kernels_mapping`
serves the same layer as a layer mapping.

Needs the ``transformers`` extra (``pip install 'attnops-posehead[transformers]'``); ``import
attnops`` never imports it. Route before ``torch.compile``: a compiled graph keeps what it traced
(all three conventions trace, the ``"torch"`` implementation as one graph break).
"""

try:
    import transformers as _transformers  # noqa: F401  (fail here, with the fix, rather than mid-route)
except ImportError as exc:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "attnops.integrations.transformers needs the transformers package: "
        "pip install 'attnops-posehead[transformers]' (or pip install 'transformers>=4.40')"
    ) from exc

from .cores import layer_class, ms_deform_attn_as_transformers
from .families import FAMILIES, Family, deformable_modules
from .kernels_hub import AttnopsLayerRepository, kernels_mapping
from .routing import AttnopsRoute, restore_transformers, use_attnops

__all__ = [
    "FAMILIES",
    "AttnopsLayerRepository",
    "AttnopsRoute",
    "Family",
    "deformable_modules",
    "kernels_mapping",
    "layer_class",
    "ms_deform_attn_as_transformers",
    "restore_transformers",
    "use_attnops",
]
