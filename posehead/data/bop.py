"""BOP-format datasets (the layout YCB-V ships in) as a torch ``Dataset``.

Layout read here (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    ROOT/models/models_info.json          {obj_id: {diameter, min_x.., size_x.., symmetries_*}}
    ROOT/models/obj_000001.ply            mesh in millimetres
    ROOT/SPLIT/000048/scene_camera.json   {im_id: {cam_K: [9], depth_scale}}
    ROOT/SPLIT/000048/scene_gt.json       {im_id: [{obj_id, cam_R_m2c: [9], cam_t_m2c: [3] (mm)}]}
    ROOT/SPLIT/000048/scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib: [x,y,w,h], visib_fract}]}
    ROOT/SPLIT/000048/rgb/000001.png      (or .jpg)

Every json file of the split is validated when the dataset is built, so a malformed file
fails at once with a ``BOPFormatError`` naming the file, image, instance and field; nothing
half-loads. Units inside the dataset object are metres.

Per image the dataset yields ``(image, K, target)``:

- ``image`` (3, H, W) float32 in [0, 1]
- ``K`` (3, 3) float32 intrinsics of the (possibly resized) image
- ``target`` dict, n = visible instances:
  ``labels`` (n,) int64 0-based class, ``boxes`` (n, 4) normalised (cx, cy, w, h),
  ``keypoints`` (n, 32, 2) normalised projections of the 32 box keypoints,
  ``rotation`` (n, 3, 3), ``translation`` (n, 3) metres, ``obj_ids`` (n,) int64,
  ``visib_fract`` (n,), ``scene_id``, ``im_id`` () int64, ``size`` (2,) int64 (H, W).

Normalised image coordinates: x_n = u / W, y_n = v / H, with (u, v) the pixel coordinates
of the intrinsics (the convention of ``posehead.geometry``), so resizing keeps them.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from ..geometry import box_keypoints
from .ply import PlyFormatError, read_ply, sample_surface_points
from .png import ImageReadError, read_image

__all__ = [
    "BOPFormatError",
    "BOPDataset",
    "BOPObjects",
    "ObjectInfo",
    "YCBV_OBJECT_NAMES",
    "YCBV_SYMMETRIC_NAMES",
    "box_keypoints_3d",
    "collate",
    "read_keyframes",
]

YCBV_OBJECT_NAMES = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
    "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
    "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser",
    "024_bowl", "025_mug", "035_power_drill", "036_wood_block", "037_scissors",
    "040_large_marker", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick",
)
"""YCB-V object names, in BOP obj_id order 1..21."""

YCBV_SYMMETRIC_NAMES = ("024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")
"""The objects PoseCNN's YCB-Video evaluation scores with ADD-S inside ADD(-S)."""


class BOPFormatError(ValueError):
    """A missing or malformed dataset file; the message names the file, the entry and the field."""


# ----------------------------------------------------------------------------- objects


def box_keypoints_3d(box_min: np.ndarray, box_size: np.ndarray) -> np.ndarray:
    """The 32 keypoints (32, 3) of the axis-aligned 3D box ``[box_min, box_min + box_size]``
    (models_info.json's min_x.. and size_x..): 8 corners then 2 points per edge, in the order
    of ``posehead.geometry.box_keypoints`` so that data and model agree."""
    lo = torch.as_tensor(np.asarray(box_min, np.float64))
    hi = lo + torch.as_tensor(np.asarray(box_size, np.float64))
    return box_keypoints(lo, hi).numpy()


