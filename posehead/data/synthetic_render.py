"""Drawing one synthetic scene: random poses, a small numpy z-buffer rasteriser (flat-shaded
triangles with per-face colours) on a noisy gradient background, and the BOP annotations.

Occlusion, ``bbox_obj``, ``bbox_visib`` and ``visib_fract`` come from the z-buffer masks, so
the BOP loader reads these images exactly like real YCB-V.
"""

from __future__ import annotations

import numpy as np

from .synthetic_objects import SYNTHETIC_OBJECTS

__all__ = ["YCBV_K", "YCBV_SIZE", "render_scene", "scaled_intrinsics"]

YCBV_K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
"""YCB-V camera intrinsics at ``YCBV_SIZE``."""
YCBV_SIZE = (480, 640)  # (H, W)


def scaled_intrinsics(height: int, width: int) -> np.ndarray:
    """YCB-V's K for an image of (height, width): u / W is kept, as the loader's convention."""
    return np.diag([width / YCBV_SIZE[1], height / YCBV_SIZE[0], 1.0]) @ YCBV_K


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rasterise(uv: np.ndarray, z: np.ndarray, faces: np.ndarray, shape: tuple[int, int], offset: int):
    """Depth and face index of one mesh on a canvas of ``shape`` whose pixel (0,0) is image pixel
    (-offset, -offset). ``uv`` (V,2) image pixels, ``z`` (V,) depth. Returns (depth (h,w) with inf
    where empty, face (h,w) int, -1 where empty)."""
    h, w = shape
    depth = np.full(shape, np.inf)
    face_id = np.full(shape, -1, np.int64)
    p = uv + offset
    x0, y0 = np.floor(p.min(0)).astype(int)
    x1, y1 = np.ceil(p.max(0)).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
    if x0 > x1 or y0 > y1:
        return depth, face_id
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    # Pixel (i, j) covers [j, j+1) x [i, i+1) in canvas units; sample at its centre.
    px = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)  # (P, 2)
    a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]  # (T, 2)
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = np.abs(area) > 1e-9
    if not keep.any():
        return depth, face_id
    idx = np.nonzero(keep)[0]
    a, b, c, area = a[keep], b[keep], c[keep], area[keep]

    def edge(p0, p1):  # (T, P) signed area of (p0, p1, px)
        return (p1[:, None, 0] - p0[:, None, 0]) * (px[None, :, 1] - p0[:, None, 1]) - (
            p1[:, None, 1] - p0[:, None, 1]
        ) * (px[None, :, 0] - p0[:, None, 0])

    w0, w1, w2 = edge(b, c) / area[:, None], edge(c, a) / area[:, None], edge(a, b) / area[:, None]
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    zf = z[faces[idx]]  # (T, 3)
    # Perspective-correct depth: 1/z is affine in screen space.
    inv_z = w0 * (1 / zf[:, 0:1]) + w1 * (1 / zf[:, 1:2]) + w2 * (1 / zf[:, 2:3])
    dz = np.where(inside, 1.0 / np.maximum(inv_z, 1e-12), np.inf)
    best = dz.argmin(0)
    dmin = dz[best, np.arange(px.shape[0])]
    hit = np.isfinite(dmin)
    sub_d = depth[y0 : y1 + 1, x0 : x1 + 1].reshape(-1)
    sub_f = face_id[y0 : y1 + 1, x0 : x1 + 1].reshape(-1)
    sub_d[hit], sub_f[hit] = dmin[hit], idx[best[hit]]
    depth[y0 : y1 + 1, x0 : x1 + 1] = sub_d.reshape(y1 - y0 + 1, x1 - x0 + 1)
    face_id[y0 : y1 + 1, x0 : x1 + 1] = sub_f.reshape(y1 - y0 + 1, x1 - x0 + 1)
    return depth, face_id


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    c0, c1 = rng.uniform(20, 235, 3), rng.uniform(20, 235, 3)
    g = np.linspace(0, 1, w)[None, :, None] if rng.random() < 0.5 else np.linspace(0, 1, h)[:, None, None]
    img = c0 + (c1 - c0) * g
    coarse = rng.normal(0, 15, (max(h // 8, 2), max(w // 8, 2), 3))
    iy = np.minimum((np.arange(h) * coarse.shape[0]) // h, coarse.shape[0] - 1)
    ix = np.minimum((np.arange(w) * coarse.shape[1]) // w, coarse.shape[1] - 1)
    img = img + coarse[iy][:, ix] + rng.normal(0, 6, (h, w, 3))
    return img


def render_scene(
    seed_seq: np.random.SeedSequence,
    height: int,
    width: int,
    objects_per_image: tuple[int, int],
    objects=SYNTHETIC_OBJECTS,
):
    """One image and its annotations. Returns (rgb (H,W,3) uint8, gt list, gt_info list) where
    gt / gt_info are BOP ``scene_gt`` / ``scene_gt_info`` entries of this image."""
    rng = np.random.default_rng(seed_seq)
    K = scaled_intrinsics(height, width)
    n = int(rng.integers(objects_per_image[0], objects_per_image[1] + 1))
    chosen = rng.choice(len(objects), size=min(n, len(objects)), replace=False)
    radii = [np.linalg.norm(objects[i].mesh[0], axis=1).max() / 1000.0 for i in chosen]
    placed: list[tuple[int, np.ndarray, np.ndarray]] = []  # (obj index, R, t metres)
    for oi, r in zip(chosen, radii):
        for _ in range(30):  # rejection: objects must not interpenetrate much
            z = rng.uniform(0.7, 1.3)
            u, v = rng.uniform(0.1, 0.9) * width, rng.uniform(0.1, 0.9) * height
            t = z * np.linalg.solve(K, np.array([u, v, 1.0]))
            if all(np.linalg.norm(t - t2) > 0.75 * (r + r2) for (_, _, t2), r2 in zip(placed, radii)):
                placed.append((oi, _random_rotation(rng), t))
                break
    margin = max(height, width) // 2
    canvas = (height + 2 * margin, width + 2 * margin)
    light = np.array([0.3, -0.5, -1.0]) / np.linalg.norm([0.3, -0.5, -1.0])
    depths, colors = [], []
    for oi, R, t in placed:
        verts, faces, fcol = objects[oi].mesh
        cam = verts / 1000.0 @ R.T + t
        uv = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
        d, f = _rasterise(uv, cam[:, 2], faces, canvas, margin)
        normal = np.cross(cam[faces[:, 1]] - cam[faces[:, 0]], cam[faces[:, 2]] - cam[faces[:, 0]])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        shade = 0.35 + 0.65 * np.abs(normal @ light)
        face_rgb = fcol * shade[:, None]
        col = np.zeros(canvas + (3,))
        col[f >= 0] = face_rgb[f[f >= 0]]
        depths.append(d)
        colors.append(col)
    img = _background(rng, height, width)
    gt, info = [], []
    crop = (slice(margin, margin + height), slice(margin, margin + width))
    if placed:
        stack = np.stack([d[crop] for d in depths])  # (n, H, W)
        front = stack.argmin(0)
        any_hit = np.isfinite(stack.min(0))
        for k, (oi, R, t) in enumerate(placed):
            full = np.isfinite(depths[k])
            in_image = np.isfinite(stack[k])
            visible = in_image & any_hit & (front == k)
            img[visible] = colors[k][crop][visible]
            gt.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": (t * 1000.0).tolist(), "obj_id": int(oi) + 1})
            info.append(
                {
                    "bbox_obj": _bbox(full, -margin),
                    "bbox_visib": _bbox(visible, 0),
                    "px_count_all": int(full.sum()),
                    "px_count_valid": int(in_image.sum()),
                    "px_count_visib": int(visible.sum()),
                    "visib_fract": float(visible.sum() / max(full.sum(), 1)),
                }
            )
    img = img + rng.normal(0, 3, img.shape)  # sensor noise over objects too
    return np.clip(img, 0, 255).astype(np.uint8), gt, info


def _bbox(mask: np.ndarray, offset: int) -> list[int]:
    if not mask.any():
        return [-1, -1, -1, -1]  # BOP's value for an invisible object
    ys, xs = np.nonzero(mask)
    return [int(xs.min()) + offset, int(ys.min()) + offset, int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
