"""The paper's four models as named presets: the one place presets are defined.

=============  ==========================================  ===========================
preset         encoder                                     decoder cross-attention
=============  ==========================================  ===========================
``baseline``   global attention, one stride-16 token map   global (YOLOPose-like)
``model_a``    Swin shifted-window stages, strides 4–32    global, over strides 8/16/32
``model_b``    multi-resolution deformable, strides 8–64   deformable (4 points; 16 an option)
``model_c``    early fusion: queries join every block      global, 2 light layers
=============  ==========================================  ===========================

As in the paper, the proposed models (A, B, C) aggregate ``m = 3`` object queries per object
(its best factor) and refine their predictions layer by layer; the baseline is YOLOPose without
either. :data:`BENCHMARK` is the one size (width, depth, image size) every preset is compared at
on the embedded synthetic benchmark, and the size the reference weights were trained at
(``build_model(preset, pretrained=True)``); the config defaults are the paper's size (d = 256,
6 + 6 layers, 480x640).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from .config import PoseHeadConfig

__all__ = ["BENCHMARK", "FAMILY_PRESET", "PRESETS", "PRESET_ORDER", "get_config", "list_presets"]

#: The paper's two factors of the proposed models: query aggregation m = 3 and refinement.
_PROPOSED = dict(aggregation=3, refine=True)

#: preset name → the config fields it sets on top of :class:`PoseHeadConfig`'s defaults.
PRESETS: dict[str, dict[str, Any]] = {
    "baseline": dict(encoder="global", decoder_cross_attention="global", strides=(16,)),
    "model_a": dict(
        encoder="shifted_window", decoder_cross_attention="global", strides=(4,), window_size=7, **_PROPOSED
    ),
    "model_b": dict(
        encoder="deformable", decoder_cross_attention="deformable", strides=(8, 16, 32, 64), n_points=4, **_PROPOSED
    ),
    "model_c": dict(
        encoder="early_fusion",
        decoder_cross_attention="global",
        strides=(16,),
        window_size=None,
        decoder_layers=2,
        **_PROPOSED,
    ),
}

#: The benchmark configuration shared by every preset on the embedded synthetic benchmark (8
#: object classes, 96x128 images): small enough to train on one GPU in minutes and to run on a
#: 2-core CPU, the same for all four so the comparison is fair. Its heads also read the input
#: pixels on a 16x16 grid in each predicted box (``box_readout``, ``box_readout_source="image"``;
#: not in the paper): at this size the rotation is not learnt from the attention features alone
#: (CHANGELOG, issue 14), and every preset carries the same readout.
BENCHMARK: dict[str, Any] = dict(
    num_classes=8,
    num_objects=10,
    d_model=64,
    n_heads=4,
    ffn_dim=128,
    encoder_layers=2,
    decoder_layers=2,
    stem_channels=16,
    dropout=0.0,
    image_size=(96, 128),
    box_readout=16,
    box_readout_source="image",
)


#: The presets in the paper's order (baseline, Model-A, -B, -C).
PRESET_ORDER: tuple[str, ...] = tuple(PRESETS)

#: Which preset a model built around an operator family starts from: the preset whose encoder
#: is that family.
FAMILY_PRESET: dict[str, str] = {fields["encoder"]: name for name, fields in PRESETS.items()}


def list_presets() -> list[str]:
    """Names accepted by :func:`build_model`."""
    return sorted(PRESETS)


def get_config(preset: str = "baseline", **overrides: Any) -> PoseHeadConfig:
    """The :class:`PoseHeadConfig` of ``preset`` with ``overrides`` (any config field) applied.

    Raises:
        ValueError: unknown preset (lists the presets), unknown override (lists the valid
            fields), or an invalid value.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; presets: {', '.join(list_presets())}")
    valid = [f.name for f in dataclasses.fields(PoseHeadConfig)]
    unknown = sorted(k for k in overrides if k not in valid)
    if unknown:
        raise ValueError(f"unknown override(s) {unknown}; valid overrides: {', '.join(valid)}")
    return PoseHeadConfig(**{**PRESETS[preset], **overrides})
