"""Pose metrics following the YCB-Video toolbox (``evaluate_poses_keyframe.m``, ``VOCap``).

* ADD: mean distance between model points under the ground-truth and the predicted pose.
* ADD-S: mean over ground-truth points of the distance to the *nearest* predicted point
  (the toolbox's ``adi``: ``knnsearch(pts_est, pts_gt)``).
* ADD(-S): ADD-S for symmetric classes, ADD otherwise.
* AUC: area under the accuracy–threshold curve on ``[0, 0.1 m]``, normalised to ``[0, 1]``,
  computed exactly like the toolbox's ``VOCap`` (errors above the threshold and missing
  detections, ``inf``, count as failures).
* accuracy at 10 % of the object diameter (``error < 0.1·d``, the LINEMOD/BOP convention).

Evaluation matches predictions to ground truth the YCB-V way: every object class occurs at
most once per image, so each ground-truth instance takes the highest-scoring prediction of
its class (:func:`match_by_class`); a ground truth with no prediction of its class is a
missing detection with error ``inf``.

The distance functions are batched over any leading dims and chunked, so thousands of
instances × ~2600 model points run as a few large ``torch.cdist`` calls.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import cast

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "ClassRow",
    "accuracy_within_diameter",
    "add",
    "add_or_add_s",
    "add_s",
    "auc",
    "format_markdown_table",
    "instance_errors",
    "match_by_class",
    "per_class_table",
    "rotation_error_deg",
]

#: Elements of one chunk's ``(c, P, P)`` distance matrix (64 MiB in float32).
_CHUNK_ELEMENTS = 1 << 24


def _flatten_pose_inputs(
    R_gt: Tensor, t_gt: Tensor, R_pred: Tensor, t_pred: Tensor, points: Tensor
) -> tuple[tuple[int, ...], Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Check shapes, broadcast to the leading dims ``...`` and flatten them to ``M``."""
    for name, t, tail in (
        ("R_gt", R_gt, (3, 3)),
        ("R_pred", R_pred, (3, 3)),
        ("t_gt", t_gt, (3,)),
        ("t_pred", t_pred, (3,)),
    ):
        if not isinstance(t, Tensor) or tuple(t.shape[t.dim() - len(tail) :]) != tail or t.dim() < len(tail):
            layout = "(..., 3, 3)" if len(tail) == 2 else "(..., 3)"
            shape = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"{name} must have shape {layout}, got {shape}")
    if not isinstance(points, Tensor) or points.dim() < 2 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points must have shape (P, 3) or (..., P, 3), got {shape}")
    if points.shape[-2] == 0:
        raise ValueError(f"points must hold at least one point (P >= 1), got shape {tuple(points.shape)}")
    try:
        lead = torch.broadcast_shapes(
            R_gt.shape[:-2], R_pred.shape[:-2], t_gt.shape[:-1], t_pred.shape[:-1], points.shape[:-2]
        )
    except RuntimeError as exc:
        raise ValueError(
            "leading dims do not broadcast: "
            f"R_gt {tuple(R_gt.shape)}, t_gt {tuple(t_gt.shape)}, R_pred {tuple(R_pred.shape)}, "
            f"t_pred {tuple(t_pred.shape)}, points {tuple(points.shape)}"
        ) from exc
    dtype = torch.promote_types(torch.promote_types(R_gt.dtype, R_pred.dtype), points.dtype)
    P = points.shape[-2]
    R_gt = R_gt.to(dtype).expand(*lead, 3, 3).reshape(-1, 3, 3)
    R_pred = R_pred.to(dtype).expand(*lead, 3, 3).reshape(-1, 3, 3)
    t_gt = t_gt.to(dtype).expand(*lead, 3).reshape(-1, 3)
    t_pred = t_pred.to(dtype).expand(*lead, 3).reshape(-1, 3)
    points = points.to(dtype).expand(*lead, P, 3).reshape(-1, P, 3)  # a view when shared
    return tuple(lead), R_gt, t_gt, R_pred, t_pred, points


