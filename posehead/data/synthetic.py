"""Synthetic scenes written in the BOP format: the embedded default dataset.

Eight multi-coloured objects (boxes, cylinders, a cone, a wedge, an L-block; three of them
symmetric — a can and a cone with continuous symmetry, a brick with discrete symmetries) are
placed at random poses in front of a camera with YCB-V's intrinsics scaled to the image size,
and drawn by a small numpy z-buffer rasteriser (flat-shaded triangles with per-face colours) on
a noisy gradient background. Occlusion, ``bbox_obj``, ``bbox_visib`` and ``visib_fract`` come
from the z-buffer masks, so the BOP loader reads these files exactly like real YCB-V.

Every image is drawn from its own seed (``SeedSequence(seed).spawn``), so output is
byte-identical for a seed whatever the number of worker processes.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from .ply import PlyMesh, write_ply
from .png import write_png

__all__ = [
    "SYNTHETIC_OBJECTS",
    "YCBV_K",
    "YCBV_SIZE",
    "DEFAULT_CONFIG",
    "SynthConfig",
    "default_dataset_dir",
    "ensure_default_dataset",
    "generate_dataset",
    "render_scene",
    "scaled_intrinsics",
]

YCBV_K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
"""YCB-V camera intrinsics at ``YCBV_SIZE``."""
YCBV_SIZE = (480, 640)  # (H, W)


def scaled_intrinsics(height: int, width: int) -> np.ndarray:
    """YCB-V's K for an image of (height, width): u / W is kept, as the loader's convention."""
    return np.diag([width / YCBV_SIZE[1], height / YCBV_SIZE[0], 1.0]) @ YCBV_K


# ----------------------------------------------------------------------------- meshes (mm)

_PALETTE = {
    "red": (200, 30, 35), "green": (40, 160, 60), "blue": (35, 70, 200), "yellow": (235, 200, 40),
    "white": (235, 235, 230), "black": (30, 30, 35), "orange": (240, 120, 20), "cyan": (40, 190, 200),
    "magenta": (190, 40, 160), "brown": (130, 80, 40), "gray": (130, 130, 135), "pink": (240, 150, 170),
}


def _box(size, colors, center=(0.0, 0.0, 0.0)):
    """Box of ``size`` (x, y, z) mm; ``colors`` for faces -x, +x, -y, +y, -z, +z."""
    sx, sy, sz = (s / 2 for s in size)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]) + np.asarray(center)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces, fc = [], []
    for q, c in zip(quads, colors):
        faces += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
        fc += [_PALETTE[c]] * 2
    return v, np.array(faces), np.array(fc, np.uint8)


def _frustum(r_bottom, r_top, height, side_colors, cap_colors, segments=16):
    """Cylinder/cone frustum about z, centred; ``side_colors(segment, band)`` gives colours of
    ``len(bands)`` horizontal bands, caps (bottom, top)."""
    bands = side_colors.shape[1]
    zs = np.linspace(-height / 2, height / 2, bands + 1)
    rs = np.linspace(r_bottom, r_top, bands + 1)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = [np.stack([r * np.cos(ang), r * np.sin(ang), np.full(segments, z)], 1) for r, z in zip(rs, zs)]
    v = np.concatenate(ring + [np.array([[0, 0, zs[0]], [0, 0, zs[-1]]])])
    faces, fc = [], []
    for b in range(bands):
        for s in range(segments):
            a0, a1 = b * segments + s, b * segments + (s + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            faces += [(a0, a1, b1), (a0, b1, b0)]
            fc += [_PALETTE[side_colors[s, b]]] * 2
    c_bot, c_top = len(v) - 2, len(v) - 1
    top0 = bands * segments
    for s in range(segments):
        faces.append((c_bot, (s + 1) % segments, s))
        faces.append((c_top, top0 + s, top0 + (s + 1) % segments))
        fc += [_PALETTE[cap_colors[0]], _PALETTE[cap_colors[1]]]
    return v, np.array(faces), np.array(fc, np.uint8)


def _prism(width, depth, height, colors):
    """Right triangular prism (wedge): triangle in x-z extruded along y."""
    tri = np.array([[-width / 2, -height / 2], [width / 2, -height / 2], [-width / 2, height / 2]])
    v = np.array([[x, y, z] for y in (-depth / 2, depth / 2) for x, z in tri])
    faces = [(0, 2, 1), (3, 4, 5), (0, 1, 4), (0, 4, 3), (1, 2, 5), (1, 5, 4), (2, 0, 3), (2, 3, 5)]
    fcolors = [colors[0], colors[1], colors[2], colors[2], colors[3], colors[3], colors[4], colors[4]]
    return v, np.array(faces), np.array([_PALETTE[c] for c in fcolors], np.uint8)


def _merge(*parts):
    vs, fs, cs, off = [], [], [], 0
    for v, f, c in parts:
        vs.append(v); fs.append(f + off); cs.append(c); off += len(v)
    v = np.concatenate(vs)
    v -= (v.max(0) + v.min(0)) / 2  # centre the bounding box on the origin
    return v, np.concatenate(fs), np.concatenate(cs)


def _bands(segments, colors):
    return np.array([list(colors)] * segments, dtype=object)


def _striped(segments, colors, stripe_color, stripe=(0, 1, 2)):
    c = _bands(segments, colors)
    c[list(stripe), :] = stripe_color
    return c


@dataclass(frozen=True)
class SyntheticObject:
    name: str
    mesh: tuple  # (vertices (V,3) mm, faces (F,3), face colours (F,3) uint8)
    symmetries_discrete: tuple = ()  # (4,4) matrices, model frame, mm
    symmetries_continuous: tuple = ()  # ({"axis": [..], "offset": [..]},)


def _rot_diag(*d):
    m = np.eye(4)
    m[0, 0], m[1, 1], m[2, 2] = d
    return m


def _make_objects() -> tuple[SyntheticObject, ...]:
    seg = 16
    return (
        SyntheticObject("cereal_box", _box((60, 150, 200), ["red", "yellow", "blue", "green", "white", "black"])),
        SyntheticObject("soup_can", _frustum(35, 35, 110, _bands(seg, ["gray", "red", "white", "red"]),
                                             ("gray", "white")),
                        symmetries_continuous=({"axis": [0, 0, 1], "offset": [0, 0, 0]},)),
        SyntheticObject("mug", _merge(
            _frustum(40, 40, 95, _striped(seg, ["cyan", "cyan"], "magenta"), ("black", "cyan")),
            _box((30, 14, 60), ["magenta"] * 6, center=(52, 0, 0)))),
        SyntheticObject("brick", _box((45, 70, 100), ["orange", "orange", "brown", "brown", "pink", "pink"]),
                        symmetries_discrete=tuple(_rot_diag(*d) for d in ((1, -1, -1), (-1, 1, -1), (-1, -1, 1)))),
        SyntheticObject("wedge", _prism(120, 60, 80, ["green", "yellow", "blue", "red", "white"])),
        SyntheticObject("drill", _merge(
            _box((150, 50, 50), ["yellow", "black", "yellow", "yellow", "gray", "yellow"], center=(25, 0, 60)),
            _box((45, 45, 130), ["black", "black", "blue", "black", "green", "black"], center=(0, 0, 0)))),
        SyntheticObject("bowl", _frustum(40, 75, 55, _bands(seg, ["blue", "white", "blue"]), ("black", "yellow")),
                        symmetries_continuous=({"axis": [0, 0, 1], "offset": [0, 0, 0]},)),
        SyntheticObject("flat_box", _box((140, 100, 35), ["cyan", "pink", "green", "orange", "magenta", "white"])),
    )


SYNTHETIC_OBJECTS = _make_objects()
"""The objects of the synthetic dataset, obj_id = index + 1."""


def _models_info_entry(obj: SyntheticObject) -> dict:
    v = obj.mesh[0]
    lo, hi = v.min(0), v.max(0)
    d = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1)).max()
    entry = {"diameter": float(d), "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
             "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2]),
             "name": obj.name}
    if obj.symmetries_discrete:
        entry["symmetries_discrete"] = [m.reshape(-1).tolist() for m in obj.symmetries_discrete]
    if obj.symmetries_continuous:
        entry["symmetries_continuous"] = [dict(s) for s in obj.symmetries_continuous]
    return entry


# ----------------------------------------------------------------------------- rendering


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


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
    ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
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
        return ((p1[:, None, 0] - p0[:, None, 0]) * (px[None, :, 1] - p0[:, None, 1])
                - (p1[:, None, 1] - p0[:, None, 1]) * (px[None, :, 0] - p0[:, None, 0]))

    w0, w1, w2 = edge(b, c) / area[:, None], edge(c, a) / area[:, None], edge(a, b) / area[:, None]
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    zf = z[faces[idx]]  # (T, 3)
    # Perspective-correct depth: 1/z is affine in screen space.
    inv_z = w0 * (1 / zf[:, 0:1]) + w1 * (1 / zf[:, 1:2]) + w2 * (1 / zf[:, 2:3])
    dz = np.where(inside, 1.0 / np.maximum(inv_z, 1e-12), np.inf)
    best = dz.argmin(0)
    dmin = dz[best, np.arange(px.shape[0])]
    hit = np.isfinite(dmin)
    sub_d = depth[y0:y1 + 1, x0:x1 + 1].reshape(-1)
    sub_f = face_id[y0:y1 + 1, x0:x1 + 1].reshape(-1)
    sub_d[hit], sub_f[hit] = dmin[hit], idx[best[hit]]
    depth[y0:y1 + 1, x0:x1 + 1] = sub_d.reshape(y1 - y0 + 1, x1 - x0 + 1)
    face_id[y0:y1 + 1, x0:x1 + 1] = sub_f.reshape(y1 - y0 + 1, x1 - x0 + 1)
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


def render_scene(seed_seq: np.random.SeedSequence, height: int, width: int,
                 objects_per_image: tuple[int, int], objects=SYNTHETIC_OBJECTS):
    """One image and its annotations. Returns (rgb (H,W,3) uint8, gt list, gt_info list) where
    gt / gt_info are BOP ``scene_gt`` / ``scene_gt_info`` entries of this image."""
    rng = np.random.default_rng(seed_seq)
    K = scaled_intrinsics(height, width)
    n = int(rng.integers(objects_per_image[0], objects_per_image[1] + 1))
    chosen = rng.choice(len(objects), size=min(n, len(objects)), replace=False)
    radii = [np.linalg.norm(objects[i].mesh[0], axis=1).max() / 1000.0 for i in chosen]
    placed = []  # (obj index, R, t metres)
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
            gt.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": (t * 1000.0).tolist(),
                       "obj_id": int(oi) + 1})
            info.append({"bbox_obj": _bbox(full, -margin), "bbox_visib": _bbox(visible, 0),
                         "px_count_all": int(full.sum()), "px_count_valid": int(in_image.sum()),
                         "px_count_visib": int(visible.sum()),
                         "visib_fract": float(visible.sum() / max(full.sum(), 1))})
    img = img + rng.normal(0, 3, img.shape)  # sensor noise over objects too
    return np.clip(img, 0, 255).astype(np.uint8), gt, info


def _bbox(mask: np.ndarray, offset: int) -> list[int]:
    if not mask.any():
        return [-1, -1, -1, -1]  # BOP's value for an invisible object
    ys, xs = np.nonzero(mask)
    return [int(xs.min()) + offset, int(ys.min()) + offset, int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


# ----------------------------------------------------------------------------- writing a dataset


@dataclass(frozen=True)
class SynthConfig:
    """What ``generate_dataset`` writes. ``size`` is (H, W)."""

    train_images: int = 400
    test_images: int = 60
    size: tuple[int, int] = (96, 128)
    seed: int = 0
    objects_per_image: tuple[int, int] = (3, 6)
    images_per_scene: int = 50
    train_split: str = "train_synt"
    test_split: str = "test"

    def __post_init__(self):
        if self.train_images < 0 or self.test_images < 0 or self.train_images + self.test_images == 0:
            raise ValueError(f"need a positive number of images, got train_images={self.train_images}, "
                             f"test_images={self.test_images}")
        if len(self.size) != 2 or min(self.size) < 16:
            raise ValueError(f"size must be (H, W) with both sides >= 16 pixels, got {self.size}")
        lo, hi = self.objects_per_image
        if not 1 <= lo <= hi <= len(SYNTHETIC_OBJECTS):
            raise ValueError(f"objects_per_image must satisfy 1 <= min <= max <= {len(SYNTHETIC_OBJECTS)}, "
                             f"got {self.objects_per_image}")
        if self.images_per_scene <= 0:
            raise ValueError(f"images_per_scene must be positive, got {self.images_per_scene}")

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


DEFAULT_CONFIG = SynthConfig()
"""The embedded default benchmark: 400 train + 60 test images of 128x96 (trains on a CPU)."""


def _render_job(args):
    seq, h, w, opi = args
    rgb, gt, info = render_scene(seq, h, w, opi)
    return rgb, gt, info


def _write_json(path: str, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)


def generate_dataset(out: str | os.PathLike, config: SynthConfig = DEFAULT_CONFIG, *, workers: int | None = None,
                     progress: bool = True) -> str:
    """Write a BOP-format dataset to ``out`` (created; must be empty or absent). Returns ``out``."""
    from tqdm import tqdm

    out = os.fspath(out)
    if os.path.exists(out) and os.listdir(out):
        raise FileExistsError(f"{out}: output folder exists and is not empty; pick another --out or remove it")
    h, w = config.size
    models = os.path.join(out, "models")
    os.makedirs(models, exist_ok=True)
    info = {}
    for i, obj in enumerate(SYNTHETIC_OBJECTS, 1):
        v, f, c = obj.mesh
        write_ply(os.path.join(models, f"obj_{i:06d}.ply"), PlyMesh(v, f, c))
        info[str(i)] = _models_info_entry(obj)
    _write_json(os.path.join(models, "models_info.json"), info)
    K = scaled_intrinsics(h, w)
    _write_json(os.path.join(out, "camera.json"), {
        "cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1], "depth_scale": 1.0, "height": h, "width": w})
    splits = [(config.train_split, config.train_images), (config.test_split, config.test_images)]
    seqs = np.random.SeedSequence(config.seed).spawn(len(splits))
    jobs = []  # (split, scene, im_id, seed)
    for (split, count), seq in zip(splits, seqs):
        for j, s in enumerate(seq.spawn(count)):
            jobs.append((split, j // config.images_per_scene, j % config.images_per_scene, s))
    scenes: dict = {}
    workers = workers if workers is not None else min(os.cpu_count() or 1, 4)
    args = [(s, h, w, config.objects_per_image) for *_, s in jobs]
    pool = ProcessPoolExecutor(workers) if workers > 1 and len(jobs) >= 32 else None
    results = pool.map(_render_job, args, chunksize=8) if pool else map(_render_job, args)
    try:
        for (split, scene, im_id, _), (rgb, gt, gt_info) in tqdm(
                zip(jobs, results), total=len(jobs), desc=f"synth {os.path.basename(out)}", disable=not progress):
            d = os.path.join(out, split, f"{scene:06d}")
            if (split, scene) not in scenes:
                os.makedirs(os.path.join(d, "rgb"), exist_ok=True)
                scenes[(split, scene)] = ({}, {}, {})
            cam, gts, infos = scenes[(split, scene)]
            write_png(os.path.join(d, "rgb", f"{im_id:06d}.png"), rgb)
            cam[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0}
            gts[str(im_id)] = gt
            infos[str(im_id)] = gt_info
    finally:
        if pool:
            pool.shutdown()
    targets = []
    for (split, scene), (cam, gts, infos) in scenes.items():
        d = os.path.join(out, split, f"{scene:06d}")
        _write_json(os.path.join(d, "scene_camera.json"), cam)
        _write_json(os.path.join(d, "scene_gt.json"), gts)
        _write_json(os.path.join(d, "scene_gt_info.json"), infos)
        if split == config.test_split:
            for im_id, gt in gts.items():
                counts: dict = {}
                for g in gt:
                    counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
                targets += [{"im_id": int(im_id), "inst_count": c, "obj_id": o, "scene_id": scene}
                            for o, c in sorted(counts.items())]
    if targets:
        _write_json(os.path.join(out, f"{config.test_split}_targets_bop19.json"), targets)
    _write_json(os.path.join(out, "posehead_synth.json"), {"generator": "posehead.data.synthetic", **config.to_json()})
    return out


def default_dataset_dir(config: SynthConfig = DEFAULT_CONFIG) -> str:
    """``$POSEHEAD_DATA`` or ``~/.cache/posehead``, plus a folder name that encodes the config."""
    base = os.environ.get("POSEHEAD_DATA") or os.path.join(os.path.expanduser("~"), ".cache", "posehead")
    h, w = config.size
    return os.path.join(base, f"synthetic-v1-{w}x{h}-n{config.train_images}+{config.test_images}-s{config.seed}")


def ensure_default_dataset(root: str | os.PathLike | None = None, config: SynthConfig = DEFAULT_CONFIG,
                           *, progress: bool = True) -> str:
    """The default synthetic dataset's folder, generating it first when missing or incomplete.

    Generation writes to a temporary sibling folder and renames it into place, so concurrent
    callers (e.g. several DDP ranks) and interrupted runs never see a half-written dataset."""
    root = os.fspath(root) if root is not None else default_dataset_dir(config)
    marker = os.path.join(root, "posehead_synth.json")
    if os.path.isfile(marker):
        return root
    if os.path.exists(root) and os.listdir(root):
        raise FileExistsError(f"{root}: exists but is not a complete posehead synthetic dataset "
                              f"(no {os.path.basename(marker)}); remove it or pass another folder")
    parent = os.path.dirname(os.path.abspath(root))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp-synth-", dir=parent)
    try:
        start = time.perf_counter()
        generate_dataset(tmp, config, progress=progress)
        if progress:
            print(f"generated {root} in {time.perf_counter() - start:.1f} s")
        try:
            if os.path.isdir(root):
                os.rmdir(root)  # empty placeholder
            os.rename(tmp, root)
        except OSError:
            if not os.path.isfile(marker):  # someone else did not finish it either
                raise
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
    return root
