"""The paper's four models as named presets: the one place presets are defined.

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

from .config import PoseHeadConfig

__all__ = ["FAMILY_PRESET", "PRESETS", "PRESET_ORDER", "get_config", "list_presets"]

#: preset name → the config fields it sets on top of :class:`PoseHeadConfig`'s defaults.
PRESETS: dict[str, dict[str, Any]] = {
    "baseline": dict(encoder="global", decoder_cross_attention="global", strides=(16,)),
    "model_a": dict(encoder="shifted_window", decoder_cross_attention="global", strides=(4,), window_size=7),
    "model_b": dict(encoder="deformable", decoder_cross_attention="deformable", strides=(8, 16, 32, 64), n_points=4),
    "model_c": dict(encoder="early_fusion", decoder_cross_attention="global", strides=(16,), window_size=None, decoder_layers=2),
}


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