@torch.no_grad()
def add(R_gt: Tensor, t_gt: Tensor, R_pred: Tensor, t_pred: Tensor, points: Tensor) -> Tensor:
    """ADD error in the unit of ``points``/``t`` (metres).

    Args:
        R_gt, R_pred: ``(..., 3, 3)``; t_gt, t_pred: ``(..., 3)``;
        points: model points ``(P, 3)`` shared by all, or ``(..., P, 3)`` per instance.
            Leading dims broadcast.

    Returns:
        ``(...)``: mean over points of ``|(R_gt x + t_gt) − (R_pred x + t_pred)|``.
    """
    lead, R_gt, t_gt, R_pred, t_pred, points = _flatten_pose_inputs(R_gt, t_gt, R_pred, t_pred, points)
    M, P = points.shape[:2]
    out = points.new_empty(M)
    chunk = max(1, _CHUNK_ELEMENTS // max(P * 3, 1))
    dR = R_pred - R_gt  # the difference of the transforms, so no cancellation of large t
    dt = t_pred - t_gt
    for s in range(0, M, chunk):
        e = slice(s, s + chunk)
        diff = points[e] @ dR[e].transpose(-1, -2) + dt[e].unsqueeze(-2)  # [c, P, 3]
        out[e] = diff.norm(dim=-1).mean(-1)
    return out.reshape(lead)


@torch.no_grad()
def rotation_error_deg(R_gt: Tensor, R_pred: Tensor) -> Tensor:
    """Geodesic angle ``(...)`` in degrees between rotations ``(..., 3, 3)``: ``arccos((tr(R_gtᵀ R_pred) − 1) / 2)``.

    The angle ignores symmetries: for a symmetric object it is an upper bound of the error that
    matters, so :func:`instance_errors` reports it for non-symmetric classes only.
    """
    if R_gt.shape[-2:] != (3, 3) or R_pred.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be (..., 3, 3), got {tuple(R_gt.shape)} and {tuple(R_pred.shape)}")
    cos = ((R_gt.transpose(-1, -2) @ R_pred).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))


