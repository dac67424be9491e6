"""Object embeddings → pose predictions: the per-layer FFN heads.

Raw head outputs live in spaces where adding a refinement Δ is natural; :func:`decode_predictions`
maps them to the model's outputs:

=================  ====================  =====================================================
raw key            shape                 decoded as
=================  ====================  =====================================================
``logits``         ``(B, N, C+1)``       ``pred_logits`` unchanged (last class = no object)
``box``            ``(B, N, 4)``         ``pred_boxes = sigmoid(box)``: normalised cxcywh
``keypoints``      ``(B, N, 32, 2)``     ``pred_keypoints`` unchanged: normalised image coords,
                                         unbounded (truncated objects have points outside)
``rot6d``          ``(B, N, 6)``         ``pred_rotation = rot6d_to_matrix(rot6d)``
``centroid_depth`` ``(B, N, 3)``         (cx, cy) normalised projected centroid and log z;
                                         ``pred_translation = backproject((cx·W, cy·H), exp(log z), K)``
=================  ====================  =====================================================

With ``anchors`` (the deformable decoder's reference points, Deformable DETR's convention),
the first prediction is relative to where each object query samples: ``inverse_sigmoid(anchor)``
is added to the box centre logits, and ``anchor`` to the keypoints and the projected centroid.

With refinement, layer 0 predicts the raw values and layer ``l > 0`` predicts a Δ added to the
raw values of layer ``l − 1`` (detached, as Deformable DETR's iterative box refinement), i.e.
in inverse-sigmoid space for boxes, log space for depth, logit space for classes and the 6D
space for rotations.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn

from ..geometry import NUM_BOX_KEYPOINTS, backproject, rot6d_to_matrix
from .box_readout import BoxReadout

__all__ = ["MLP", "PoseHeadSet", "PoseHeads", "decode_predictions"]

_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
_MAX_LOG_DEPTH = 8.0  # exp(8) ≈ 3 km: keeps exp finite without touching real depths


class MLP(nn.Module):
    """DETR's FFN: ``num_layers`` Linear layers with ReLU between them."""

    def __init__(self, d_in: int, hidden: int, d_out: int, num_layers: int) -> None:
        super().__init__()
        dims = [d_in] + [hidden] * (num_layers - 1) + [d_out]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    @property
    def last(self) -> nn.Linear:
        return cast(nn.Linear, self.layers[-1])

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x) if i == len(self.layers) - 1 else torch.relu(layer(x))
        return x


class PoseHeadSet(nn.Module):
    """The FFN heads of one decoder layer, on object embeddings ``(B, N, d_in)``.

    Args:
        d_in: object embedding width (``d_model · m``).
        hidden: hidden width of the 3-layer MLPs (``d_model``).
        num_classes: ``C``; the class head has ``C + 1`` outputs.
        delta: this set predicts a refinement Δ: the last layers of the box, keypoint,
            rotation and translation heads start at zero, so that a fresh layer passes the
            previous geometry through unchanged (Deformable DETR's box refinement). The class
            head keeps its ordinary initialisation: it carries the gradient into its decoder
            layer from the first step (an all-zero set would leave that layer untrained
            until its heads moved).
    """

    def __init__(self, d_in: int, hidden: int, num_classes: int, delta: bool = False, anchored: bool = False) -> None:
        super().__init__()
        self.class_embed = nn.Linear(d_in, num_classes + 1)
        self.box_embed = MLP(d_in, hidden, 4, 3)
        self.keypoint_embed = MLP(d_in, hidden, 2 * NUM_BOX_KEYPOINTS, 3)
        self.rotation_embed = MLP(d_in, hidden, 6, 3)
        self.translation_embed = MLP(d_in, hidden, 3, 3)
        lasts = (self.box_embed.last, self.keypoint_embed.last, self.rotation_embed.last, self.translation_embed.last)
        if delta:
            for layer in lasts:
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
        else:
            for layer in lasts:  # start near a sensible prediction: small outputs around the bias
                layer.weight.data.mul_(0.1)
            nn.init.zeros_(self.box_embed.last.bias)  # boxes at the centre, half the image
            # keypoints and centroid at the image centre, or at the anchor when one is added
            centre = 0.0 if anchored else 0.5
            nn.init.constant_(self.keypoint_embed.last.bias, centre)
            self.rotation_embed.last.bias.data.copy_(torch.tensor(_IDENTITY_6D))
            self.translation_embed.last.bias.data.copy_(torch.tensor([centre, centre, 0.0]))  # 1 m deep

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """``x (B, N, d_in)`` → raw predictions (see the module docstring)."""
        return {
            "logits": self.class_embed(x),
            "box": self.box_embed(x),
            "keypoints": self.keypoint_embed(x).unflatten(-1, (NUM_BOX_KEYPOINTS, 2)),
            "rot6d": self.rotation_embed(x),
            "centroid_depth": self.translation_embed(x),
        }