@dataclass
class ObjectInfo:
    """One object model, in metres. ``symmetries_discrete`` are (4, 4) model-frame transforms,
    ``symmetries_continuous`` are (axis (3,), offset (3,)) pairs, as in models_info.json."""

    obj_id: int
    name: str
    diameter: float
    box_min: np.ndarray
    box_size: np.ndarray
    model_path: str
    symmetries_discrete: list = field(default_factory=list)
    symmetries_continuous: list = field(default_factory=list)

    @property
    def has_symmetry(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


class BOPObjects:
    """The dataset's objects, in class order (label = index). Built from ``models/``."""

    def __init__(self, objects: list[ObjectInfo], symmetric: Sequence[bool]):
        self.objects = objects
        self.names = [o.name for o in objects]
        self.obj_ids = [o.obj_id for o in objects]
        self._label = {o.obj_id: i for i, o in enumerate(objects)}
        self.symmetric = torch.tensor(list(symmetric), dtype=torch.bool)  # (C,)
        self.diameters = torch.tensor([o.diameter for o in objects], dtype=torch.float32)  # (C,) m
        self.keypoints_3d = torch.tensor(
            np.stack([box_keypoints_3d(o.box_min, o.box_size) for o in objects]), dtype=torch.float32
        )  # (C, 32, 3) m
        self._points: dict[int, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self.objects)

    def label_of(self, obj_id: int) -> int:
        return self._label[obj_id]

    def model_points(self, n: int = 1000, seed: int = 0) -> torch.Tensor:
        """(C, n, 3) float32 points on each model surface, metres; read once and cached."""
        if n not in self._points:
            pts = []
            for o in self.objects:
                try:
                    mesh = read_ply(o.model_path)
                except PlyFormatError as e:
                    raise BOPFormatError(str(e)) from None
                pts.append(sample_surface_points(mesh, n, seed=seed + o.obj_id) / 1000.0)
            self._points[n] = torch.tensor(np.stack(pts), dtype=torch.float32)
        return self._points[n]

    @classmethod
    def from_models_dir(
        cls,
        models_dir: str,
        object_names: Sequence[str] | None = None,
        symmetric: str | Sequence[str] = "auto",
    ) -> "BOPObjects":
        """Read ``models_info.json``. ``object_names`` (obj_id order) overrides the names;
        ``symmetric`` is a list of names, ``"models_info"`` (objects with any symmetry) or
        ``"auto"`` (PoseCNN's five for YCB-V, else ``"models_info"``)."""
        path = os.path.join(models_dir, "models_info.json")
        info = _load_json(path)
        if not isinstance(info, dict) or not info:
            raise BOPFormatError(f"{path}: expected a non-empty object {{obj_id: info}}, got {type(info).__name__}")
        objects = []
        for key in sorted(info, key=lambda k: _int_key(path, k, "obj_id")):
            obj_id, entry, where = int(key), info[key], f"{path}: obj_id {key}"
            if not isinstance(entry, dict):
                raise BOPFormatError(f"{where}: expected an object, got {type(entry).__name__}")
            diameter = _number(where, entry, "diameter")
            if diameter <= 0:
                raise BOPFormatError(f"{where}: diameter must be positive, got {diameter}")
            box_min = np.array([_number(where, entry, f"min_{a}") for a in "xyz"]) / 1000.0
            box_size = np.array([_number(where, entry, f"size_{a}") for a in "xyz"]) / 1000.0
            discrete = []
            for i, s in enumerate(entry.get("symmetries_discrete", [])):
                m = np.array(_numbers(f"{where}: symmetries_discrete[{i}]", s, 16), np.float64).reshape(4, 4)
                m[:3, 3] /= 1000.0
                discrete.append(m)
            continuous = []
            for i, s in enumerate(entry.get("symmetries_continuous", [])):
                w = f"{where}: symmetries_continuous[{i}]"
                if not isinstance(s, dict):
                    raise BOPFormatError(f"{w}: expected {{axis, offset}}, got {type(s).__name__}")
                axis = np.array(_numbers(f"{w}: axis", s.get("axis"), 3))
                offset = np.array(_numbers(f"{w}: offset", s.get("offset", [0, 0, 0]), 3)) / 1000.0
                continuous.append((axis, offset))
            model_path = os.path.join(models_dir, f"obj_{obj_id:06d}.ply")
            if not os.path.isfile(model_path):
                raise BOPFormatError(f"{model_path}: model file missing (models_info.json lists obj_id {obj_id})")
            name = entry.get("name", f"obj_{obj_id:06d}")
            objects.append(ObjectInfo(obj_id, str(name), diameter / 1000.0, box_min, box_size, model_path,
                                      discrete, continuous))
        if object_names is None and [o.obj_id for o in objects] == list(range(1, 22)) and \
                os.path.basename(os.path.dirname(os.path.abspath(models_dir))).startswith("ycbv"):
            object_names = YCBV_OBJECT_NAMES
        if object_names is not None:
            if len(object_names) != len(objects):
                raise BOPFormatError(
                    f"{path}: {len(objects)} objects, but {len(object_names)} object names were given")
            for o, n in zip(objects, object_names):
                o.name = n
        names = [o.name for o in objects]
        if symmetric == "auto":
            symmetric = YCBV_SYMMETRIC_NAMES if tuple(names) == YCBV_OBJECT_NAMES else "models_info"
        if symmetric == "models_info":
            flags = [o.has_symmetry for o in objects]
        else:
            unknown = sorted(set(symmetric) - set(names))
            if unknown:
                raise ValueError(f"symmetric names {unknown} are not objects of {path} (objects: {names})")
            flags = [n in set(symmetric) for n in names]
        return cls(objects, flags)


# ----------------------------------------------------------------------------- json validation


def _load_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise BOPFormatError(f"{path}: file missing") from None
    except json.JSONDecodeError as e:
        raise BOPFormatError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None


def _int_key(path: str, key: str, what: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise BOPFormatError(f"{path}: keys must be integer {what}s, got {key!r}") from None


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _number(where: str, entry: dict, key: str) -> float:
    if key not in entry:
        raise BOPFormatError(f"{where}: missing field {key}")
    if not _is_number(entry[key]):
        raise BOPFormatError(f"{where}: {key} must be a finite number, got {entry[key]!r}")
    return float(entry[key])


def _numbers(where: str, value, n: int) -> list[float]:
    """``value`` is a list of ``n`` finite numbers; ``where`` ends with the field name."""
    if not isinstance(value, list):
        raise BOPFormatError(f"{where} must be a list of {n} numbers, got {type(value).__name__}")
    if len(value) != n:
        raise BOPFormatError(f"{where} must have {n} numbers, got {len(value)}")
    bad = [v for v in value if not _is_number(v)]
    if bad:
        raise BOPFormatError(f"{where} must contain finite numbers only, got {bad[0]!r}")
    return [float(v) for v in value]


def _field(where: str, entry: dict, key: str, n: int) -> list[float]:
    if key not in entry:
        raise BOPFormatError(f"{where}: missing field {key}")
    return _numbers(f"{where}: {key}", entry[key], n)


@dataclass
class _Instance:
    obj_id: int
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    bbox_obj: np.ndarray  # (4,) x, y, w, h pixels
    bbox_visib: np.ndarray
    visib_fract: float


@dataclass
class _ImageRecord:
    scene_id: int
    im_id: int
    rgb_path: str
    K: np.ndarray  # (3, 3)
    instances: list
    size: tuple | None = None  # (H, W) of the file, read lazily


def _load_scene(scene_dir: str, scene_id: int, known_obj_ids: set[int]) -> list[_ImageRecord]:
    """Validate and read one scene's three json files; every error names file, image, instance, field."""
    cam_path, gt_path, info_path = (os.path.join(scene_dir, n) for n in
                                    ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"))
    cams, gts, infos = _load_json(cam_path), _load_json(gt_path), _load_json(info_path)
    for path, obj in ((cam_path, cams), (gt_path, gts), (info_path, infos)):
        if not isinstance(obj, dict):
            raise BOPFormatError(f"{path}: expected an object {{im_id: ...}}, got {type(obj).__name__}")
    rgb_dir = os.path.join(scene_dir, "rgb")
    try:
        rgb_files = {os.path.splitext(n)[0]: n for n in os.listdir(rgb_dir)}
    except FileNotFoundError:
        raise BOPFormatError(f"{rgb_dir}: image folder missing") from None
    records = []
    for key in sorted(gts, key=lambda k: _int_key(gt_path, k, "image id")):
        im_id = int(key)
        if key not in cams:
            raise BOPFormatError(f"{cam_path}: image {im_id}: missing (scene_gt.json lists it)")
        cam = cams[key]
        if not isinstance(cam, dict):
            raise BOPFormatError(f"{cam_path}: image {im_id}: expected an object, got {type(cam).__name__}")
        K = np.array(_field(f"{cam_path}: image {im_id}", cam, "cam_K", 9)).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BOPFormatError(f"{cam_path}: image {im_id}: cam_K focal lengths must be positive, got "
                                 f"fx={K[0, 0]}, fy={K[1, 1]}")
        gt_list, info_list = gts[key], infos.get(key)
        if not isinstance(gt_list, list):
            raise BOPFormatError(f"{gt_path}: image {im_id}: expected a list of instances, got {type(gt_list).__name__}")
        if info_list is None:
            raise BOPFormatError(f"{info_path}: image {im_id}: missing (scene_gt.json lists it)")
        if not isinstance(info_list, list) or len(info_list) != len(gt_list):
            got = len(info_list) if isinstance(info_list, list) else type(info_list).__name__
            raise BOPFormatError(f"{info_path}: image {im_id}: must list {len(gt_list)} instances like "
                                 f"scene_gt.json, got {got}")
        instances = []
        for i, (gt, info) in enumerate(zip(gt_list, info_list)):
            w_gt, w_info = f"{gt_path}: image {im_id}, instance {i}", f"{info_path}: image {im_id}, instance {i}"
            for w, e in ((w_gt, gt), (w_info, info)):
                if not isinstance(e, dict):
                    raise BOPFormatError(f"{w}: expected an object, got {type(e).__name__}")
            obj_id = gt.get("obj_id")
            if isinstance(obj_id, bool) or not isinstance(obj_id, int):
                raise BOPFormatError(f"{w_gt}: obj_id must be an integer, got {obj_id!r}")
            if obj_id not in known_obj_ids:
                raise BOPFormatError(f"{w_gt}: obj_id {obj_id} is not in models/models_info.json "
                                     f"(known: {sorted(known_obj_ids)})")
            R = np.array(_field(w_gt, gt, "cam_R_m2c", 9)).reshape(3, 3)
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
                raise BOPFormatError(f"{w_gt}: cam_R_m2c is not a rotation matrix (R R^T != I or det < 0)")
            t = np.array(_field(w_gt, gt, "cam_t_m2c", 3)) / 1000.0
            visib = _number(w_info, info, "visib_fract")
            instances.append(_Instance(obj_id, R, t, np.array(_field(w_info, info, "bbox_obj", 4)),
                                       np.array(_field(w_info, info, "bbox_visib", 4)), visib))
        name = rgb_files.get(f"{im_id:06d}")
        if name is None:
            raise BOPFormatError(f"{os.path.join(rgb_dir, f'{im_id:06d}.png')}: image file missing "
                                 f"(scene_gt.json lists image {im_id})")
        records.append(_ImageRecord(scene_id, im_id, os.path.join(rgb_dir, name), K, instances))
    return records


def read_keyframes(path: str) -> set[tuple[int, int]]:
    """(scene_id, im_id) pairs from a YCB-V ``keyframe.txt`` ("0048/000001" lines) or a BOP
    ``test_targets_*.json`` (list of {scene_id, im_id, ...})."""
    if path.endswith(".json"):
        targets = _load_json(path)
        if not isinstance(targets, list):
            raise BOPFormatError(f"{path}: expected a list of {{scene_id, im_id, obj_id, inst_count}}")
        out = set()
        for i, t in enumerate(targets):
            if not isinstance(t, dict) or not all(isinstance(t.get(k), int) for k in ("scene_id", "im_id")):
                raise BOPFormatError(f"{path}: entry {i}: needs integer scene_id and im_id, got {t!r}")
            out.add((t["scene_id"], t["im_id"]))
        return out
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise BOPFormatError(f"{path}: file missing") from None
    out = set()
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line:
            continue
        parts = line.split("/")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise BOPFormatError(f"{path}: line {n}: expected 'scene/image' like '0048/000001', got {line!r}")
        out.add((int(parts[0]), int(parts[1])))
    return out


# ----------------------------------------------------------------------------- dataset


def _resized_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    # Pixel (u, v) of the original maps to (u * sx, v * sy): u / W is kept, as in the module docstring.
    S = np.diag([sx, sy, 1.0])
    return S @ K


class BOPDataset(Dataset):
    """One split of a BOP dataset. See the module docstring for what an item is.

    Args:
        root: the dataset folder holding ``models/`` and the split folders.
        split: split folder name (``train_real``, ``train_synt``, ``test``, ...).
        image_size: (H, W) to resize every image to (K follows); None keeps the file's size.
        min_visib_fract: instances less visible than this are dropped from the targets (invisible
            ones always are).
        keyframes: a keyframe.txt or test_targets json; only those images are used.
        box: ``"visib"`` (bbox_visib, default) or ``"obj"`` (bbox_obj, the full projected box).
        object_names / symmetric: see ``BOPObjects.from_models_dir``.
        scenes: only these scene ids.
        skip_empty: leave out images with no instance passing ``min_visib_fract``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "test",
        *,
        image_size: tuple[int, int] | None = None,
        min_visib_fract: float = 0.1,
        keyframes: str | os.PathLike | None = None,
        box: str = "visib",
        object_names: Sequence[str] | None = None,
        symmetric: str | Sequence[str] = "auto",
        scenes: Sequence[int] | None = None,
        skip_empty: bool = False,
    ):
        self.root, self.split = os.fspath(root), split
        if box not in ("visib", "obj"):
            raise ValueError(f"box must be 'visib' or 'obj', got {box!r}")
        if not 0.0 <= min_visib_fract <= 1.0:
            raise ValueError(f"min_visib_fract must be in [0, 1], got {min_visib_fract}")
        if image_size is not None:
            if len(image_size) != 2 or min(image_size) <= 0:
                raise ValueError(f"image_size must be (H, W) with positive sides, got {image_size}")
            image_size = (int(image_size[0]), int(image_size[1]))
        self.image_size, self.min_visib_fract, self.box = image_size, min_visib_fract, box
        if not os.path.isdir(self.root):
            raise BOPFormatError(f"{self.root}: dataset folder missing")
        self.objects = BOPObjects.from_models_dir(os.path.join(self.root, "models"), object_names, symmetric)
        split_dir = os.path.join(self.root, split)
        if not os.path.isdir(split_dir):
            have = sorted(d for d in os.listdir(self.root) if os.path.isdir(os.path.join(self.root, d)) and d != "models")
            raise BOPFormatError(f"{split_dir}: split folder missing (folders here: {have})")
        scene_ids = sorted(int(d) for d in os.listdir(split_dir) if d.isdigit() and os.path.isdir(os.path.join(split_dir, d)))
        if scenes is not None:
            missing = sorted(set(scenes) - set(scene_ids))
            if missing:
                raise BOPFormatError(f"{split_dir}: scenes {missing} missing (have {scene_ids})")
            scene_ids = [s for s in scene_ids if s in set(scenes)]
        if not scene_ids:
            raise BOPFormatError(f"{split_dir}: no scene folders (expected 000000, 000001, ...)")
        known = set(self.objects.obj_ids)
        records = []
        for s in scene_ids:
            name = next(d for d in os.listdir(split_dir) if d.isdigit() and int(d) == s)
            records += _load_scene(os.path.join(split_dir, name), s, known)
        if keyframes is not None:
            keyframes = os.fspath(keyframes)
            wanted = read_keyframes(keyframes)
            have = {(r.scene_id, r.im_id) for r in records}
            missing = sorted(wanted - have)
            if missing:
                raise BOPFormatError(f"{keyframes}: {len(missing)} keyframes are not images of {split_dir}, "
                                     f"first {missing[0][0]}/{missing[0][1]}")
            records = [r for r in records if (r.scene_id, r.im_id) in wanted]
        if skip_empty:
            records = [r for r in records if any(i.visib_fract >= min_visib_fract and i.visib_fract > 0
                                                 for i in r.instances)]
        self.records = records

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        return (f"BOPDataset({self.root!r}, split={self.split!r}, images={len(self)}, "
                f"objects={len(self.objects)}, image_size={self.image_size})")

    def annotations(self, index: int) -> tuple[np.ndarray, dict]:
        """The target of image ``index`` without reading the image: (K (3,3), target dict).
        Cheap; used by baselines and statistics."""
        rec = self.records[index]
        h, w = self._file_size(index)
        K = rec.K
        if self.image_size is not None:
            K = _resized_K(K, self.image_size[1] / w, self.image_size[0] / h)
            h, w = self.image_size
        return K, self._target(rec, K, h, w)

    def _file_size(self, index: int) -> tuple[int, int]:
        rec = self.records[index]
        if rec.size is None:
            rec.size = _image_size(rec.rgb_path)
        return rec.size

    def _target(self, rec: _ImageRecord, K: np.ndarray, h: int, w: int) -> dict:
        # Invisible instances (visib_fract 0, bbox_visib -1s) are never targets: they have no box.
        inst = [i for i in rec.instances if i.visib_fract >= self.min_visib_fract and i.visib_fract > 0]
        n = len(inst)
        labels = np.array([self.objects.label_of(i.obj_id) for i in inst], np.int64)
        R = np.stack([i.R for i in inst]) if n else np.zeros((0, 3, 3))
        t = np.stack([i.t for i in inst]) if n else np.zeros((0, 3))
        fh, fw = rec.size
        # Boxes come in pixels of the file; scale to the output image, then normalise.
        boxes = np.stack([i.bbox_visib if self.box == "visib" else i.bbox_obj for i in inst]) if n else np.zeros((0, 4))
        sx, sy = w / fw, h / fh
        x0, y0 = boxes[:, 0] * sx, boxes[:, 1] * sy
        x1, y1 = x0 + boxes[:, 2] * sx, y0 + boxes[:, 3] * sy
        x0, x1 = np.clip(x0, 0, w), np.clip(x1, 0, w)
        y0, y1 = np.clip(y0, 0, h), np.clip(y1, 0, h)
        cxcywh = np.stack([(x0 + x1) / 2 / w, (y0 + y1) / 2 / h, (x1 - x0) / w, (y1 - y0) / h], 1)
        kp3d = self.objects.keypoints_3d.numpy().astype(np.float64)[labels]  # (n, 32, 3)
        cam = np.einsum("nij,nkj->nki", R, kp3d) + t[:, None, :]
        uvw = np.einsum("ij,nkj->nki", K, cam)
        uv = uvw[..., :2] / np.clip(uvw[..., 2:], 1e-6, None)
        kp = uv / np.array([w, h])
        return {
            "labels": torch.from_numpy(labels),
            "boxes": torch.tensor(cxcywh, dtype=torch.float32),
            "keypoints": torch.tensor(kp, dtype=torch.float32).reshape(n, 32, 2),
            "rotation": torch.tensor(R, dtype=torch.float32),
            "translation": torch.tensor(t, dtype=torch.float32),
            "obj_ids": torch.tensor([i.obj_id for i in inst], dtype=torch.int64),
            "visib_fract": torch.tensor([i.visib_fract for i in inst], dtype=torch.float32),
            "scene_id": torch.tensor(rec.scene_id),
            "im_id": torch.tensor(rec.im_id),
            "size": torch.tensor([h, w]),
        }

    def __getitem__(self, index: int):
        rec = self.records[index]
        try:
            rgb = read_image(rec.rgb_path)
        except ImageReadError as e:
            raise BOPFormatError(str(e)) from None
        rec.size = rgb.shape[:2]
        image = torch.from_numpy(np.array(rgb, np.uint8)).permute(2, 0, 1).float().div_(255.0)
        h, w = rgb.shape[:2]
        K = rec.K
        if self.image_size is not None and (h, w) != self.image_size:
            K = _resized_K(K, self.image_size[1] / w, self.image_size[0] / h)
            image = F.interpolate(image[None], size=self.image_size, mode="bilinear", align_corners=False,
                                  antialias=True)[0].clamp_(0, 1)
            h, w = self.image_size
        return image, torch.tensor(K, dtype=torch.float32), self._target(rec, K, h, w)


def _image_size(path: str) -> tuple[int, int]:
    """(H, W) of a PNG or JPEG from its header (no decode)."""
    with open(path, "rb") as f:
        head = f.read(32)
        if head.startswith(b"\x89PNG"):
            w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
            return h, w
    return read_image(path).shape[:2]


def collate(batch):
    """``[(image, K, target)] -> (images (B,3,H,W), K (B,3,3), [target])``; sizes must agree."""
    images, Ks, targets = zip(*batch)
    sizes = {tuple(im.shape) for im in images}
    if len(sizes) > 1:
        raise ValueError(f"images of different sizes {sorted(sizes)} in one batch; give the dataset an "
                         "image_size so they are resized to one size")
    return torch.stack(images), torch.stack(Ks), list(targets)
