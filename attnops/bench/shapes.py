"""The named shapes of ``attnops bench`` (:data:`SHAPES`): the paper's YCB-V setting (640×480
images, d_model 256 = 8 heads × 32) and a COCO encoder, per operator family.

:data:`YCBV_LEVELS` is the one copy of the YCB-V feature-map table (``benchmarks/`` reads it
from here).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["SHAPES", "YCBV_LEVELS", "ShapeSpec", "describe_shapes", "shape_names"]


@dataclasses.dataclass(frozen=True)
class ShapeSpec:
    """One named benchmark shape of one family.

    Attributes:
        family: operator family.
        name: shape name (``"small"``, ``"ycbv"``, ...).
        params: family-specific sizes (see :func:`make_case`).
        batch: ``{device type: batch size}``; ``"default"`` for other devices.
        description: one line saying where the shape comes from.
    """

    family: str
    name: str
    params: Mapping[str, Any]
    batch: Mapping[str, int]
    description: str = ""

    def batch_for(self, device: str) -> int:
        return int(self.batch.get(device, self.batch.get("default", 1)))


YCBV_LEVELS = ((60, 80), (30, 40), (15, 20), (8, 10))  # 640x480 at strides 8, 16, 32, 64
_COCO_LEVELS = ((100, 167), (50, 84), (25, 42), (13, 21))  # ~800x1333 at strides 8..64
_CPU1_GPU8 = {"cpu": 1, "cuda": 8, "default": 1}

SHAPES: dict[str, dict[str, ShapeSpec]] = {
    "global": {
        "small": ShapeSpec(
            "global", "small", dict(heads=4, Nq=100, Nk=100, d=16), {"default": 2}, "100 tokens, 4 heads x 16"
        ),
        "ycbv": ShapeSpec(
            "global",
            "ycbv",
            dict(heads=8, Nq=1200, Nk=1200, d=32),
            _CPU1_GPU8,
            "encoder self-attention over 640x480 at stride 16 (40x30 tokens), 8 heads x 32",
        ),
        "dec": ShapeSpec(
            "global",
            "dec",
            dict(heads=8, Nq=60, Nk=1200, d=32),
            {"default": 8},
            "decoder cross-attention: 60 queries over the stride-16 YCB-V memory",
        ),
    },
    "shifted_window": {
        "small": ShapeSpec(
            "shifted_window",
            "small",
            dict(heads=4, H=14, W=14, d=16, window=7, shift=3),
            {"default": 2},
            "14x14 map, window 7, shift 3, 4 heads x 16",
        ),
        "ycbv": ShapeSpec(
            "shifted_window",
            "ycbv",
            dict(heads=8, H=60, W=80, d=32, window=7, shift=3),
            _CPU1_GPU8,
            "640x480 at stride 8 (80x60 tokens), window 7, shift 3, 8 heads x 32",
        ),
    },
    "early_fusion": {
        "small": ShapeSpec(
            "early_fusion",
            "small",
            dict(heads=4, Np=100, No=10, d=16),
            {"default": 2},
            "10 object queries over 100 patches + themselves, 4 heads x 16",
        ),
        "ycbv": ShapeSpec(
            "early_fusion",
            "ycbv",
            dict(heads=8, Np=1200, No=60, d=32),
            _CPU1_GPU8,
            "60 object queries over 1200 stride-16 patches + themselves, 8 heads x 32",
        ),
    },
    "deformable": {
        "small": ShapeSpec(
            "deformable",
            "small",
            dict(levels=((8, 8), (4, 4)), Q=None, heads=4, d=16, points=4),
            {"default": 2},
            "2 levels (8x8, 4x4), S=Q=80, 4 heads x 16, 4 points",
        ),
        "ycbv": ShapeSpec(
            "deformable", "ycbv", dict(levels=YCBV_LEVELS, Q=None, heads=8, d=32, points=4), _CPU1_GPU8, "= ycbv-enc"
        ),
        "ycbv-enc": ShapeSpec(
            "deformable",
            "ycbv-enc",
            dict(levels=YCBV_LEVELS, Q=None, heads=8, d=32, points=4),
            _CPU1_GPU8,
            "YCB-V encoder: 640x480 at strides 8-64, S=Q=6380, 8 heads x 32, 4 levels x 4 points",
        ),
        "coco-enc": ShapeSpec(
            "deformable",
            "coco-enc",
            dict(levels=_COCO_LEVELS, Q=None, heads=8, d=32, points=4),
            {"default": 2},
            "COCO encoder: ~1333x800 at strides 8-64, S=Q=22223, 8 heads x 32",
        ),
        "dec": ShapeSpec(
            "deformable",
            "dec",
            dict(levels=YCBV_LEVELS, Q=60, heads=8, d=32, points=4),
            {"default": 8},
            "decoder cross-attention: 60 queries over the YCB-V encoder memory",
        ),
    },
}


def shape_names() -> list[str]:
    """Every shape name used by some family."""
    names: list[str] = []
    for per_family in SHAPES.values():
        names += [n for n in per_family if n not in names]
    return names


def describe_shapes(shapes: Sequence[str] | None = None) -> str:
    lines = []
    for family, per in SHAPES.items():
        for name, spec in per.items():
            if shapes and name not in shapes:
                continue
            batches = ", ".join(f"{k} {v}" for k, v in spec.batch.items())
            lines.append(f"{family:<15} {name:<9} batch {batches}: {spec.description}")
    return "\n".join(lines)
