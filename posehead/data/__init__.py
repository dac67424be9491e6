"""Datasets: the BOP-format loader and the synthetic BOP-format scene generator.

from posehead.data import BOPDataset, collate, ensure_default_dataset
root = ensure_default_dataset()                 # generates ~/.cache/posehead/... once
train = BOPDataset(root, "train_synt")
images, K, targets = collate([train[0], train[1]])
"""

from .bop import BOPDataset, collate
from .bop_annotations import BOPFormatError, read_keyframes
from .bop_objects import YCBV_OBJECT_NAMES, YCBV_SYMMETRIC_NAMES, BOPObjects, ObjectInfo, box_keypoints_3d
from .ply import PlyFormatError, PlyMesh, read_ply, sample_surface_points, write_ply
from .png import ImageReadError, read_image, read_png, write_png
from .synthetic import DEFAULT_CONFIG, SynthConfig, default_dataset_dir, ensure_default_dataset, generate_dataset
from .synthetic_objects import SYNTHETIC_OBJECTS
from .synthetic_render import YCBV_K, scaled_intrinsics

__all__ = [
    "BOPDataset",
    "BOPFormatError",
    "BOPObjects",
    "ObjectInfo",
    "YCBV_OBJECT_NAMES",
    "YCBV_SYMMETRIC_NAMES",
    "box_keypoints_3d",
    "collate",
    "read_keyframes",
    "PlyFormatError",
    "PlyMesh",
    "read_ply",
    "sample_surface_points",
    "write_ply",
    "ImageReadError",
    "read_image",
    "read_png",
    "write_png",
    "DEFAULT_CONFIG",
    "SYNTHETIC_OBJECTS",
    "YCBV_K",
    "SynthConfig",
    "default_dataset_dir",
    "ensure_default_dataset",
    "generate_dataset",
    "scaled_intrinsics",
]
