"""Hungarian matching of predicted objects to ground-truth instances (DETR's convention).

The cost is computed batched, but only within each image: every image's ``N`` predictions
against its own targets, padded to the batch's largest ``n_i`` (``(B, N, max n_i)``, not DETR's
``(B·N, Σ n_i)``, which grows with the square of the batch: at batch 256 it was 3 million
pairs a decoder layer, and the whole of it was copied to the host). Each image's block is then
solved with :func:`scipy.optimize.linear_sum_assignment`.
Matching uses class and box only, as in YOLOPose; the pose terms enter the loss, not the cost.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from .geometry import box_cxcywh_to_xyxy, generalized_box_iou

__all__ = ["HungarianMatcher", "check_detection_outputs", "check_targets"]


def check_detection_outputs(outputs: Mapping[str, Tensor]) -> tuple[int, int, int]:
    """``outputs`` has ``pred_logits (B, N, C+1)`` and ``pred_boxes (B, N, 4)``; returns (B, N, C+1)."""
    for key in ("pred_logits", "pred_boxes"):
        if key not in outputs:
            raise ValueError(f"outputs must contain {key!r}; got keys {sorted(outputs)}")
    logits, boxes = outputs["pred_logits"], outputs["pred_boxes"]
    if logits.dim() != 3:
        raise ValueError(f"pred_logits must have shape (B, N, C+1), got {tuple(logits.shape)}")
    B, N, C1 = logits.shape
    if tuple(boxes.shape) != (B, N, 4):
        raise ValueError(f"pred_boxes must have shape (B, N, 4) = {(B, N, 4)}, got {tuple(boxes.shape)}")
    return B, N, C1


def check_targets(targets: Sequence[Mapping[str, Tensor]], batch_size: int, keys: Sequence[str]) -> None:
    """One dict per image with the given keys, each with the same leading ``n_i``."""
    if len(targets) != batch_size:
        raise ValueError(f"expected one target dict per image ({batch_size}), got {len(targets)}")
    trailing = {"labels": (), "boxes": (4,), "keypoints": (32, 2), "rotation": (3, 3), "translation": (3,)}
    for i, t in enumerate(targets):
        missing = [k for k in keys if k not in t]
        if missing:
            raise ValueError(f"targets[{i}] is missing {missing}; it has {sorted(t)}, needs {list(keys)}")
        n = t[keys[0]].shape[0] if t[keys[0]].dim() > 0 else -1
        for k in keys:
            want = (n, *trailing.get(k, tuple(t[k].shape[1:])))
            if tuple(t[k].shape) != want:
                layout = "(n_i" + "".join(f", {d}" for d in trailing.get(k, ())) + ")"
                raise ValueError(f"targets[{i}][{k!r}] must have shape {layout} = {want}, got {tuple(t[k].shape)}")


def check_weight(name: str, value: object) -> float:
    """``value`` as a float if it is a finite real number >= 0 (a cost or a loss weight), else
    ``ValueError`` naming it: a string or NaN reaching the cost matrix or the loss fails steps later
    without saying which setting it was, and a negative one silently inverts what is optimised."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


class HungarianMatcher(nn.Module):
    """One-to-one assignment between predictions and targets, per image.

    Cost = ``cost_class · (−p(target class)) + cost_bbox · L1(boxes) + cost_giou · (−GIoU)``,
    with boxes in normalised ``(cx, cy, w, h)``; the probability (not the log) is used for the
    class term, as in DETR, so that it is commensurate with the box terms.

    Args:
        cost_class, cost_bbox, cost_giou: weights of the three terms (DETR: 1, 5, 2).
    """

    def __init__(self, cost_class: float = 1.0, cost_bbox: float = 5.0, cost_giou: float = 2.0) -> None:
        super().__init__()
        cost_class, cost_bbox, cost_giou = (
            check_weight(name, v)
            for name, v in (("cost_class", cost_class), ("cost_bbox", cost_bbox), ("cost_giou", cost_giou))
        )
        if cost_class == 0 and cost_bbox == 0 and cost_giou == 0:
            raise ValueError(
                "all matcher costs are 0; at least one of cost_class, cost_bbox, cost_giou must be non-zero"
            )
        self.cost_class = cost_class
        self.cost_bbox = cost_bbox
        self.cost_giou = cost_giou

    @torch.no_grad()
    def forward(
        self, outputs: Mapping[str, Tensor], targets: Sequence[Mapping[str, Tensor]]
    ) -> list[tuple[Tensor, Tensor]]:
        """Match.

        Args:
            outputs: ``pred_logits (B, N, C+1)`` (last class = no object) and
                ``pred_boxes (B, N, 4)`` normalised cxcywh; other keys are ignored.
            targets: ``B`` dicts with ``labels (n_i,)`` int64 in ``[0, C)`` and
                ``boxes (n_i, 4)`` normalised cxcywh; ``n_i`` may be 0.

        Returns:
            ``B`` pairs ``(index_i, index_j)`` of int64 CPU tensors of length
            ``min(N, n_i)``: prediction ``index_i[k]`` is matched to target ``index_j[k]``
            (``index_i`` is sorted ascending).
        """
        B, N, _ = check_detection_outputs(outputs)
        check_targets(targets, B, ("labels", "boxes"))

        sizes = [len(t["boxes"]) for t in targets]
        empty = torch.empty(0, dtype=torch.int64)
        if sum(sizes) == 0:
            return [(empty, empty) for _ in range(B)]
        T = max(sizes)
        prob = outputs["pred_logits"].float().softmax(-1)  # [B, N, C+1]
        out_bbox = outputs["pred_boxes"].float()  # [B, N, 4]
        device = prob.device
        tgt_ids = torch.cat([t["labels"] for t in targets]).to(device).long()  # [sum n_i]
        tgt_bbox = torch.cat([t["boxes"] for t in targets]).to(out_bbox)  # [sum n_i, 4]
        # image b's k-th target goes to slot b*T + k; padded slots hold class 0 and a valid box,
        # and their columns are never read
        slots = torch.from_numpy(np.concatenate([np.arange(n) + b * T for b, n in enumerate(sizes)])).to(device)
        ids = torch.zeros(B * T, dtype=torch.int64, device=device).index_copy_(0, slots, tgt_ids).view(B, T)
        boxes = torch.full((B * T, 4), 0.5, device=device).index_copy_(0, slots, tgt_bbox).view(B, T, 4)

        cost_class = -prob.gather(2, ids[:, None, :].expand(B, N, T))  # [B, N, T]
        cost_bbox = torch.cdist(out_bbox, boxes, p=1)  # [B, N, T]
        cost_giou = -generalized_box_iou(box_cxcywh_to_xyxy(out_bbox), box_cxcywh_to_xyxy(boxes))
        C = (self.cost_bbox * cost_bbox + self.cost_class * cost_class + self.cost_giou * cost_giou).cpu()

        indices = [linear_sum_assignment(C[b, :, :n].numpy()) if n else (empty, empty) for b, n in enumerate(sizes)]
        return [(torch.as_tensor(i, dtype=torch.int64), torch.as_tensor(j, dtype=torch.int64)) for i, j in indices]

    def extra_repr(self) -> str:
        return f"cost_class={self.cost_class}, cost_bbox={self.cost_bbox}, cost_giou={self.cost_giou}"
