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

import os
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from .bop_annotations import BOPFormatError, ImageRecord, load_scene, read_keyframes
from .bop_objects import BOPObjects
from .png import ImageReadError, read_image
from .target_batch import TargetBatch

__all__ = ["BOPDataset", "collate"]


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
            have = sorted(
                d for d in os.listdir(self.root) if os.path.isdir(os.path.join(self.root, d)) and d != "models"
            )
            raise BOPFormatError(f"{split_dir}: split folder missing (folders here: {have})")
        scene_ids = sorted(
            int(d) for d in os.listdir(split_dir) if d.isdigit() and os.path.isdir(os.path.join(split_dir, d))
        )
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
            records += load_scene(os.path.join(split_dir, name), s, known)
        if keyframes is not None:
            keyframes = os.fspath(keyframes)
            wanted = read_keyframes(keyframes)
            images = {(r.scene_id, r.im_id) for r in records}
            absent = sorted(wanted - images)
            if absent:
                raise BOPFormatError(
                    f"{keyframes}: {len(absent)} keyframes are not images of {split_dir}, "
                    f"first {absent[0][0]}/{absent[0][1]}"
                )
            records = [r for r in records if (r.scene_id, r.im_id) in wanted]
        if skip_empty:
            records = [
                r for r in records if any(i.visib_fract >= min_visib_fract and i.visib_fract > 0 for i in r.instances)
            ]
        self.records = records

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        return (
            f"BOPDataset({self.root!r}, split={self.split!r}, images={len(self)}, "
            f"objects={len(self.objects)}, image_size={self.image_size})"
        )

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

    def _target(self, rec: ImageRecord, K: np.ndarray, h: int, w: int) -> dict:
        # Invisible instances (visib_fract 0, bbox_visib -1s) are never targets: they have no box.
        inst = [i for i in rec.instances if i.visib_fract >= self.min_visib_fract and i.visib_fract > 0]
        n = len(inst)
        labels = np.array([self.objects.label_of(i.obj_id) for i in inst], np.int64)
        R = np.stack([i.R for i in inst]) if n else np.zeros((0, 3, 3))
        t = np.stack([i.t for i in inst]) if n else np.zeros((0, 3))
        assert rec.size is not None  # both callers read the file's size first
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
            image = F.interpolate(
                image[None], size=self.image_size, mode="bilinear", align_corners=False, antialias=True
            )[0].clamp_(0, 1)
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
    """``[(image, K, target)] -> (images (B,3,H,W), K (B,3,3), [target])``; sizes must agree. The
    targets are a :class:`~posehead.data.target_batch.TargetBatch` (a list that crosses from
    DataLoader workers as one tensor a field)."""
    images, Ks, targets = zip(*batch)
    sizes = {tuple(im.shape) for im in images}
    if len(sizes) > 1:
        raise ValueError(
            f"images of different sizes {sorted(sizes)} in one batch; give the dataset an "
            "image_size so they are resized to one size"
        )
    return torch.stack(images), torch.stack(Ks), TargetBatch(targets)
