"""Evaluation results: the BOP results CSV, metrics JSON and per-class table, and the mean-pose floor.

For a checkpoint (or the mean-training-pose baseline) on one split, ``write_evaluation`` writes:

- ``OUT/predictions.csv``: BOP results format, one row per predicted object
  ``scene_id,im_id,obj_id,score,R,t,time`` (R row-major 9 numbers, t in mm, time in seconds
  per image); for each image, the highest-scoring query of every predicted class.
- ``OUT/metrics.json``: mean and per-class AUC of ADD-S, AUC of ADD(-S), ADD(-S) < 0.1 d.
- ``OUT/table.md``: the same as a markdown table (YCB-V style, symmetric objects starred).

The loop that produces an :class:`EvaluationResult` is :func:`evaluate_model`, here too;
matching and metrics are ``posehead.metrics``'.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from . import metrics
from .data import collate

__all__ = ["EvaluationResult", "MeanPoseBaseline", "evaluate_model", "write_evaluation"]


@dataclasses.dataclass
class EvaluationResult:
    """Per-instance errors and per-image predictions of one evaluation run."""

    split: str
    class_names: list
    symmetric: list
    rows: list  # metrics.ClassRow, classes present then "mean"
    labels: np.ndarray  # (T,) ground-truth class of each instance
    add_s: np.ndarray  # (T,) metres, inf = missed
    add_or_add_s: np.ndarray
    predictions: list  # dicts: scene_id, im_id, obj_id, score, R (3,3), t (3,) metres, time
    images: int
    seconds_per_image: float
    #: (T,) arrays of what the error is made of (``metrics.instance_errors``' keys
    #: ``add_or_add_s_true_rotation``, ``add_or_add_s_true_translation``, ``rotation_deg``,
    #: ``translation_xy``, ``translation_z``); empty when not computed.
    breakdown: dict = dataclasses.field(default_factory=dict)

    def summary(self) -> dict:
        mean = self.rows[-1] if self.rows else None
        found = np.isfinite(self.add_s)
        return {
            "auc_add_s": mean.auc_add_s if mean else math.nan,
            "auc_add_or_add_s": mean.auc_add_or_add_s if mean else math.nan,
            "accuracy_add_or_add_s_01d": mean.accuracy_add_or_add_s_01d if mean else math.nan,
            "instances": int(self.labels.size),
            "detected_fraction": float(found.mean()) if found.size else math.nan,
            "images": self.images,
            **self.breakdown_summary(),
        }

    def breakdown_summary(self) -> dict:
        """What the error is made of: the class-mean AUC of ADD(-S) with the true rotation or
        the true translation put in, the median rotation error of the non-symmetric classes
        (degrees) and the median translation error across / along the optical axis (mm), over
        the detected instances. Empty without :attr:`breakdown`."""
        b = self.breakdown
        if not b:
            return {}

        def class_mean_auc(errors: np.ndarray) -> float:
            classes = np.unique(self.labels)
            return (
                float(np.mean([metrics.auc(errors[self.labels == c]) for c in classes])) if classes.size else math.nan
            )

        def median(values: np.ndarray, scale: float = 1.0) -> float:
            v = values[np.isfinite(values)]
            return float(np.median(v) * scale) if v.size else math.nan

        return {
            "auc_add_or_add_s_true_rotation": class_mean_auc(b["add_or_add_s_true_rotation"]),
            "auc_add_or_add_s_true_translation": class_mean_auc(b["add_or_add_s_true_translation"]),
            "median_rotation_error_deg": median(b["rotation_deg"]),
            "median_translation_error_xy_mm": median(b["translation_xy"], 1000.0),
            "median_translation_error_z_mm": median(b["translation_z"], 1000.0),
        }

    def table(self) -> str:
        return metrics.format_markdown_table(self.rows)

    def breakdown_table(self) -> str:
        """:meth:`breakdown_summary` as a markdown table ("" without :attr:`breakdown`)."""
        b = self.breakdown_summary()
        if not b:
            return ""
        mean = self.rows[-1].auc_add_or_add_s if self.rows else math.nan
        return "\n".join(
            [
                "| what the error is made of | value |",
                "|:--|--:|",
                f"| AUC ADD(-S) as predicted | {100 * mean:.1f} |",
                f"| AUC ADD(-S) with the true rotation put in | {100 * b['auc_add_or_add_s_true_rotation']:.1f} |",
                f"| AUC ADD(-S) with the true translation put in | {100 * b['auc_add_or_add_s_true_translation']:.1f} |",
                f"| median rotation error, non-symmetric objects (°) | {b['median_rotation_error_deg']:.1f} |",
                f"| median translation error across / along the optical axis (mm) | "
                f"{b['median_translation_error_xy_mm']:.1f} / {b['median_translation_error_z_mm']:.1f} |",
            ]
        )

    def to_json(self) -> dict:
        return {
            "split": self.split,
            **self.summary(),
            "seconds_per_image": self.seconds_per_image,
            "per_class": [dataclasses.asdict(r) for r in self.rows],
        }


def write_evaluation(result: EvaluationResult, out_dir: str, extra: dict | None = None) -> dict[str, str]:
    """Write predictions.csv (BOP), metrics.json and table.md to ``out_dir``; returns their paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {
        k: os.path.join(out_dir, n)
        for k, n in (("csv", "predictions.csv"), ("json", "metrics.json"), ("table", "table.md"))
    }
    with open(paths["csv"], "w") as f:
        f.write("scene_id,im_id,obj_id,score,R,t,time\n")
        for p in result.predictions:
            R = " ".join(f"{v:.6f}" for v in p["R"].reshape(-1))
            t = " ".join(f"{v * 1000.0:.3f}" for v in p["t"])
            f.write(f"{p['scene_id']},{p['im_id']},{p['obj_id']},{p['score']:.6f},{R},{t},{p['time']:.6f}\n")
    with open(paths["json"], "w") as f:
        json.dump({**(extra or {}), **result.to_json()}, f, indent=1, default=float)
    with open(paths["table"], "w") as f:
        title = (extra or {}).get("title", f"split {result.split}")
        f.write(
            f"# {title}\n\n{result.table()}\n\nAUC over 0-10 cm; * = symmetric (ADD-S inside ADD(-S)); "
            f"{result.summary()['instances']} instances in {result.images} images.\n"
        )
        if result.breakdown:
            f.write(f"\n{result.breakdown_table()}\n")
    return paths


