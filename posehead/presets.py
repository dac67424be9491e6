"""The paper's four models as named presets, and ``build_model(preset, **overrides)``.

=============  ==========================================  ===========================
preset         encoder                                     decoder cross-attention
=============  ==========================================  ===========================
``baseline``   global attention, one stride-16 token map   global (YOLOPose-like)
``model_a``    Swin shifted-window stages, strides 4–32    global, over strides 8/16/32
``model_b``    multi-resolution deformable, strides 8–64   deformable (4 points; 16 an option)
``model_c``    early fusion: queries join every block      global, 2 light layers
=============  ==========================================  ===========================
"""

from __future__ import annotations

import dataclasses
from typing import Any

from .model import PoseHeadConfig, PoseHeadModel, build_from_config

__all__ = ["PRESETS", "build_model", "get_config", "list_presets"]

#: preset name → the config fields it sets on top of :class:`PoseHeadConfig`'s defaults.
PRESETS: dict[str, dict[str, Any]] = {
    "baseline": dict(encoder="global", decoder_cross_attention="global", strides=(16,)),
    "model_a": dict(encoder="shifted_window", decoder_cross_attention="global", strides=(4,), window_size=7),
    "model_b": dict(encoder="deformable", decoder_cross_attention="deformable", strides=(8, 16, 32, 64), n_points=4),
    "model_c": dict(encoder="early_fusion", decoder_cross_attention="global", strides=(16,), window_size=None, decoder_layers=2),
}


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


def build_model(preset: str = "baseline", **overrides: Any) -> PoseHeadModel:
    """Build a preset model, e.g. ``build_model("model_b", num_classes=21, aggregation=3)``.

    Overrides are :class:`PoseHeadConfig` fields: ``num_classes``, ``num_objects``,
    ``aggregation``, ``refine``, ``d_model``, ``n_heads``, ``ffn_dim``, ``encoder_layers``,
    ``decoder_layers``, ``image_size``, ``n_points``, ``strides``, ``stem_channels``,
    ``window_size``, ``dropout``, ``impl``, ... The config is ``model.config``.
    """
    return build_from_config(get_config(preset, **overrides))
