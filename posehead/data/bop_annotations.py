"""Reading and validating BOP annotation files: json helpers, scenes and keyframe lists.

Every json file of a split is validated when it is read, so a malformed file fails at once
with a ``BOPFormatError`` naming the file, image, instance and field; nothing half-loads.
Units are converted to metres here.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BOPFormatError",
    "ImageRecord",
    "Instance",
    "int_key",
    "load_json",
    "load_scene",
    "number",
    "numbers",
    "numbers_field",
    "read_keyframes",
]


class BOPFormatError(ValueError):
    """A missing or malformed dataset file; the message names the file, the entry and the field."""


# ----------------------------------------------------------------------------- json validation


def load_json(path: str):
    """The parsed json file; a missing or invalid file is a ``BOPFormatError`` naming it."""
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise BOPFormatError(f"{path}: file missing") from None
    except json.JSONDecodeError as e:
        raise BOPFormatError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None


def int_key(path: str, key: str, what: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise BOPFormatError(f"{path}: keys must be integer {what}s, got {key!r}") from None


def isnumber(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def number(where: str, entry: dict, key: str) -> float:
    if key not in entry:
        raise BOPFormatError(f"{where}: missing field {key}")
    if not isnumber(entry[key]):
        raise BOPFormatError(f"{where}: {key} must be a finite number, got {entry[key]!r}")
    return float(entry[key])


def numbers(where: str, value, n: int) -> list[float]:
    """``value`` is a list of ``n`` finite numbers; ``where`` ends with the field name."""
    if not isinstance(value, list):
        raise BOPFormatError(f"{where} must be a list of {n} numbers, got {type(value).__name__}")
    if len(value) != n:
        raise BOPFormatError(f"{where} must have {n} numbers, got {len(value)}")
    bad = [v for v in value if not isnumber(v)]
    if bad:
        raise BOPFormatError(f"{where} must contain finite numbers only, got {bad[0]!r}")
    return [float(v) for v in value]


def numbers_field(where: str, entry: dict, key: str, n: int) -> list[float]:
    if key not in entry:
        raise BOPFormatError(f"{where}: missing field {key}")
    return numbers(f"{where}: {key}", entry[key], n)


# ----------------------------------------------------------------------------- scenes


@dataclass
class Instance:
    """One annotated object instance of an image (scene_gt + scene_gt_info entries)."""

    obj_id: int
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    bbox_obj: np.ndarray  # (4,) x, y, w, h pixels
    bbox_visib: np.ndarray
    visib_fract: float


@dataclass
class ImageRecord:
    """One image of a split: its file, intrinsics and instances."""

    scene_id: int
    im_id: int
    rgb_path: str
    K: np.ndarray  # (3, 3)
    instances: list
    size: tuple | None = None  # (H, W) of the file, read lazily


def load_scene(scene_dir: str, scene_id: int, known_obj_ids: set[int]) -> list[ImageRecord]:
    """Validate and read one scene's three json files; every error names file, image, instance, field."""
    cam_path, gt_path, info_path = (
        os.path.join(scene_dir, n) for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
    )
    cams, gts, infos = load_json(cam_path), load_json(gt_path), load_json(info_path)
    for path, obj in ((cam_path, cams), (gt_path, gts), (info_path, infos)):
        if not isinstance(obj, dict):
            raise BOPFormatError(f"{path}: expected an object {{im_id: ...}}, got {type(obj).__name__}")
    rgb_dir = os.path.join(scene_dir, "rgb")
    try:
        rgb_files = {os.path.splitext(n)[0]: n for n in os.listdir(rgb_dir)}
    except FileNotFoundError:
        raise BOPFormatError(f"{rgb_dir}: image folder missing") from None
    records = []
    for key in sorted(gts, key=lambda k: int_key(gt_path, k, "image id")):
        im_id = int(key)
        if key not in cams:
            raise BOPFormatError(f"{cam_path}: image {im_id}: missing (scene_gt.json lists it)")
        cam = cams[key]
        if not isinstance(cam, dict):
            raise BOPFormatError(f"{cam_path}: image {im_id}: expected an object, got {type(cam).__name__}")
        K = np.array(numbers_field(f"{cam_path}: image {im_id}", cam, "cam_K", 9)).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BOPFormatError(
                f"{cam_path}: image {im_id}: cam_K focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}"
            )
        gt_list, info_list = gts[key], infos.get(key)
        if not isinstance(gt_list, list):
            raise BOPFormatError(
                f"{gt_path}: image {im_id}: expected a list of instances, got {type(gt_list).__name__}"
            )
        if info_list is None:
            raise BOPFormatError(f"{info_path}: image {im_id}: missing (scene_gt.json lists it)")
        if not isinstance(info_list, list) or len(info_list) != len(gt_list):
            got = len(info_list) if isinstance(info_list, list) else type(info_list).__name__
            raise BOPFormatError(
                f"{info_path}: image {im_id}: must list {len(gt_list)} instances like scene_gt.json, got {got}"
            )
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
                raise BOPFormatError(
                    f"{w_gt}: obj_id {obj_id} is not in models/models_info.json (known: {sorted(known_obj_ids)})"
                )
            R = np.array(numbers_field(w_gt, gt, "cam_R_m2c", 9)).reshape(3, 3)
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
                raise BOPFormatError(f"{w_gt}: cam_R_m2c is not a rotation matrix (R R^T != I or det < 0)")
            t = np.array(numbers_field(w_gt, gt, "cam_t_m2c", 3)) / 1000.0
            visib = number(w_info, info, "visib_fract")
            instances.append(
                Instance(
                    obj_id,
                    R,
                    t,
                    np.array(numbers_field(w_info, info, "bbox_obj", 4)),
                    np.array(numbers_field(w_info, info, "bbox_visib", 4)),
                    visib,
                )
            )
        name = rgb_files.get(f"{im_id:06d}")
        if name is None:
            raise BOPFormatError(
                f"{os.path.join(rgb_dir, f'{im_id:06d}.png')}: image file missing (scene_gt.json lists image {im_id})"
            )
        records.append(ImageRecord(scene_id, im_id, os.path.join(rgb_dir, name), K, instances))
    return records


def read_keyframes(path: str) -> set[tuple[int, int]]:
    """(scene_id, im_id) pairs from a YCB-V ``keyframe.txt`` ("0048/000001" lines) or a BOP
    ``test_targets_*.json`` (list of {scene_id, im_id, ...})."""
    if path.endswith(".json"):
        targets = load_json(path)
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