@torch.no_grad()
def add_s(R_gt: Tensor, t_gt: Tensor, R_pred: Tensor, t_pred: Tensor, points: Tensor) -> Tensor:
    """ADD-S error: mean over ground-truth points of the distance to the nearest predicted point.

    Same arguments and result shape as :func:`add`. The distances are computed in the
    ground-truth model frame (both point sets moved by ``(R_gt, t_gt)⁻¹``, which preserves
    distances) so that the large camera-frame translation does not cost float precision.
    """
    lead, R_gt, t_gt, R_pred, t_pred, points = _flatten_pose_inputs(R_gt, t_gt, R_pred, t_pred, points)
    M, P = points.shape[:2]
    out = points.new_empty(M)
    R_rel = R_gt.transpose(-1, -2) @ R_pred  # [M, 3, 3]
    t_rel = ((t_pred - t_gt).unsqueeze(-2) @ R_gt).squeeze(-2)  # R_gt^T (t_pred - t_gt)
    chunk = max(1, _CHUNK_ELEMENTS // max(P * P, 1))
    for s in range(0, M, chunk):
        e = slice(s, s + chunk)
        gt = points[e]  # [c, P, 3]
        pred = gt @ R_rel[e].transpose(-1, -2) + t_rel[e].unsqueeze(-2)  # [c, P, 3]
        out[e] = torch.cdist(gt, pred).amin(-1).mean(-1)  # nearest predicted point per gt point
    return out.reshape(lead)


@torch.no_grad()
def add_or_add_s(
    R_gt: Tensor, t_gt: Tensor, R_pred: Tensor, t_pred: Tensor, points: Tensor, symmetric: Tensor | bool
) -> Tensor:
    """ADD(-S): :func:`add_s` where ``symmetric`` (bool or bool ``(...)``), :func:`add` elsewhere.

    ADD-S is computed only for the symmetric instances.
    """
    lead, R_gt_f, t_gt_f, R_pred_f, t_pred_f, points_f = _flatten_pose_inputs(R_gt, t_gt, R_pred, t_pred, points)
    sym = torch.as_tensor(symmetric, dtype=torch.bool, device=R_gt_f.device)
    try:
        sym = sym.expand(lead).reshape(-1)
    except RuntimeError as exc:
        raise ValueError(f"symmetric must be a bool or broadcast to {lead}, got shape {tuple(sym.shape)}") from exc
    out = add(R_gt_f, t_gt_f, R_pred_f, t_pred_f, points_f)
    if bool(sym.any()):
        out[sym] = add_s(R_gt_f[sym], t_gt_f[sym], R_pred_f[sym], t_pred_f[sym], points_f[sym])
    return out.reshape(lead)


# --------------------------------------------------------------------------- summaries


def _errors_numpy(errors: Tensor | np.ndarray | Sequence[float]) -> np.ndarray:
    if isinstance(errors, Tensor):
        errors = errors.detach().cpu().double().numpy()
    if errors is None:
        raise TypeError("errors must be a tensor, an array or a sequence of distances, got None")
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if (e < 0).any():  # distances: a negative one is a bug upstream, and would score above 1
        raise ValueError(f"errors are distances and must be >= 0, got {e[e < 0][:3].tolist()} among them")
    return np.where(np.isnan(e), np.inf, e)  # a NaN error is a failure, like a missing one


def auc(errors: Tensor | np.ndarray | Sequence[float], max_threshold: float = 0.1) -> float:
    """Area under the accuracy–threshold curve on ``[0, max_threshold]``, in ``[0, 1]``.

    Exactly the YCB-Video toolbox's ``VOCap``: errors above ``max_threshold`` (and ``inf``
    for missing detections, ``nan``) are failures; the finite errors ``d_1 ≤ … ≤ d_k`` of
    ``n`` in all give accuracies ``i/n``, and the area is
    ``Σ (d_i − d_{i−1})·i/n + (max_threshold − d_k)·k/n``, divided by ``max_threshold``.
    (This right-endpoint sum exceeds the exact integral of the step curve by ``d_k/n``
    before normalising; negligible for real test sets, kept for comparability.)

    Returns ``nan`` for an empty list.
    """
    if not 0 < max_threshold < math.inf:
        raise ValueError(f"max_threshold must be a finite number > 0, got {max_threshold!r}")
    e = _errors_numpy(errors)
    n = e.size
    if n == 0:
        return math.nan
    e = np.where(e > max_threshold, np.inf, e)
    d = np.sort(e)
    accuracy = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    rec, prec = d[finite], accuracy[finite]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate(([0.0], rec, [max_threshold]))
    mpre = np.concatenate(([0.0], prec, [prec[-1]]))
    mpre = np.maximum.accumulate(mpre)
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold)


def accuracy_within_diameter(
    errors: Tensor | np.ndarray | Sequence[float],
    diameters: Tensor | np.ndarray | Sequence[float] | float,
    fraction: float = 0.1,
) -> float:
    """Fraction of instances with ``error < fraction · diameter`` (``inf`` fails); ``nan`` if none.

    ``diameters`` is one value or one per error (``(M,)``), in the unit of the errors.
    """
    e = _errors_numpy(errors)
    d = np.broadcast_to(
        _errors_numpy(cast("Tensor | np.ndarray | Sequence[float]", diameters))
        if not np.isscalar(diameters)
        else np.float64(cast(float, diameters)),
        e.shape,
    )
    if e.size == 0:
        return math.nan
    return float(np.mean(e < fraction * d))


@dataclasses.dataclass(frozen=True)
class ClassRow:
    """One row of :func:`per_class_table`; scores are fractions in ``[0, 1]``."""

    name: str
    auc_add_s: float
    auc_add_or_add_s: float
    accuracy_add_or_add_s_01d: float
    count: int


