"""The Hungarian pose loss (YOLOPose): match with class + box cost, then class, box,
keypoint and pose terms on the matched pairs, for the final and every auxiliary decoder layer.

Loss terms (unweighted, each normalised by the number of target instances in the batch,
so that their size does not depend on the batch; DETR's convention):

============================  =========================================================
``loss_ce``                   cross-entropy over ``C+1`` classes; the no-object class is
                              weighted by ``eos_coef`` (0.1) — the only term over all ``N``
``loss_bbox``                 L1 on normalised ``(cx, cy, w, h)``, summed over the 4 values
``loss_giou``                 ``1 − GIoU``
``loss_keypoints``            L1 on the 32 normalised keypoints: ``|Δx| + |Δy|`` averaged
                              over keypoints
``loss_cross_ratio``          smooth-L1 between the cross-ratio of each edge's 4 predicted
                              keypoints and 4/3, averaged over the 12 edges
``loss_rotation``             PLoss: mean over model points of ``|R̂x − Rx|`` (metres); for
                              symmetric classes SLoss: mean over points of the distance
                              from ``R̂x`` to the nearest ``Rx'``
``loss_translation``          L1 on the translation in metres, summed over x, y, z
============================  =========================================================

Auxiliary layers add the same terms with a suffix ``_0``, ``_1``, ... (DETR). ``loss`` is
the weighted total.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .geometry import (
    CROSS_RATIO_TARGET,
    EDGE_KEYPOINT_INDICES,
    box_cxcywh_to_xyxy,
    cross_ratio,
    elementwise_generalized_box_iou,
)
from .matcher import HungarianMatcher, check_detection_outputs, check_targets, check_weight

__all__ = ["HungarianPoseLoss", "LossWeights", "SetCriterion", "LOSS_GROUPS"]

#: Loss groups → the target keys each needs and the terms it produces.
LOSS_GROUPS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "labels": (("labels",), ("loss_ce",)),
    "boxes": (("boxes",), ("loss_bbox", "loss_giou")),
    "keypoints": (("keypoints",), ("loss_keypoints", "loss_cross_ratio")),
    "pose": (("rotation", "translation"), ("loss_rotation", "loss_translation")),
}


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (the paper's α=2 GIoU, β=5 L1, γ=10 keypoint L1, δ=1 cross-ratio).

    ``rotation`` and ``translation`` are in metres; the defaults put them near the other
    terms for YCB-V-sized objects (errors of a few cm).
    """

    ce: float = 1.0
    bbox: float = 5.0
    giou: float = 2.0
    keypoints: float = 10.0
    cross_ratio: float = 1.0
    rotation: float = 10.0
    translation: float = 10.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, check_weight(f"loss weight {f.name}", getattr(self, f.name)))

    def as_dict(self) -> dict[str, float]:
        return {f"loss_{f.name}": getattr(self, f.name) for f in dataclasses.fields(self)}


