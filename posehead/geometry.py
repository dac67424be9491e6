"""Pure geometry for the pose head: rotations, boxes, box keypoints, camera projection.

Every function works over any leading dims (written ``...``) and is differentiable; shapes are
in the docstrings and in ``# [...]`` comments. Nothing here reads tensor values on the host,
so it can run on the GPU without synchronising.

Conventions:

* rotations act on column vectors: ``x_cam = R @ x_model + t``;
* the 6D rotation representation (Zhou et al., CVPR 2019) is the first two *columns* of
  ``R``, concatenated: ``[R[:, 0], R[:, 1]]``;
* boxes are ``(cx, cy, w, h)`` or ``(x0, y0, x1, y1)``, in any consistent unit;
* pixel coordinates are ``(u, v)`` = (column, row); ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "BOX_EDGES",
    "CROSS_RATIO_TARGET",
    "EDGE_KEYPOINT_INDICES",
    "NUM_BOX_KEYPOINTS",
    "backproject",
    "box_area",
    "box_corners",
    "box_cxcywh_to_xyxy",
    "box_iou",
    "box_keypoints",
    "box_keypoints_from_corners",
    "box_xyxy_to_cxcywh",
    "cross_ratio",
    "elementwise_generalized_box_iou",
    "generalized_box_iou",
    "matrix_to_rot6d",
    "project",
    "rot6d_to_matrix",
    "transform_points",
]

# --------------------------------------------------------------------------- rotations


def _check_last_dims(name: str, t: Tensor, dims: tuple[int, ...], layout: str) -> None:
    if not isinstance(t, Tensor):
        raise ValueError(f"{name} must be a tensor of shape {layout}, got {type(t).__name__}")
    if t.dim() < len(dims) or tuple(t.shape[t.dim() - len(dims) :]) != dims:
        raise ValueError(f"{name} must have shape {layout}, got {tuple(t.shape)}")


def rot6d_to_matrix(x: Tensor, eps: float = 1e-8) -> Tensor:
    """6D representation ``(..., 6)`` → rotation matrix ``(..., 3, 3)`` by Gram–Schmidt.

    ``x = [a1, a2]`` holds two 3-vectors; ``b1 = a1/|a1|``, ``b2`` = the part of ``a2``
    orthogonal to ``b1``, normalised, ``b3 = b1 × b2``; ``R = [b1 b2 b3]`` as *columns*, so
    ``matrix_to_rot6d(rot6d_to_matrix(x))`` returns the normalised input and
    ``rot6d_to_matrix(matrix_to_rot6d(R)) == R`` for any rotation ``R``. Norms are clamped
    at ``eps`` so a degenerate input (``a1 ≈ 0`` or ``a2 ∥ a1``) gives a finite, but not
    orthonormal, matrix instead of NaN.
    """
    _check_last_dims("x", x, (6,), "(..., 6)")
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(eps)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)  # [..., 3 (row), 3 (column)]


def matrix_to_rot6d(R: Tensor) -> Tensor:
    """Rotation matrix ``(..., 3, 3)`` → 6D representation ``(..., 6)`` (first two columns)."""
    _check_last_dims("R", R, (3, 3), "(..., 3, 3)")
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def transform_points(points: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """``R @ p + t`` for points ``(..., P, 3)``, ``R (..., 3, 3)``, ``t (..., 3)`` → ``(..., P, 3)``.

    Leading dims broadcast, so one model's points ``(P, 3)`` can take a batch of poses.
    """
    _check_last_dims("points", points, (3,), "(..., P, 3)")
    _check_last_dims("R", R, (3, 3), "(..., 3, 3)")
    _check_last_dims("t", t, (3,), "(..., 3)")
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


# --------------------------------------------------------------------------- boxes (DETR box_ops)


def box_cxcywh_to_xyxy(x: Tensor) -> Tensor:
    """``(..., 4)`` (cx, cy, w, h) → ``(..., 4)`` (x0, y0, x1, y1)."""
    _check_last_dims("boxes", x, (4,), "(..., 4)")
    cx, cy, w, h = x.unbind(-1)
    return torch.stack((cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), dim=-1)


def box_xyxy_to_cxcywh(x: Tensor) -> Tensor:
    """``(..., 4)`` (x0, y0, x1, y1) → ``(..., 4)`` (cx, cy, w, h)."""
    _check_last_dims("boxes", x, (4,), "(..., 4)")
    x0, y0, x1, y1 = x.unbind(-1)
    return torch.stack(((x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0), dim=-1)


def box_area(boxes: Tensor) -> Tensor:
    """Area of ``(..., 4)`` xyxy boxes → ``(...)``."""
    return (boxes[..., 2] - boxes[..., 0]) * (boxes[..., 3] - boxes[..., 1])


def box_iou(boxes1: Tensor, boxes2: Tensor) -> tuple[Tensor, Tensor]:
    """Pairwise IoU of xyxy boxes ``(..., N, 4)`` and ``(..., M, 4)`` → (iou, union), each ``(..., N, M)``."""
    _check_last_dims("boxes1", boxes1, (4,), "(..., N, 4)")
    _check_last_dims("boxes2", boxes2, (4,), "(..., M, 4)")
    area1 = box_area(boxes1)  # [..., N]
    area2 = box_area(boxes2)  # [..., M]
    lt = torch.maximum(boxes1[..., :, None, :2], boxes2[..., None, :, :2])  # [..., N, M, 2]
    rb = torch.minimum(boxes1[..., :, None, 2:], boxes2[..., None, :, 2:])  # [..., N, M, 2]
    wh = (rb - lt).clamp(min=0)  # [..., N, M, 2]
    inter = wh[..., 0] * wh[..., 1]  # [..., N, M]
    union = area1[..., :, None] + area2[..., None, :] - inter
    return inter / union, union


def generalized_box_iou(boxes1: Tensor, boxes2: Tensor) -> Tensor:
    """Pairwise generalized IoU (Rezatofighi et al.) of xyxy boxes → ``(..., N, M)``.

    ``boxes1 (..., N, 4)``, ``boxes2 (..., M, 4)``; in [-1, 1], 1 only for identical boxes.
    Degenerate boxes (x1 < x0) give inf/nan, as in DETR; the values are not checked here so
    that no GPU sync happens (the matcher and loss see finite, sigmoid-produced boxes).
    """
    iou, union = box_iou(boxes1, boxes2)
    lt = torch.minimum(boxes1[..., :, None, :2], boxes2[..., None, :, :2])
    rb = torch.maximum(boxes1[..., :, None, 2:], boxes2[..., None, :, 2:])
    wh = (rb - lt).clamp(min=0)  # [..., N, M, 2]
    area = wh[..., 0] * wh[..., 1]  # smallest enclosing box
    return iou - (area - union) / area


def elementwise_generalized_box_iou(boxes1: Tensor, boxes2: Tensor) -> Tensor:
    """GIoU of matched pairs of xyxy boxes ``(..., 4)`` and ``(..., 4)`` → ``(...)``.

    Equal to the diagonal of :func:`generalized_box_iou` without the ``N×M`` work.
    """
    _check_last_dims("boxes1", boxes1, (4,), "(..., 4)")
    _check_last_dims("boxes2", boxes2, (4,), "(..., 4)")
    lt = torch.maximum(boxes1[..., :2], boxes2[..., :2])
    rb = torch.minimum(boxes1[..., 2:], boxes2[..., 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = box_area(boxes1) + box_area(boxes2) - inter
    lt_c = torch.minimum(boxes1[..., :2], boxes2[..., :2])
    rb_c = torch.maximum(boxes1[..., 2:], boxes2[..., 2:])
    wh_c = (rb_c - lt_c).clamp(min=0)
    area_c = wh_c[..., 0] * wh_c[..., 1]
    return inter / union - (area_c - union) / area_c


# --------------------------------------------------------------------------- box keypoints
#
# Corner ``i`` of the axis-aligned 3D box has coordinate x = max if bit 2 of i is set
# (else min), y from bit 1, z from bit 0:
#     0 (-,-,-)  1 (-,-,+)  2 (-,+,-)  3 (-,+,+)  4 (+,-,-)  5 (+,-,+)  6 (+,+,-)  7 (+,+,+)
# The 12 edges join corners that differ in one bit: four along x, four along y, four along z.
# Keypoints 0-7 are the corners; edge e = (a, b) adds keypoint 8 + 2e at a + (b - a)/3 and
# 9 + 2e at a + 2(b - a)/3, so (a, 8+2e, 9+2e, b) are four collinear points in order.

NUM_BOX_KEYPOINTS = 32

BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 4), (1, 5), (2, 6), (3, 7),  # along x
    (0, 2), (1, 3), (4, 6), (5, 7),  # along y
    (0, 1), (2, 3), (4, 5), (6, 7),  # along z
)  # fmt: skip

#: ``(12, 4)`` keypoint indices of each edge's collinear points, in order along the edge.
EDGE_KEYPOINT_INDICES: tuple[tuple[int, int, int, int], ...] = tuple(
    (a, 8 + 2 * e, 9 + 2 * e, b) for e, (a, b) in enumerate(BOX_EDGES)
)

#: Cross-ratio of the points at 0, 1/3, 2/3, 1 along a line; projective maps preserve it.
CROSS_RATIO_TARGET = 4.0 / 3.0


def box_corners(bbox_min: Tensor, bbox_max: Tensor) -> Tensor:
    """The 8 corners ``(..., 8, 3)`` of the axis-aligned box ``[bbox_min, bbox_max]`` (each ``(..., 3)``).

    Corner order: see the comment above :data:`BOX_EDGES` (bits of the index pick max for x, y, z).
    """
    _check_last_dims("bbox_min", bbox_min, (3,), "(..., 3)")
    _check_last_dims("bbox_max", bbox_max, (3,), "(..., 3)")
    bits = torch.tensor(
        [[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)],
        dtype=torch.bool,
        device=bbox_min.device,
    )  # [8, 3]
    return torch.where(bits, bbox_max.unsqueeze(-2), bbox_min.unsqueeze(-2))


def box_keypoints_from_corners(corners: Tensor) -> Tensor:
    """32 keypoints ``(..., 32, 3)`` from 8 corners ``(..., 8, 3)`` in the :data:`BOX_EDGES` order.

    Works on any point dimension (3D model corners or 2D projected ones): the 24 edge points
    are affine combinations of corners, so projecting afterwards only equals projecting first
    in 3D — use :func:`box_keypoints` on the 3D box and then :func:`project`.
    """
    if not isinstance(corners, Tensor) or corners.dim() < 2 or corners.shape[-2] != 8:
        shape = tuple(corners.shape) if isinstance(corners, Tensor) else type(corners).__name__
        raise ValueError(f"corners must have shape (..., 8, D), got {shape}")
    a = corners[..., [e[0] for e in BOX_EDGES], :]  # [..., 12, D]
    b = corners[..., [e[1] for e in BOX_EDGES], :]  # [..., 12, D]
    third = a + (b - a) / 3
    two_thirds = a + 2 * (b - a) / 3
    edge_points = torch.stack((third, two_thirds), dim=-2).flatten(-3, -2)  # [..., 24, D]
    return torch.cat((corners, edge_points), dim=-2)


def box_keypoints(bbox_min: Tensor, bbox_max: Tensor) -> Tensor:
    """32 keypoints ``(..., 32, 3)`` of the 3D box ``[bbox_min, bbox_max]`` (each ``(..., 3)``).

    For a model given as points ``(P, 3)``: ``box_keypoints(points.amin(0), points.amax(0))``.
    """
    return box_keypoints_from_corners(box_corners(bbox_min, bbox_max))


def cross_ratio(points: Tensor, eps: float = 1e-9) -> Tensor:
    """Cross-ratio ``|AC|·|BD| / (|BC|·|AD|)`` of four collinear points ``(..., 4, D)`` → ``(...)``.

    ``points[..., i, :]`` are A, B, C, D in order along the line. Points at 0, 1/3, 2/3, 1 give
    :data:`CROSS_RATIO_TARGET` = 4/3, before and after any projective map (a camera projection,
    or the anisotropic normalisation of pixel coordinates by image width and height). ``eps``
    keeps the value and its gradient finite when points coincide.
    """
    if not isinstance(points, Tensor) or points.dim() < 2 or points.shape[-2] != 4:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points must have shape (..., 4, D), got {shape}")
    A, B, C, D = points.unbind(-2)

    def dist(p: Tensor, q: Tensor) -> Tensor:  # sqrt(.+eps): finite gradient at p == q
        return ((p - q).square().sum(-1) + eps).sqrt()

    return dist(A, C) * dist(B, D) / (dist(B, C) * dist(A, D))


# --------------------------------------------------------------------------- camera


def project(points: Tensor, K: Tensor, eps: float = 1e-6) -> Tensor:
    """Pinhole projection of camera-frame points ``(..., P, 3)`` with ``K (..., 3, 3)`` → pixels ``(..., P, 2)``.

    Depth is clamped to ``eps`` so points at or behind the camera give large finite values
    instead of inf/nan (they never occur for visible objects; this keeps losses finite).
    """
    _check_last_dims("points", points, (3,), "(..., P, 3)")
    _check_last_dims("K", K, (3, 3), "(..., 3, 3)")
    uvw = points @ K.transpose(-1, -2)  # [..., P, 3]
    return uvw[..., :2] / uvw[..., 2:3].clamp_min(eps)


def backproject(uv: Tensor, z: Tensor, K: Tensor) -> Tensor:
    """Pixel ``uv (..., 2)`` at depth ``z (...)`` (metres) → camera-frame point ``(..., 3)``.

    The inverse of :func:`project` for a pinhole ``K (..., 3, 3)`` that is upper triangular
    with last row ``(0, 0, 1)`` (the standard camera matrix, skew allowed). Closed form rather
    than ``linalg.solve``: cheap, batched and exactly differentiable.
    """
    _check_last_dims("uv", uv, (2,), "(..., 2)")
    _check_last_dims("K", K, (3, 3), "(..., 3, 3)")
    if z.shape != uv.shape[:-1]:
        raise ValueError(f"z must have shape uv.shape[:-1] = {tuple(uv.shape[:-1])}, got {tuple(z.shape)}")
    fx, s, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    y = (uv[..., 1] - cy) * z / fy
    x = ((uv[..., 0] - cx) * z - s * y) / fx
    return torch.stack((x, y, z), dim=-1)
