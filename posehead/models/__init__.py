"""Model code: config, encoders (one per attnops family), decoder, aggregation, heads, presets.

    from posehead.models import build_model
    model = build_model("model_b", num_classes=21, aggregation=3)

Nothing here imports the run code (engine, checkpoint, report, cli) or the datasets.
"""

from .aggregation import QueryAggregation
from .config import PoseHeadConfig
from .decoder import CROSS_ATTENTIONS, DecoderLayer, PoseDecoder
from .embedding import EncoderMemory, PatchEmbedding
from .encoders import build_encoder, list_encoders, register_encoder
from .heads import PoseHeads, PoseHeadSet, decode_predictions
from .model import PoseHeadModel, build_from_config, build_model
from .presets import BENCHMARK, FAMILY_PRESET, PRESET_ORDER, PRESETS, get_config, list_presets
from .pretrained import (
    WEIGHT_STORAGES,
    check_classes,
    list_pretrained,
    load_pretrained,
    pretrained_provenance,
    save_pretrained,
    weights_path,
)

__all__ = [
    "BENCHMARK",
    "CROSS_ATTENTIONS",
    "FAMILY_PRESET",
    "PRESETS",
    "PRESET_ORDER",
    "DecoderLayer",
    "EncoderMemory",
    "PatchEmbedding",
    "PoseDecoder",
    "PoseHeadConfig",
    "PoseHeadModel",
    "PoseHeadSet",
    "PoseHeads",
    "QueryAggregation",
    "build_encoder",
    "build_from_config",
    "build_model",
    "check_classes",
    "decode_predictions",
    "get_config",
    "list_encoders",
    "list_presets",
    "list_pretrained",
    "load_pretrained",
    "pretrained_provenance",
    "save_pretrained",
    "WEIGHT_STORAGES",
    "weights_path",
    "register_encoder",
]
