"""posehead: a YOLOPose-like multi-object 6D pose model built from attnops operators.

::

    import posehead
    model = posehead.build_model("model_b", num_classes=21, aggregation=3, refine=True)
    out = model(images, K)             # images (B, 3, H, W) in [0, 1], K (B, 3, 3)
    out["pred_rotation"]               # (B, N, 3, 3)
    loss = posehead.HungarianPoseLoss(21, model_points, symmetric)(out, targets)["loss"]
"""

from . import geometry, metrics
from .losses import HungarianPoseLoss, LossWeights, SetCriterion
from .matcher import HungarianMatcher
from .models import (
    BENCHMARK,
    PoseHeadConfig,
    PoseHeadModel,
    QueryAggregation,
    build_from_config,
    build_model,
    get_config,
    list_presets,
    list_pretrained,
)

__all__ = [
    "BENCHMARK",
    "HungarianMatcher",
    "HungarianPoseLoss",
    "LossWeights",
    "PoseHeadConfig",
    "PoseHeadModel",
    "QueryAggregation",
    "SetCriterion",
    "build_from_config",
    "build_model",
    "geometry",
    "get_config",
    "list_presets",
    "list_pretrained",
    "metrics",
]