# ----------------------------------------------------------------------------- baseline


class MeanPoseBaseline(nn.Module):
    """Predicts the same thing for every image: one query per class with that class's mean
    training translation, its mean rotation (the chordal L2 mean, projected onto SO(3)), mean
    box and keypoints, and full confidence. The floor any learned model must clear. (A class
    absent from the training split gets the mean over all classes.)

    Output dict as the pose model's: ``pred_logits (B, C, C+1)``, ``pred_boxes (B, C, 4)``,
    ``pred_keypoints (B, C, 32, 2)``, ``pred_rotation (B, C, 3, 3)``, ``pred_translation (B, C, 3)``.
    """

    def __init__(self, translation, rotation, boxes, keypoints):
        super().__init__()
        C = translation.shape[0]
        logits = torch.full((C, C + 1), -10.0)
        logits[torch.arange(C), torch.arange(C)] = 10.0
        for name, value in (
            ("logits", logits),
            ("translation", translation),
            ("rotation", rotation),
            ("boxes", boxes),
            ("keypoints", keypoints),
        ):
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))

    @classmethod
    def fit(cls, dataset, num_classes: int) -> MeanPoseBaseline:
        """Statistics of the training annotations (no images are read)."""
        sums = {
            "t": torch.zeros(num_classes, 3, dtype=torch.float64),
            "R": torch.zeros(num_classes, 3, 3, dtype=torch.float64),
            "box": torch.zeros(num_classes, 4, dtype=torch.float64),
            "kp": torch.zeros(num_classes, 32, 2, dtype=torch.float64),
        }
        count = torch.zeros(num_classes, dtype=torch.float64)
        parts = dataset.datasets if hasattr(dataset, "datasets") else [dataset]
        for part in parts:
            for i in range(len(part)):
                _, t = part.annotations(i)
                lab = t["labels"]
                count.index_add_(0, lab, torch.ones(len(lab), dtype=torch.float64))
                sums["t"].index_add_(0, lab, t["translation"].double())
                sums["R"].index_add_(0, lab, t["rotation"].double())
                sums["box"].index_add_(0, lab, t["boxes"].double())
                sums["kp"].index_add_(0, lab, t["keypoints"].double())
        if count.sum() == 0:
            raise ValueError("the training split has no visible instances; the baseline needs some")
        mean = {}
        for k, v in sums.items():
            per_class = v / count.clamp_min(1).view(-1, *[1] * (v.dim() - 1))
            overall = v.sum(0) / count.sum()
            # a class the training split never shows gets the mean over all classes
            mean[k] = torch.where((count > 0).view(-1, *[1] * (v.dim() - 1)), per_class, overall)
        U, _, Vh = torch.linalg.svd(mean["R"])
        d = torch.sign(torch.linalg.det(U @ Vh))
        R = U @ torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)) @ Vh
        return cls(mean["t"], R, mean["box"], mean["kp"])

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> dict:
        B = images.shape[0]

        def rep(x):
            return x.unsqueeze(0).expand(B, *x.shape).contiguous()

        return {
            "pred_logits": rep(self.logits),
            "pred_boxes": rep(self.boxes),
            "pred_keypoints": rep(self.keypoints),
            "pred_rotation": rep(self.rotation),
            "pred_translation": rep(self.translation),
        }


