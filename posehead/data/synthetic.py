"""Synthetic scenes written in the BOP format: the embedded default dataset.

Eight multi-coloured objects (boxes, cylinders, a cone, a wedge, an L-block; three of them
symmetric — a can and a cone with continuous symmetry, a brick with discrete symmetries) are
placed at random poses in front of a camera with YCB-V's intrinsics scaled to the image size,
and drawn by a small numpy z-buffer rasteriser (flat-shaded triangles with per-face colours) on
a noisy gradient background. Occlusion, ``bbox_obj``, ``bbox_visib`` and ``visib_fract`` come
from the z-buffer masks, so the BOP loader reads these files exactly like real YCB-V.
The objects are ``synthetic_objects``, the drawing ``synthetic_render``; this module writes
the dataset.

Every image is drawn from its own seed (``SeedSequence(seed).spawn``), so output is
byte-identical for a seed whatever the number of worker processes.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import tempfile
import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from .ply import PlyMesh, write_ply
from .png import write_png
from .synthetic_objects import SYNTHETIC_OBJECTS, models_info_entry
from .synthetic_render import render_scene, scaled_intrinsics

__all__ = [
    "DEFAULT_CONFIG",
    "SynthConfig",
    "default_dataset_dir",
    "ensure_default_dataset",
    "generate_dataset",
]


@dataclass(frozen=True)
class SynthConfig:
    """What ``generate_dataset`` writes. ``size`` is (H, W).

    ``train_seed`` draws the training split from another seed than the test split: the test
    images stay those of ``seed`` and the training images are those a dataset of seed
    ``train_seed`` would have, so successive training runs can see fresh images while every run
    is scored on the same test split. ``None`` (or equal to ``seed``): both splits from ``seed``.
    """

    train_images: int = 400
    test_images: int = 200
    size: tuple[int, int] = (96, 128)
    seed: int = 0
    objects_per_image: tuple[int, int] = (3, 6)
    images_per_scene: int = 50
    train_split: str = "train_synt"
    test_split: str = "test"
    train_seed: int | None = None

    def __post_init__(self):
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if self.train_seed is not None and (
            isinstance(self.train_seed, bool) or not isinstance(self.train_seed, int) or self.train_seed < 0
        ):
            raise ValueError(f"train_seed must be a non-negative int or None, got {self.train_seed!r}")
        if self.train_seed == self.seed:
            object.__setattr__(self, "train_seed", None)  # the same images: one name, one cache folder
        if self.train_images < 0 or self.test_images < 0 or self.train_images + self.test_images == 0:
            raise ValueError(
                f"need a positive number of images, got train_images={self.train_images}, "
                f"test_images={self.test_images}"
            )
        if len(self.size) != 2 or min(self.size) < 16:
            raise ValueError(f"size must be (H, W) with both sides >= 16 pixels, got {self.size}")
        lo, hi = self.objects_per_image
        if not 1 <= lo <= hi <= len(SYNTHETIC_OBJECTS):
            raise ValueError(
                f"objects_per_image must satisfy 1 <= min <= max <= {len(SYNTHETIC_OBJECTS)}, "
                f"got {self.objects_per_image}"
            )
        if self.images_per_scene <= 0:
            raise ValueError(f"images_per_scene must be positive, got {self.images_per_scene}")

    def to_json(self) -> dict:
        """The fields as JSON values; ``train_seed`` only when set (the files of a dataset drawn
        from one seed stay as they were before it existed)."""
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}
        if d["train_seed"] is None:
            del d["train_seed"]
        return d


DEFAULT_CONFIG = SynthConfig()
"""The embedded default benchmark: 400 train + 200 test images of 128x96. Every image has its own
seed, so a config with more training images (``posehead report --train-images``) has the same test
split and its first 400 training images are these."""


def _render_job(args):
    """Render one image and write its PNG (in the worker: encoding in the parent process alone
    bounded a 16-core render of 48 000 images); return its annotations."""
    seq, h, w, opi, png_path = args
    rgb, gt, info = render_scene(seq, h, w, opi)
    write_png(png_path, rgb)
    return gt, info


def _write_json(path: str, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)


def generate_dataset(
    out: str | os.PathLike, config: SynthConfig = DEFAULT_CONFIG, *, workers: int | None = None, progress: bool = True
) -> str:
    """Write a BOP-format dataset to ``out`` (created; must be empty or absent). Returns ``out``."""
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
        info[str(i)] = models_info_entry(obj)
    _write_json(os.path.join(models, "models_info.json"), info)
    K = scaled_intrinsics(h, w)
    _write_json(
        os.path.join(out, "camera.json"),
        {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1], "depth_scale": 1.0, "height": h, "width": w},
    )
    splits = [(config.train_split, config.train_images), (config.test_split, config.test_images)]
    seqs = np.random.SeedSequence(config.seed).spawn(len(splits))
    if config.train_seed is not None:  # the training split of a dataset drawn from train_seed
        seqs[0] = np.random.SeedSequence(config.train_seed).spawn(len(splits))[0]
    jobs = []  # (split, scene, im_id, seed)
    for (split, count), seq in zip(splits, seqs):
        for j, s in enumerate(seq.spawn(count)):
            jobs.append((split, j // config.images_per_scene, j % config.images_per_scene, s))
    scenes: dict = {}
    args = []  # what each render job needs, its PNG's path included
    for split, scene, im_id, s in jobs:
        rgb_dir = os.path.join(out, split, f"{scene:06d}", "rgb")
        if (split, scene) not in scenes:
            os.makedirs(rgb_dir, exist_ok=True)
            scenes[(split, scene)] = ({}, {}, {})
        args.append((s, h, w, config.objects_per_image, os.path.join(rgb_dir, f"{im_id:06d}.png")))
    workers = workers if workers is not None else (os.cpu_count() or 1)
    pool = multiprocessing.Pool(workers) if workers > 1 and len(jobs) >= 32 else None
    results = pool.imap(_render_job, args, chunksize=8) if pool else map(_render_job, args)
    try:
        for (split, scene, im_id, _), (gt, gt_info) in tqdm(
            zip(jobs, results), total=len(jobs), desc=f"synth {os.path.basename(out)}", disable=not progress
        ):
            cam, gts, infos = scenes[(split, scene)]
            cam[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0}
            gts[str(im_id)] = gt
            infos[str(im_id)] = gt_info
    except BaseException:  # Ctrl-C, SIGTERM (posehead.cli.signals), a failed render: stop the workers now
        if pool:
            pool.terminate()
        raise
    finally:
        if pool:
            pool.close()
            pool.join()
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
                targets += [
                    {"im_id": int(im_id), "inst_count": c, "obj_id": o, "scene_id": scene}
                    for o, c in sorted(counts.items())
                ]
    if targets:
        _write_json(os.path.join(out, f"{config.test_split}_targets_bop19.json"), targets)
    _write_json(os.path.join(out, "posehead_synth.json"), {"generator": "posehead.data.synthetic", **config.to_json()})
    return out


def default_dataset_dir(config: SynthConfig = DEFAULT_CONFIG) -> str:
    """``$POSEHEAD_DATA`` or ``~/.cache/posehead``, plus a folder name that encodes the config."""
    base = os.environ.get("POSEHEAD_DATA") or os.path.join(os.path.expanduser("~"), ".cache", "posehead")
    h, w = config.size
    train_seed = "" if config.train_seed is None else f"-t{config.train_seed}"
    name = f"synthetic-v1-{w}x{h}-n{config.train_images}+{config.test_images}-s{config.seed}{train_seed}"
    return os.path.join(base, name)


def ensure_default_dataset(
    root: str | os.PathLike | None = None, config: SynthConfig = DEFAULT_CONFIG, *, progress: bool = True
) -> str:
    """The default synthetic dataset's folder, generating it first when missing or incomplete.

    Generation writes to a temporary sibling folder and renames it into place, so concurrent
    callers (e.g. several DDP ranks) and interrupted runs never see a half-written dataset."""
    root = os.fspath(root) if root is not None else default_dataset_dir(config)
    marker = os.path.join(root, "posehead_synth.json")
    if os.path.isfile(marker):
        return root
    if os.path.exists(root) and os.listdir(root):
        raise FileExistsError(
            f"{root}: exists but is not a complete posehead synthetic dataset "
            f"(no {os.path.basename(marker)}); remove it or pass another folder"
        )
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
