"""The objects of a BOP dataset (``models/models_info.json`` + ``obj_*.ply``), in class order.

Label = index into :class:`BOPObjects`; sizes are in metres.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from ..geometry import box_keypoints
from .bop_annotations import BOPFormatError, int_key, load_json, number, numbers
from .ply import PlyFormatError, read_ply, sample_surface_points

__all__ = ["YCBV_OBJECT_NAMES", "YCBV_SYMMETRIC_NAMES", "BOPObjects", "ObjectInfo", "box_keypoints_3d"]

YCBV_OBJECT_NAMES = (
    "002_master_chef_can",
    "003_cracker_box",
    "004_sugar_box",
    "005_tomato_soup_can",
    "006_mustard_bottle",
    "007_tuna_fish_can",
    "008_pudding_box",
    "009_gelatin_box",
    "010_potted_meat_can",
    "011_banana",
    "019_pitcher_base",
    "021_bleach_cleanser",
    "024_bowl",
    "025_mug",
    "035_power_drill",
    "036_wood_block",
    "037_scissors",
    "040_large_marker",
    "051_large_clamp",
    "052_extra_large_clamp",
    "061_foam_brick",
)
"""YCB-V object names, in BOP obj_id order 1..21."""

YCBV_SYMMETRIC_NAMES = ("024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")
"""The objects PoseCNN's YCB-Video evaluation scores with ADD-S inside ADD(-S)."""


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
    ) -> BOPObjects:
        """Read ``models_info.json``. ``object_names`` (obj_id order) overrides the names;
        ``symmetric`` is a list of names, ``"models_info"`` (objects with any symmetry) or
        ``"auto"`` (PoseCNN's five for YCB-V, else ``"models_info"``)."""
        path = os.path.join(models_dir, "models_info.json")
        info = load_json(path)
        if not isinstance(info, dict) or not info:
            raise BOPFormatError(f"{path}: expected a non-empty object {{obj_id: info}}, got {type(info).__name__}")
        objects = []
        for key in sorted(info, key=lambda k: int_key(path, k, "obj_id")):
            obj_id, entry, where = int(key), info[key], f"{path}: obj_id {key}"
            if not isinstance(entry, dict):
                raise BOPFormatError(f"{where}: expected an object, got {type(entry).__name__}")
            diameter = number(where, entry, "diameter")
            if diameter <= 0:
                raise BOPFormatError(f"{where}: diameter must be positive, got {diameter}")
            box_min = np.array([number(where, entry, f"min_{a}") for a in "xyz"]) / 1000.0
            box_size = np.array([number(where, entry, f"size_{a}") for a in "xyz"]) / 1000.0
            discrete = []
            for i, s in enumerate(entry.get("symmetries_discrete", [])):
                m = np.array(numbers(f"{where}: symmetries_discrete[{i}]", s, 16), np.float64).reshape(4, 4)
                m[:3, 3] /= 1000.0
                discrete.append(m)
            continuous = []
            for i, s in enumerate(entry.get("symmetries_continuous", [])):
                w = f"{where}: symmetries_continuous[{i}]"
                if not isinstance(s, dict):
                    raise BOPFormatError(f"{w}: expected {{axis, offset}}, got {type(s).__name__}")
                axis = np.array(numbers(f"{w}: axis", s.get("axis"), 3))
                offset = np.array(numbers(f"{w}: offset", s.get("offset", [0, 0, 0]), 3)) / 1000.0
                continuous.append((axis, offset))
            model_path = os.path.join(models_dir, f"obj_{obj_id:06d}.ply")
            if not os.path.isfile(model_path):
                raise BOPFormatError(f"{model_path}: model file missing (models_info.json lists obj_id {obj_id})")
            name = entry.get("name", f"obj_{obj_id:06d}")
            objects.append(
                ObjectInfo(obj_id, str(name), diameter / 1000.0, box_min, box_size, model_path, discrete, continuous)
            )
        if (
            object_names is None
            and [o.obj_id for o in objects] == list(range(1, 22))
            and os.path.basename(os.path.dirname(os.path.abspath(models_dir))).startswith("ycbv")
        ):
            object_names = YCBV_OBJECT_NAMES
        if object_names is not None:
            if len(object_names) != len(objects):
                raise BOPFormatError(f"{path}: {len(objects)} objects, but {len(object_names)} object names were given")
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