class HungarianPoseLoss(nn.Module):
    """Set-prediction loss for the pose head.

    Args:
        num_classes: ``C``, the number of object classes (the logits have ``C+1``).
        model_points: ``(C, P, 3)`` points sampled on each class's model, in metres, in the
            model frame (the frame the ground-truth rotation/translation refer to).
        symmetric: ``(C,)`` bool, True where the class is symmetric (SLoss instead of PLoss).
        matcher: defaults to ``HungarianMatcher(1, 5, 2)``.
        weights: :class:`LossWeights`, or a mapping of field name → weight overriding defaults.
        eos_coef: weight of the no-object class in ``loss_ce`` (0.1).
        losses: which groups of :data:`LOSS_GROUPS` to compute (default: all four).
        aux_loss: also compute the terms on ``outputs["aux_outputs"]``.

    The module holds ``model_points`` and ``symmetric`` as buffers, so ``.to(device)`` moves them.
    """

    empty_weight: Tensor  # buffers, registered in __init__
    model_points: Tensor
    symmetric: Tensor
    edge_index: Tensor

    def __init__(
        self,
        num_classes: int,
        model_points: Tensor,
        symmetric: Tensor | Sequence[bool],
        matcher: HungarianMatcher | None = None,
        weights: LossWeights | Mapping[str, float] | None = None,
        eos_coef: float = 0.1,
        losses: Sequence[str] = ("labels", "boxes", "keypoints", "pose"),
        aux_loss: bool = True,
    ) -> None:
        super().__init__()
        if isinstance(num_classes, bool) or not isinstance(num_classes, int) or num_classes <= 0:
            raise ValueError(f"num_classes must be a positive int, got {num_classes!r}")
        model_points = torch.as_tensor(model_points, dtype=torch.float32)
        if model_points.dim() != 3 or model_points.shape[0] != num_classes or model_points.shape[2] != 3:
            raise ValueError(
                f"model_points must have shape (num_classes, P, 3) = ({num_classes}, P, 3), "
                f"got {tuple(model_points.shape)}"
            )
        symmetric = torch.as_tensor(symmetric, dtype=torch.bool)
        if tuple(symmetric.shape) != (num_classes,):
            raise ValueError(
                f"symmetric must have shape (num_classes,) = ({num_classes},), got {tuple(symmetric.shape)}"
            )
        unknown = [g for g in losses if g not in LOSS_GROUPS]
        if unknown:
            raise ValueError(f"unknown loss groups {unknown}; valid: {list(LOSS_GROUPS)}")
        if isinstance(weights, Mapping):
            valid = [f.name for f in dataclasses.fields(LossWeights)]
            bad = [k for k in weights if k not in valid]
            if bad:
                raise ValueError(f"unknown loss weights {bad}; valid: {valid}")
            weights = LossWeights(**weights)
        self.num_classes = num_classes
        self.matcher = matcher if matcher is not None else HungarianMatcher()
        self.weights = weights if weights is not None else LossWeights()
        self.eos_coef = eos_coef
        self.losses = tuple(losses)
        self.aux_loss = aux_loss
        empty_weight = torch.ones(num_classes + 1)
        empty_weight[-1] = eos_coef
        self.register_buffer("empty_weight", empty_weight, persistent=False)
        self.register_buffer("model_points", model_points, persistent=False)
        self.register_buffer("symmetric", symmetric, persistent=False)
        self.register_buffer("edge_index", torch.tensor(EDGE_KEYPOINT_INDICES, dtype=torch.long), persistent=False)

    @property
    def target_keys(self) -> tuple[str, ...]:
        keys: list[str] = []
        for group in self.losses:
            keys.extend(LOSS_GROUPS[group][0])
        return tuple(dict.fromkeys(["labels", "boxes", *keys]))  # the matcher needs labels, boxes

    @property
    def weight_dict(self) -> dict[str, float]:
        """Term name → weight for the final layer; aux terms ``name_i`` use the same weight."""
        all_weights = self.weights.as_dict()
        return {t: all_weights[t] for g in self.losses for t in LOSS_GROUPS[g][1]}

    # ------------------------------------------------------------------ forward
    def forward(self, outputs: Mapping[str, Any], targets: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        """Compute every loss term.

        Args:
            outputs: the model's dict: ``pred_logits (B, N, C+1)``, ``pred_boxes (B, N, 4)``,
                ``pred_keypoints (B, N, 32, 2)``, ``pred_rotation (B, N, 3, 3)``,
                ``pred_translation (B, N, 3)``, optional ``aux_outputs`` (list of such dicts).
            targets: ``B`` dicts, one per image, with ``labels (n_i,)`` int64 in ``[0, C)``,
                ``boxes (n_i, 4)`` normalised cxcywh, ``keypoints (n_i, 32, 2)`` normalised by
                image width/height, ``rotation (n_i, 3, 3)``, ``translation (n_i, 3)`` metres.

        Returns:
            ``{term: scalar}``: the unweighted terms (see the module docstring), aux terms
            with suffix ``_i``, and ``loss``, the weighted total to call ``backward()`` on.
        """
        B, _, C1 = check_detection_outputs(outputs)
        if C1 != self.num_classes + 1:
            raise ValueError(f"pred_logits must have num_classes + 1 = {self.num_classes + 1} channels, got {C1}")
        check_targets(targets, B, self.target_keys)
        num_boxes = self._num_boxes(targets, outputs["pred_logits"].device)

        weights = self.weight_dict
        # every image's targets, concatenated once for all layers: [sum n_i, ...] a key
        flat = {k: torch.cat([t[k] for t in targets]).to(outputs["pred_logits"].device) for k in self.target_keys}
        terms = self._layer_terms(outputs, targets, flat, num_boxes)
        total = sum(weights[k] * v for k, v in terms.items())
        if self.aux_loss:
            for i, aux in enumerate(outputs.get("aux_outputs", []) or []):
                for k, v in self._layer_terms(aux, targets, flat, num_boxes).items():
                    terms[f"{k}_{i}"] = v
                    total = total + weights[k] * v
        terms["loss"] = total  # type: ignore[assignment]
        return terms

    def _num_boxes(self, targets: Sequence[Mapping[str, Tensor]], device: torch.device) -> float:
        n = torch.as_tensor([float(sum(len(t["labels"]) for t in targets))], device=device)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(n)
            n = n / torch.distributed.get_world_size()
        return max(n.item(), 1.0)

    def _layer_terms(
        self,
        outputs: Mapping[str, Tensor],
        targets: Sequence[Mapping[str, Tensor]],
        flat: Mapping[str, Tensor],
        num_boxes: float,
    ) -> dict[str, Tensor]:
        """The terms of one decoder layer; ``flat`` holds the targets concatenated over images."""
        indices = self.matcher(outputs, targets)
        # matched pairs as (image, prediction, row of ``flat``), built on the host, one copy over
        starts = np.cumsum([0] + [len(t["labels"]) for t in targets])
        pairs = np.zeros((3, 0), dtype=np.int64)
        if indices:
            pairs = np.concatenate(
                [np.stack([np.full(len(i), b), i.numpy(), j.numpy() + starts[b]]) for b, (i, j) in enumerate(indices)],
                axis=1,
            )
        device = outputs["pred_logits"].device
        batch_idx, src_idx, tgt_idx = torch.from_numpy(pairs).to(device).unbind(0)

        def matched_targets(key: str) -> Tensor:
            return flat[key][tgt_idx]

        labels = matched_targets("labels").long()  # [M]
        terms: dict[str, Tensor] = {}
        if "labels" in self.losses:
            terms.update(self.loss_labels(outputs["pred_logits"], batch_idx, src_idx, labels))
        if "boxes" in self.losses:
            pred = outputs["pred_boxes"][batch_idx, src_idx]
            terms.update(self.loss_boxes(pred, matched_targets("boxes").to(pred), num_boxes))
        if "keypoints" in self.losses:
            pred = outputs["pred_keypoints"][batch_idx, src_idx]
            terms.update(self.loss_keypoints(pred, matched_targets("keypoints").to(pred), num_boxes))
        if "pose" in self.losses:
            R = outputs["pred_rotation"][batch_idx, src_idx]
            t = outputs["pred_translation"][batch_idx, src_idx]
            terms.update(
                self.loss_pose(
                    R, t, matched_targets("rotation").to(R), matched_targets("translation").to(t), labels, num_boxes
                )
            )
        return terms

    # ------------------------------------------------------------------ terms
    def loss_labels(self, logits: Tensor, batch_idx: Tensor, src_idx: Tensor, labels: Tensor) -> dict[str, Tensor]:
        """``logits (B, N, C+1)``; matched predictions ``(batch_idx, src_idx)`` get ``labels``, the rest no-object."""
        target_classes = torch.full(logits.shape[:2], self.num_classes, dtype=torch.int64, device=logits.device)
        target_classes[batch_idx, src_idx] = labels
        loss = F.cross_entropy(logits.transpose(1, 2).float(), target_classes, self.empty_weight)
        return {"loss_ce": loss}

    def loss_boxes(self, pred: Tensor, target: Tensor, num_boxes: float) -> dict[str, Tensor]:
        """Matched boxes ``(M, 4)`` vs ``(M, 4)``, normalised cxcywh."""
        l1 = F.l1_loss(pred, target, reduction="none").sum() / num_boxes
        giou = elementwise_generalized_box_iou(box_cxcywh_to_xyxy(pred), box_cxcywh_to_xyxy(target))
        return {"loss_bbox": l1, "loss_giou": (1 - giou).sum() / num_boxes}

    def loss_keypoints(self, pred: Tensor, target: Tensor, num_boxes: float) -> dict[str, Tensor]:
        """Matched keypoints ``(M, 32, 2)`` vs ``(M, 32, 2)``, normalised by image size."""
        l1 = F.l1_loss(pred, target, reduction="none").sum(-1).mean(-1).sum() / num_boxes
        edges = pred[:, self.edge_index]  # [M, 12, 4, 2]
        cr = cross_ratio(edges)  # [M, 12]
        cr_loss = F.smooth_l1_loss(cr, torch.full_like(cr, CROSS_RATIO_TARGET), reduction="none")
        return {"loss_keypoints": l1, "loss_cross_ratio": cr_loss.mean(-1).sum() / num_boxes}

    def loss_pose(
        self, R: Tensor, t: Tensor, R_gt: Tensor, t_gt: Tensor, labels: Tensor, num_boxes: float
    ) -> dict[str, Tensor]:
        """Matched rotations ``(M, 3, 3)``, translations ``(M, 3)`` metres, classes ``(M,)``."""
        points = self.model_points[labels].to(R)  # [M, P, 3]
        pred = points @ R.transpose(-1, -2)  # [M, P, 3]
        gt = points @ R_gt.transpose(-1, -2)
        # PLoss for every instance; SLoss replaces it where the class is symmetric
        per_instance = _point_distance(pred, gt).mean(-1)  # [M]
        sym = self.symmetric[labels]
        if bool(sym.any()):  # one host sync per layer; the matcher already synced
            per_instance = per_instance.masked_scatter(sym, self._nearest_point_distance(pred[sym], gt[sym]).mean(-1))
        trans = F.l1_loss(t, t_gt, reduction="none").sum(-1)
        return {"loss_rotation": per_instance.sum() / num_boxes, "loss_translation": trans.sum() / num_boxes}

    @staticmethod
    def _nearest_point_distance(pred: Tensor, gt: Tensor) -> Tensor:
        """``min_j |pred_i − gt_j|`` for ``pred (M, P, 3)`` and ``gt (M, P, 3)`` → ``(M, P)``.

        The same value and gradient as ``torch.cdist(pred, gt).amin(-1)`` (the gradient of a
        minimum is that of its nearest point), without autograd holding the ``(M, P, P)`` distance
        matrix: the nearest point is found under ``no_grad`` (from ``|g|² − 2 p·g``, one batched
        matrix product, never below float32) and only its distance is differentiated. ``gt`` is a
        target, so it gets no gradient."""
        # argmin_j |p − g_j|² = argmin_j (|g_j|² − 2 p·g_j): one batched product, in float32 or
        # wider even under autocast (bfloat16's resolution of that difference is coarser than the
        # millimetre distances it ranks)
        dtype = torch.promote_types(pred.dtype, torch.float32)
        with torch.no_grad(), torch.autocast(pred.device.type, enabled=False):
            p, g = pred.to(dtype), gt.to(dtype)
            nearest = torch.baddbmm(g.square().sum(-1)[:, None, :], p, g.transpose(1, 2), alpha=-2).argmin(-1)
        closest = gt.detach().gather(1, nearest[..., None].expand(-1, -1, 3))  # [M, P, 3]
        return _point_distance(pred, closest)


def _point_distance(a: Tensor, b: Tensor) -> Tensor:
    """``|a − b|`` over the last dimension, through ``sqrt(d² + 1e-12)``: finite gradient at d = 0."""
    return ((a - b).square().sum(-1) + 1e-12).sqrt()


#: DETR's name for the same thing.
SetCriterion = HungarianPoseLoss