def per_class_table(
    labels: Tensor | np.ndarray | Sequence[int],
    add_s_errors: Tensor | np.ndarray | Sequence[float],
    add_or_add_s_errors: Tensor | np.ndarray | Sequence[float],
    diameters: Tensor | np.ndarray | Sequence[float],
    class_names: Sequence[str] | None = None,
    symmetric: Tensor | np.ndarray | Sequence[bool] | None = None,
    max_threshold: float = 0.1,
) -> list[ClassRow]:
    """Per-class AUC of ADD-S, AUC of ADD(-S) and ADD(-S) accuracy at 0.1·diameter, plus the mean.

    Args:
        labels: ``(M,)`` class of each ground-truth instance of the test set.
        add_s_errors, add_or_add_s_errors: ``(M,)`` errors in metres (``inf`` = missing).
        diameters: ``(C,)`` model diameters in metres.
        class_names: ``C`` names (default ``"class {i}"``); symmetric ones get a ``*`` when
            ``symmetric`` ``(C,)`` is given, as in the YCB-V tables.
        max_threshold: the AUC range, 0.1 m.

    Returns:
        One :class:`ClassRow` per class present in ``labels`` (ascending id), then a row
        ``"mean"``: the average over those classes (the papers' "Mean" row), ``count`` the total.
    """
    lab = np.asarray(labels.detach().cpu() if isinstance(labels, Tensor) else labels, dtype=np.int64).reshape(-1)
    e_s, e_a = _errors_numpy(add_s_errors), _errors_numpy(add_or_add_s_errors)
    diam = _errors_numpy(diameters)
    if not (lab.shape == e_s.shape == e_a.shape):
        raise ValueError(
            f"labels, add_s_errors, add_or_add_s_errors must all have shape (M,), got "
            f"{lab.shape}, {e_s.shape}, {e_a.shape}"
        )
    C = diam.size
    if lab.size and (lab.min() < 0 or lab.max() >= C):
        raise ValueError(f"labels must be in [0, {C}) (one diameter per class), got range [{lab.min()}, {lab.max()}]")
    names = list(class_names) if class_names is not None else [f"class {i}" for i in range(C)]
    if len(names) != C:
        raise ValueError(f"class_names must have {C} entries (one per diameter), got {len(names)}")
    if symmetric is not None:
        sym = np.asarray(symmetric.detach().cpu() if isinstance(symmetric, Tensor) else symmetric, dtype=bool)
        if sym.shape != (C,):
            raise ValueError(f"symmetric must have {C} entries (one per diameter), got shape {sym.shape}")
        names = [n + "*" if s else n for n, s in zip(names, sym)]
    rows = []
    for c in np.unique(lab):
        m = lab == c
        rows.append(
            ClassRow(
                name=names[c],
                auc_add_s=auc(e_s[m], max_threshold),
                auc_add_or_add_s=auc(e_a[m], max_threshold),
                accuracy_add_or_add_s_01d=accuracy_within_diameter(e_a[m], diam[c]),
                count=int(m.sum()),
            )
        )
    if rows:
        rows.append(
            ClassRow(
                name="mean",
                auc_add_s=float(np.mean([r.auc_add_s for r in rows])),
                auc_add_or_add_s=float(np.mean([r.auc_add_or_add_s for r in rows])),
                accuracy_add_or_add_s_01d=float(np.mean([r.accuracy_add_or_add_s_01d for r in rows])),
                count=int(sum(r.count for r in rows)),
            )
        )
    return rows


