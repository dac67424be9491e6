"""The pose model: patch embedding → encoder → decoder with object queries → aggregation → heads.

``PoseHeadModel`` only wires injected parts together (DETR style); :func:`build_from_config`
builds the parts from a :class:`PoseHeadConfig`, and :func:`build_model` (``posehead.build_model``)
starts from a preset (``posehead.models.presets``).
"""

from __future__ import annotations

import math
from typing import Any, cast

import torch
from torch import Tensor, nn

from .aggregation import QueryAggregation
from .box_readout import BoxReadout
from .config import PoseHeadConfig
from .decoder import PoseDecoder
from .encoders import build_encoder
from .heads import PoseHeads
from .presets import BENCHMARK, get_config
from .pretrained import ARCHITECTURE_FREE, load_pretrained

__all__ = ["PoseHeadModel", "build_from_config", "build_model"]

# ImageNet statistics: the model takes images in [0, 1] and normalises them itself.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class PoseHeadModel(nn.Module):
    """Multi-object 6D pose model (YOLOPose-like set prediction).

    Args:
        config: the :class:`PoseHeadConfig` it was built from (kept for reference).
        patch_embed: image → token levels (:class:`posehead.models.embedding.PatchEmbedding`).
        encoder: levels (+ queries) → memory (+ queries); see ``posehead.models.encoders``.
        decoder: ``(tgt, query_pos, memory)`` → ``(layers, B, N·m, d)``.
        aggregation: :class:`posehead.models.aggregation.QueryAggregation` (owns ``m``).
        heads: :class:`posehead.models.heads.PoseHeads`.
    """

    pixel_mean: Tensor  # buffers, registered in __init__
    pixel_std: Tensor
    pretrained: dict[str, Any]  # the provenance record, set by build_model(pretrained=True)

    def __init__(
        self,
        config: PoseHeadConfig,
        patch_embed: nn.Module,
        encoder: nn.Module,
        decoder: PoseDecoder,
        aggregation: QueryAggregation,
        heads: PoseHeads,
    ) -> None:
        super().__init__()
        self.config = config
        self.patch_embed, self.encoder, self.decoder = patch_embed, encoder, decoder
        self.aggregation, self.heads = aggregation, heads
        d, nq = config.d_model, aggregation.num_queries(config.num_objects)
        self.query_embed = nn.Embedding(nq, d)  # content of the object queries
        self.query_pos = nn.Embedding(nq, d)  # their positional part
        nn.init.normal_(self.query_embed.weight, std=0.02)
        self.register_buffer("pixel_mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor, K: Tensor) -> dict[str, object]:
        """Predict ``N`` objects per image.

        Args:
            images: ``(B, 3, H, W)`` float, RGB in ``[0, 1]`` (normalised inside unless
                ``config.normalize_input`` is False); any ``H, W``.
            K: ``(B, 3, 3)`` camera intrinsics of these images (in their pixel units).

        Returns:
            ``pred_logits (B, N, C+1)`` (last = no object), ``pred_boxes (B, N, 4)`` normalised
            cxcywh, ``pred_keypoints (B, N, 32, 2)`` normalised by ``(W, H)``,
            ``pred_rotation (B, N, 3, 3)``, ``pred_translation (B, N, 3)`` metres, and
            ``aux_outputs``: a list of ``decoder_layers − 1`` such dicts (without
            ``aux_outputs``) for the earlier decoder layers, first layer first.
        """
        if not isinstance(images, Tensor) or images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(
                f"images must have shape (B, 3, H, W), got {tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__}"
            )
        if not images.is_floating_point():
            raise ValueError(f"images must be floating point in [0, 1], got {images.dtype}")
        B, _, H, W = images.shape
        if H == 0 or W == 0:
            raise ValueError(f"images must have H, W >= 1 pixels, got shape {tuple(images.shape)}")
        if images.dtype != self.pixel_mean.dtype:  # the model's float dtype (float64 images into float32 layers fail)
            images = images.to(self.pixel_mean.dtype)
        if not isinstance(K, Tensor) or tuple(K.shape) != (B, 3, 3):
            raise ValueError(
                f"K must have shape (B, 3, 3) = ({B}, 3, 3), got {tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__}"
            )
        x = (images - self.pixel_mean.to(images)) / self.pixel_std.to(images) if self.config.normalize_input else images

        levels, pad_masks = self.patch_embed(x)
        tgt = self.query_embed.weight[None].expand(B, -1, -1).to(levels[0].dtype)
        query_pos = self.query_pos.weight[None].expand(B, -1, -1).to(levels[0].dtype)
        memory, tgt = self.encoder(levels, pad_masks, tgt, query_pos)
        ref = self.decoder.initial_reference_points(query_pos)  # [B, N*m, 2] or None
        hs = self.decoder(tgt, query_pos, memory, ref)  # [layers, B, N*m, d]
        objects = self.aggregation(hs)  # [layers, B, N, m*d]
        anchors = None
        if ref is not None:  # an object's anchor: the mean reference point of its m queries
            anchors = self.aggregation.mean(ref)  # [B, N, 2]
        feature_map, valid = None, (1.0, 1.0)
        if self.heads.readout is not None and self.config.box_readout_source == "image":
            feature_map = x  # the normalised pixels (the crop CNN reads them)
        elif self.heads.readout is not None:  # the first memory level as a map, and how much of it the image covers
            (h0, w0), pm = memory.shapes[0], cast(int, self.patch_embed.pad_multiple)
            feature_map = memory.tokens[:, : h0 * w0].unflatten(1, (h0, w0)).permute(0, 3, 1, 2)
            valid = (H / (math.ceil(H / pm) * pm), W / (math.ceil(W / pm) * pm))
        outs = self.heads(list(objects.unbind(0)), (H, W), K, anchors, feature_map, valid)
        result: dict[str, object] = dict(outs[-1])
        result["aux_outputs"] = outs[:-1]
        return result

    def example_inputs(self, batch_size: int = 1, device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
        """Random ``images (B, 3, H, W)`` at ``config.image_size`` and YCB-V's camera ``K (B, 3, 3)``
        scaled to that size: inputs for FLOP counts, timing and smoke tests."""
        H, W = self.config.image_size
        device = device if device is not None else self.pixel_mean.device
        sx, sy = W / 640, H / 480  # YCB-V's intrinsics are for 640×480
        K = torch.tensor([[1066.778 * sx, 0.0, 312.9869 * sx], [0.0, 1067.487 * sy, 241.3109 * sy], [0.0, 0.0, 1.0]])
        return torch.rand(batch_size, 3, H, W, device=device), K.to(device).expand(batch_size, 3, 3).clone()


def build_from_config(config: PoseHeadConfig) -> PoseHeadModel:
    """Build every part from ``config`` and wire them into a :class:`PoseHeadModel`."""
    c = config
    d = c.d_model
    patch_embed, encoder = build_encoder(c)
    decoder = PoseDecoder(
        d,
        c.n_heads,
        c.ffn_dim,
        c.decoder_layers,
        c.dropout,
        c.decoder_cross_attention,
        c.n_levels,
        c.n_points,
        self_attn_impl=c.impl_for("global"),
        cross_attn_impl=c.impl_for(c.decoder_cross_attention),
    )
    aggregation = QueryAggregation(c.aggregation)
    anchored = c.decoder_cross_attention == "deformable"  # predictions relative to reference points
    readout = None
    if c.box_readout:
        image = c.box_readout_source == "image"
        readout = BoxReadout(3 if image else d, aggregation.out_dim(d), c.box_readout, conv=image)
    heads = PoseHeads(
        c.decoder_layers,
        aggregation.out_dim(d),
        d,
        c.num_classes,
        c.refine,
        anchored=anchored,
        readout=readout,
        readout_class=c.readout_class,
    )
    return PoseHeadModel(c, patch_embed, encoder, decoder, aggregation, heads)


def build_model(preset: str = "baseline", pretrained: bool = False, **overrides: Any) -> PoseHeadModel:
    """Build a preset model, e.g. ``build_model("model_b", num_classes=21, aggregation=3)``.

    Overrides are :class:`PoseHeadConfig` fields: ``num_classes``, ``num_objects``,
    ``aggregation``, ``refine``, ``d_model``, ``n_heads``, ``ffn_dim``, ``encoder_layers``,
    ``decoder_layers``, ``image_size``, ``n_points``, ``strides``, ``stem_channels``,
    ``window_size``, ``dropout``, ``impl``, ... The config is ``model.config``.

    ``pretrained=True`` builds the preset at the benchmark configuration
    (:data:`posehead.models.BENCHMARK`) and loads its reference weights (``posehead/weights``,
    see :mod:`posehead.models.pretrained`); only overrides that leave the parameters unchanged
    (``impl``) are allowed then. The provenance record is ``model.pretrained``.

    Raises:
        ValueError: unknown preset or override, an invalid value, or with ``pretrained=True`` an
            override that changes the architecture.
        FileNotFoundError: ``pretrained=True`` for a preset without reference weights.
    """
    if not pretrained:
        return build_from_config(get_config(preset, **overrides))
    changing = sorted(k for k in overrides if k not in ARCHITECTURE_FREE)
    if changing:
        raise ValueError(
            f"pretrained=True builds {preset!r} at the benchmark configuration its weights were "
            f"trained at; overrides {changing} would change the architecture (allowed: "
            f"{', '.join(ARCHITECTURE_FREE)})"
        )
    model = build_from_config(get_config(preset, **{**BENCHMARK, **overrides}))
    model.pretrained = load_pretrained(model, preset)
    return model