def _loader(dataset, batch_size: int, workers: int):
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        num_workers=workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(0),
    )  # leaves the global RNG alone


_BREAKDOWN_KEYS = (
    "add_or_add_s_true_rotation",
    "add_or_add_s_true_translation",
    "rotation_deg",
    "translation_xy",
    "translation_z",
)


@torch.no_grad()
def evaluate_model(
    model: nn.Module,
    dataset,
    objects=None,
    *,
    device: torch.device | str = "cpu",
    batch_size: int = 8,
    amp: str = "auto",
    max_images: int | None = None,
    eval_points: int = 1000,
    score_threshold: float = 0.0,
    workers: int = 0,
    progress: bool = True,
) -> EvaluationResult:
    """Run ``model`` (``model(images, K)`` → the loss's output dict) on ``dataset`` (a
    ``BOPDataset``) and score it. ``objects`` defaults to ``dataset.objects``."""
    if max_images is not None and (isinstance(max_images, bool) or not isinstance(max_images, int) or max_images < 0):
        raise ValueError(f"max_images must be None or an int >= 0, got {max_images!r}")
    objects = objects if objects is not None else dataset.objects
    device = torch.device(device)
    amp_dtype = None
    if device.type == "cuda" and amp != "off":
        amp_dtype = torch.float16 if amp == "fp16" else torch.bfloat16
    points = objects.model_points(eval_points)
    symmetric = objects.symmetric
    subset = dataset if max_images is None or max_images >= len(dataset) else Subset(dataset, range(max_images))
    was_training = model.training
    model.eval()
    labels, add_s, add_or, predictions = [], [], [], []
    parts: dict[str, list[np.ndarray]] = {k: [] for k in _BREAKDOWN_KEYS}
    total_time = 0.0
    for images, K, targets in tqdm(
        _loader(subset, batch_size, workers), desc="evaluate", disable=not progress, leave=False, dynamic_ncols=True
    ):
        images, K = images.to(device), K.to(device)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = model(images, K)
        out = {k: out[k].float() for k in ("pred_logits", "pred_rotation", "pred_translation")}
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        per_image = (time.perf_counter() - t0) / len(images)
        total_time += per_image * len(images)
        errs = metrics.instance_errors(out, targets, points, symmetric, score_threshold)
        labels.append(errs["labels"].numpy())
        add_s.append(errs["add_s"].numpy())
        add_or.append(errs["add_or_add_s"].numpy())
        for k in _BREAKDOWN_KEYS:
            parts[k].append(errs[k].numpy())
        predictions += _top_per_class(out, targets, objects.obj_ids, per_image, score_threshold)
    if was_training:
        model.train()
    labels_np = np.concatenate(labels) if labels else np.zeros(0, np.int64)
    add_s_np = np.concatenate(add_s) if add_s else np.zeros(0)
    add_or_np = np.concatenate(add_or) if add_or else np.zeros(0)
    rows = metrics.per_class_table(labels_np, add_s_np, add_or_np, objects.diameters, objects.names, symmetric)
    n = len(subset)
    return EvaluationResult(
        getattr(dataset, "split", "?"),
        list(objects.names),
        symmetric.tolist(),
        rows,
        labels_np,
        add_s_np,
        add_or_np,
        predictions,
        n,
        total_time / max(n, 1),
        {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()},
    )


def _top_per_class(out: dict, targets: list, obj_ids: list, seconds: float, score_threshold: float) -> list:
    """For each image: the highest-scoring query of each predicted class (YCB-V: one instance per class)."""
    probs = out["pred_logits"].softmax(-1)[..., :-1]  # [B, N, C]
    scores, labels = probs.max(-1)
    rows = []
    for b, t in enumerate(targets):
        sc, lab = scores[b].cpu(), labels[b].cpu()
        for c in lab.unique().tolist():
            idx = torch.nonzero(lab == c).squeeze(-1)
            best = idx[sc[idx].argmax()]
            if sc[best] < score_threshold:
                continue
            rows.append(
                {
                    "scene_id": int(t["scene_id"]),
                    "im_id": int(t["im_id"]),
                    "obj_id": int(obj_ids[c]),
                    "score": float(sc[best]),
                    "R": out["pred_rotation"][b, best].cpu().double().numpy(),
                    "t": out["pred_translation"][b, best].cpu().double().numpy(),
                    "time": seconds,
                }
            )
    return rows