def decode_predictions(raw: dict[str, Tensor], image_size: tuple[int, int], K: Tensor) -> dict[str, Tensor]:
    """Raw head outputs → the model's prediction dict.

    Args:
        raw: as :meth:`PoseHeadSet.forward`.
        image_size: ``(H, W)`` of the input image in pixels (the one ``K`` belongs to).
        K: ``(B, 3, 3)`` intrinsics.

    Returns:
        ``pred_logits (B, N, C+1)``, ``pred_boxes (B, N, 4)``, ``pred_keypoints (B, N, 32, 2)``,
        ``pred_rotation (B, N, 3, 3)``, ``pred_translation (B, N, 3)`` metres.
    """
    H, W = image_size
    raw = {k: v.to(torch.promote_types(v.dtype, torch.float32)) for k, v in raw.items()}
    cd = raw["centroid_depth"]
    uv = torch.stack((cd[..., 0] * W, cd[..., 1] * H), dim=-1)  # pixels; no host→device copy
    z = cd[..., 2].clamp(-_MAX_LOG_DEPTH, _MAX_LOG_DEPTH).exp()
    return {
        "pred_logits": raw["logits"],
        "pred_boxes": raw["box"].sigmoid(),
        "pred_keypoints": raw["keypoints"],
        "pred_rotation": rot6d_to_matrix(raw["rot6d"]),
        "pred_translation": backproject(uv, z, K[:, None].to(cd.dtype)),
    }


def _add_anchor(raw: dict[str, Tensor], anchors: Tensor) -> dict[str, Tensor]:
    """Make raw box centre, keypoints and centroid relative to ``anchors (B, N, 2)`` in [0, 1]."""
    logit = torch.logit(anchors.clamp(1e-4, 1 - 1e-4))  # [B, N, 2] inverse sigmoid
    zero2 = torch.zeros_like(anchors)
    return {
        **raw,
        "box": raw["box"] + torch.cat((logit, zero2), -1),
        "keypoints": raw["keypoints"] + anchors[..., None, :],
        "centroid_depth": raw["centroid_depth"] + torch.cat((anchors, zero2[..., :1]), -1),
    }


class PoseHeads(nn.Module):
    """Heads for every decoder layer, with optional refinement.

    Args:
        num_layers: decoder layers (one prediction per layer).
        d_in, hidden, num_classes: as :class:`PoseHeadSet`.
        refine: False: one head set shared by all layers (DETR's auxiliary decoding); True:
            one set per layer, layer ``l > 0`` predicting a Δ on layer ``l − 1``.
        anchored: the forward pass gets ``anchors``; non-Δ heads then start at the anchor.
        readout: the box readout the pose heads (keypoints, rotation, translation) add to the
            embedding, or None.
        readout_class: the class head reads it too (needs ``readout``).
    """

    def __init__(
        self,
        num_layers: int,
        d_in: int,
        hidden: int,
        num_classes: int,
        refine: bool = False,
        anchored: bool = False,
        readout: BoxReadout | None = None,
        readout_class: bool = False,
    ) -> None:
        super().__init__()
        if readout_class and readout is None:
            raise ValueError("readout_class=True needs a readout")
        self.num_layers, self.refine, self.anchored = num_layers, refine, anchored
        n_sets = num_layers if refine else 1
        self.sets = nn.ModuleList(
            PoseHeadSet(d_in, hidden, num_classes, delta=refine and i > 0, anchored=anchored) for i in range(n_sets)
        )
        self.readout = readout
        self.readout_class = readout_class

    def forward(
        self,
        embeddings: Sequence[Tensor],
        image_size: tuple[int, int],
        K: Tensor,
        anchors: Tensor | None = None,
        feature_map: Tensor | None = None,
        valid: tuple[float, float] = (1.0, 1.0),
    ) -> list[dict[str, Tensor]]:
        """``num_layers`` object embeddings ``(B, N, d_in)`` → one prediction dict per layer.

        ``anchors`` ``(B, N, 2)`` in ``[0, 1]`` (x, y), required when built ``anchored``: each
        object's reference point; predictions that are not refinement Δs are made relative to it.

        With a ``readout``, ``feature_map (B, d, H_f, W_f)`` (and ``valid``, see
        :class:`BoxReadout`) is required: each layer's box (and, unless ``readout_class``, its
        class) comes from its embedding, its keypoints, rotation and translation from the
        embedding plus the readout of the features inside that layer's box.

        The heads run in their parameters' dtype (float32 unless the model was cast) even
        under autocast: a bf16 log-depth or 6D vector would cost millimetres of translation
        and visible rotation error, and the heads are a tiny part of the compute.
        """
        if len(embeddings) != self.num_layers:
            raise ValueError(f"expected {self.num_layers} layer outputs, got {len(embeddings)}")
        if self.anchored != (anchors is not None):
            raise ValueError(
                f"anchors must be given exactly when the heads are anchored ({self.anchored}), got {anchors is not None}"
            )
        if (self.readout is not None) != (feature_map is not None):
            raise ValueError(
                f"feature_map must be given exactly when the heads have a box readout "
                f"({self.readout is not None}), got {feature_map is not None}"
            )
        outputs: list[dict[str, Tensor]] = []
        previous: dict[str, Tensor] | None = None

        def finish(raw: dict[str, Tensor]) -> dict[str, Tensor]:  # refinement Δ or anchor
            if self.refine and previous is not None:
                return {k: previous[k].detach() + v for k, v in raw.items()}
            if anchors is not None:
                return _add_anchor(raw, anchors.to(raw["box"].dtype))
            return raw

        for i, x in enumerate(embeddings):
            head = cast(PoseHeadSet, self.sets[i if self.refine else 0])
            with torch.autocast(device_type=x.device.type, enabled=False):
                x = x.to(torch.promote_types(x.dtype, head.class_embed.weight.dtype))
                raw = finish(head(x))
                if self.readout is not None and feature_map is not None:
                    x = x + self.readout(feature_map, raw["box"].sigmoid(), valid)
                    pose = finish(head(x))
                    kept = ("box",) if self.readout_class else ("logits", "box")
                    raw = {**pose, **{k: raw[k] for k in kept}}
            previous = raw
            outputs.append(decode_predictions(raw, image_size, K))
        return outputs