def format_markdown_table(rows: Sequence[ClassRow], percent: bool = True, digits: int = 1) -> str:
    """A markdown table of :func:`per_class_table` rows (scores ×100 when ``percent``)."""
    scale = 100.0 if percent else 1.0
    lines = [
        "| Object | AUC ADD-S | AUC ADD(-S) | ADD(-S) < 0.1d | Instances |",
        "|:--|--:|--:|--:|--:|",
    ]
    for r in rows:
        name = f"**{r.name}**" if r.name == "mean" else r.name
        vals = (r.auc_add_s, r.auc_add_or_add_s, r.accuracy_add_or_add_s_01d)
        lines.append(f"| {name} | " + " | ".join(f"{v * scale:.{digits}f}" for v in vals) + f" | {r.count} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- evaluation matching


def match_by_class(pred_labels: Tensor, pred_scores: Tensor, gt_labels: Tensor) -> Tensor:
    """YCB-V evaluation matching for one image.

    Each ground-truth instance takes the highest-scoring prediction of its class. YCB-V has
    at most one instance per class per image; if a class repeats, its instances (in order)
    take that class's predictions in descending score, so no prediction is used twice.

    Args:
        pred_labels: ``(N,)`` predicted class per query; pred_scores: ``(N,)``.
        gt_labels: ``(n,)`` ground-truth classes.

    Returns:
        ``(n,)`` int64: index of the matched prediction, or ``-1`` (missing detection).
    """
    if pred_labels.shape != pred_scores.shape or pred_labels.dim() != 1:
        raise ValueError(
            f"pred_labels and pred_scores must both have shape (N,), got {tuple(pred_labels.shape)} and {tuple(pred_scores.shape)}"
        )
    if gt_labels.dim() != 1:
        raise ValueError(f"gt_labels must have shape (n,), got {tuple(gt_labels.shape)}")
    pl, ps, gl = pred_labels.cpu(), pred_scores.detach().cpu().double(), gt_labels.cpu()
    order = torch.argsort(ps, descending=True, stable=True)
    out = torch.full((len(gl),), -1, dtype=torch.int64)
    taken: dict[int, int] = {}  # class → how many of its predictions are used
    for j, c in enumerate(gl.tolist()):
        of_class = order[pl[order] == c]
        k = taken.get(c, 0)
        if k < len(of_class):
            out[j] = of_class[k]
            taken[c] = k + 1
    return out


@torch.no_grad()
def instance_errors(
    outputs: Mapping[str, Tensor],
    targets: Sequence[Mapping[str, Tensor]],
    model_points: Tensor,
    symmetric: Tensor | Sequence[bool],
    score_threshold: float = 0.0,
) -> dict[str, Tensor]:
    """Pose errors of every ground-truth instance of a batch, for the per-class table.

    Args:
        outputs: the model's ``pred_logits (B, N, C+1)``, ``pred_rotation (B, N, 3, 3)``,
            ``pred_translation (B, N, 3)``. Each query's score and label are the max and
            argmax of the softmax over the ``C`` object classes (DETR's post-processing).
        targets: ``B`` dicts with ``labels (n_i,)``, ``rotation (n_i, 3, 3)``, ``translation (n_i, 3)``.
        model_points: ``(C, P, 3)`` evaluation points per class, metres.
        symmetric: ``(C,)`` bool.
        score_threshold: predictions scoring below it are dropped before matching.

    Returns:
        CPU tensors over the ``T = Σ n_i`` instances: ``labels (T,)``, ``image (T,)`` (index in
        the batch), ``score (T,)`` (``nan`` if missing), ``add``, ``add_s``, ``add_or_add_s``
        ``(T,)`` in metres, ``inf`` for a missing detection. And what the error is made of:
        ``add_or_add_s_true_rotation`` / ``add_or_add_s_true_translation`` ``(T,)``, the
        ADD(-S) of the prediction with its rotation / its translation replaced by the ground
        truth's (``inf`` if missing); ``rotation_deg (T,)``, the geodesic rotation error of
        non-symmetric classes (``nan`` for symmetric ones and missing detections);
        ``translation_xy`` and ``translation_z`` ``(T,)``, the camera-frame translation error
        across and along the optical axis, metres (``nan`` if missing).
    """
    logits = outputs["pred_logits"]
    scores, labels = logits.float().softmax(-1)[..., :-1].max(-1)  # [B, N]
    R_all, t_all = outputs["pred_rotation"], outputs["pred_translation"]
    model_points = torch.as_tensor(model_points)
    symmetric = torch.as_tensor(symmetric, dtype=torch.bool)
    if len(targets) != logits.shape[0]:
        raise ValueError(f"expected one target dict per image ({logits.shape[0]}), got {len(targets)}")
    C = logits.shape[-1] - 1
    if model_points.dim() != 3 or model_points.shape[0] != C or model_points.shape[2] != 3:
        raise ValueError(
            f"model_points must have shape (C, P, 3) = ({C}, P, 3) for pred_logits' C + 1 = {C + 1} classes, "
            f"got {tuple(model_points.shape)}"
        )
    if tuple(symmetric.shape) != (C,):
        raise ValueError(f"symmetric must have shape (C,) = ({C},), got {tuple(symmetric.shape)}")
    inf_keys = ("add", "add_s", "add_or_add_s", "add_or_add_s_true_rotation", "add_or_add_s_true_translation")
    nan_keys = ("rotation_deg", "translation_xy", "translation_z")
    rows: dict[str, list[Tensor]] = {k: [] for k in ("labels", "image", "score", *inf_keys, *nan_keys)}
    for b, t in enumerate(targets):
        gl = t["labels"].cpu().long()
        n = len(gl)
        if n and (int(gl.min()) < 0 or int(gl.max()) >= C):
            raise ValueError(f"targets[{b}]['labels'] must be class ids in [0, {C}), got {gl.tolist()}")
        for key, tail in (("rotation", (3, 3)), ("translation", (3,))):
            if tuple(t[key].shape) != (n, *tail):
                layout = ", ".join(("n", *map(str, tail)))
                raise ValueError(
                    f"targets[{b}][{key!r}] must have shape ({layout}) = {(n, *tail)}, got {tuple(t[key].shape)}"
                )
        keep = scores[b] >= score_threshold
        kept = torch.nonzero(keep.cpu()).squeeze(-1)
        match = match_by_class(labels[b].cpu()[kept], scores[b].cpu()[kept], gl)
        found = match >= 0
        idx = kept[match.clamp_min(0)] if len(kept) else torch.zeros_like(match)  # nothing kept: all missing
        errs = {k: torch.full((n,), math.inf, dtype=torch.float64) for k in inf_keys}
        errs.update({k: torch.full((n,), math.nan, dtype=torch.float64) for k in nan_keys})
        if bool(found.any()):
            # distances on the predictions' device, in their precision (at least float32)
            dev, dt = R_all.device, torch.promote_types(R_all.dtype, torch.float32)
            f, i = found.to(dev), idx[found].to(dev)
            args = (
                t["rotation"].to(dev, dt)[f],
                t["translation"].to(dev, dt)[f],
                R_all[b].to(dt)[i],
                t_all[b].to(dt)[i],
                model_points.to(dev, dt)[gl[found].to(dev)],  # [n_f, P, 3]
            )
            sym_f = symmetric[gl[found]]
            R_gt, t_gt, R_p, t_p, pts = args
            a, s = add(*args).cpu().double(), add_s(*args).cpu().double()
            errs["add"][found], errs["add_s"][found] = a, s
            errs["add_or_add_s"][found] = torch.where(sym_f, s, a)
            for key, (R_use, t_use) in (
                ("add_or_add_s_true_rotation", (R_gt, t_p)),
                ("add_or_add_s_true_translation", (R_p, t_gt)),
            ):
                a, s = (
                    add(R_gt, t_gt, R_use, t_use, pts).cpu().double(),
                    add_s(R_gt, t_gt, R_use, t_use, pts).cpu().double(),
                )
                errs[key][found] = torch.where(sym_f, s, a)
            angle = rotation_error_deg(R_gt, R_p).cpu().double()
            errs["rotation_deg"][found] = torch.where(sym_f, torch.full_like(angle, math.nan), angle)
            t_err = (t_p - t_gt).cpu().double()
            errs["translation_xy"][found] = t_err[:, :2].norm(dim=-1)
            errs["translation_z"][found] = t_err[:, 2].abs()
        score = torch.full((n,), math.nan, dtype=torch.float64)
        score[found] = scores[b].cpu().double()[idx[found]]
        rows["labels"].append(gl)
        rows["image"].append(torch.full((n,), b, dtype=torch.int64))
        rows["score"].append(score)
        for k, v in errs.items():
            rows[k].append(v)
    return {k: torch.cat(v) if v else torch.empty(0) for k, v in rows.items()}
