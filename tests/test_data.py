"""The BOP loader and the synthetic generator (PLY and PNG files: ``test_data_files.py``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil

import numpy as np
import pytest
import torch

from posehead import geometry
from posehead.data import (
    BOPDataset,
    BOPFormatError,
    PlyMesh,
    SynthConfig,
    collate,
    default_dataset_dir,
    ensure_default_dataset,
    generate_dataset,
    read_keyframes,
    write_ply,
)
from posehead.data.bop_objects import YCBV_OBJECT_NAMES, YCBV_SYMMETRIC_NAMES, BOPObjects

TINY = SynthConfig(train_images=6, test_images=3, size=(48, 64), seed=3, images_per_scene=4)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> str:
    return generate_dataset(tmp_path_factory.mktemp("tiny") / "ds", TINY, workers=1, progress=False)


def _copy(tiny: str, tmp_path) -> str:
    dst = tmp_path / "copy"
    shutil.copytree(tiny, dst)
    return str(dst)


def _edit_json(path: str, fn) -> None:
    with open(path) as f:
        obj = json.load(f)
    fn(obj)
    with open(path, "w") as f:
        json.dump(obj, f)


def _tree_digest(root: str) -> str:
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in sorted(os.walk(root)):
        dirnames.sort()
        for name in sorted(filenames):
            p = os.path.join(dirpath, name)
            h.update(os.path.relpath(p, root).encode())
            with open(p, "rb") as f:
                h.update(f.read())
    return h.hexdigest()


# ----------------------------------------------------------------------------- loader on good data


def test_items_have_documented_shapes_and_ranges(tiny):
    ds = BOPDataset(tiny, "train_synt")
    assert len(ds) == 6
    C = len(ds.objects)
    assert C == 8 and ds.objects.symmetric.sum() == 3
    for i in range(len(ds)):
        image, K, t = ds[i]
        assert image.shape == (3, 48, 64) and image.dtype == torch.float32
        assert 0 <= image.min() and image.max() <= 1
        assert K.shape == (3, 3) and K[2, 2] == 1
        n = len(t["labels"])
        assert t["labels"].dtype == torch.int64 and ((t["labels"] >= 0) & (t["labels"] < C)).all()
        assert t["boxes"].shape == (n, 4) and t["keypoints"].shape == (n, 32, 2)
        assert t["rotation"].shape == (n, 3, 3) and t["translation"].shape == (n, 3)
        assert ((t["boxes"] >= 0) & (t["boxes"] <= 1)).all()
        assert (t["visib_fract"] >= 0.1).all()
        eye = t["rotation"] @ t["rotation"].transpose(-1, -2)
        torch.testing.assert_close(eye, torch.eye(3).expand(n, 3, 3), atol=1e-5, rtol=0)
        assert ((t["translation"][:, 2] > 0.5) & (t["translation"][:, 2] < 1.5)).all()  # metres, not mm
        assert t["labels"].unique().numel() == n  # each object at most once per image


def test_keypoints_are_the_projected_model_box(tiny):
    ds = BOPDataset(tiny, "train_synt")
    image, K, t = ds[1]
    H, W = image.shape[1:]
    kp3d = ds.objects.keypoints_3d[t["labels"]]  # (n, 32, 3)
    cam = geometry.transform_points(kp3d, t["rotation"], t["translation"])
    expect = geometry.project(cam, K) / torch.tensor([W, H])
    torch.testing.assert_close(t["keypoints"], expect, atol=1e-5, rtol=0)


def test_silhouettes_lie_inside_the_projected_3d_box(tiny):
    """bbox_obj (from the z-buffer) lies within the projected 3D box, bbox_visib within bbox_obj:
    checks the rasteriser, the poses and the intrinsics against each other."""
    ds = BOPDataset(tiny, "train_synt", min_visib_fract=0.0, box="obj")
    dv = BOPDataset(tiny, "train_synt", min_visib_fract=0.0, box="visib")
    checked = 0
    for i in range(len(ds)):
        image, _, t = ds[i]
        _, _, tv = dv[i]
        H, W = image.shape[1:]
        kp = t["keypoints"] * torch.tensor([W, H])
        lo = kp.amin(1).clamp(0, None)
        hi = torch.minimum(kp.amax(1), torch.tensor([W, H], dtype=kp.dtype))
        xyxy = geometry.box_cxcywh_to_xyxy(t["boxes"]) * torch.tensor([W, H, W, H])
        visib = geometry.box_cxcywh_to_xyxy(tv["boxes"]) * torch.tensor([W, H, W, H])
        ok = tv["visib_fract"] > 0
        assert (xyxy[:, :2] >= lo - 1.0).all() and (xyxy[:, 2:] <= hi + 1.0).all()
        assert (visib[ok, :2] >= xyxy[ok, :2] - 1e-4).all() and (visib[ok, 2:] <= xyxy[ok, 2:] + 1e-4).all()
        checked += int(ok.sum())
    assert checked > 10


def test_visibility_threshold_filters_instances(tiny):
    everything = BOPDataset(tiny, "train_synt", min_visib_fract=0.0)
    half = BOPDataset(tiny, "train_synt", min_visib_fract=0.5)
    n_all = sum(len(everything.annotations(i)[1]["labels"]) for i in range(len(everything)))
    n_half = 0
    for i in range(len(half)):
        t = half.annotations(i)[1]
        assert (t["visib_fract"] >= 0.5).all()
        n_half += len(t["labels"])
    raw = invisible = 0
    for scene in os.listdir(os.path.join(tiny, "train_synt")):
        with open(os.path.join(tiny, "train_synt", scene, "scene_gt_info.json")) as f:
            info = json.load(f)
        raw += sum(1 for v in info.values() for inst in v if inst["visib_fract"] >= 0.5)
        invisible += sum(1 for v in info.values() for inst in v if inst["visib_fract"] == 0)
    assert n_half == raw < n_all
    total = sum(len(r.instances) for r in everything.records)
    assert n_all == total - invisible  # invisible instances never become targets (they have no box)
    for i in range(len(everything)):
        assert (everything.annotations(i)[1]["boxes"][:, 2:] > 0).all()


def test_annotations_equal_getitem_targets(tiny):
    ds = BOPDataset(tiny, "test", image_size=(24, 32))
    for i in range(len(ds)):
        _, K, t = ds[i]
        K2, t2 = ds.annotations(i)
        torch.testing.assert_close(K, torch.tensor(K2, dtype=torch.float32))
        for k in t:
            torch.testing.assert_close(t[k], t2[k])


def test_resizing_scales_K_and_keeps_normalised_targets(tiny):
    a = BOPDataset(tiny, "train_synt")
    b = BOPDataset(tiny, "train_synt", image_size=(96, 160))
    ia, Ka, ta = a[2]
    ib, Kb, tb = b[2]
    assert ib.shape == (3, 96, 160)
    torch.testing.assert_close(Kb[0], Ka[0] * 160 / 64)
    torch.testing.assert_close(Kb[1], Ka[1] * 96 / 48)
    torch.testing.assert_close(tb["keypoints"], ta["keypoints"], atol=1e-5, rtol=0)
    torch.testing.assert_close(tb["boxes"], ta["boxes"], atol=1e-5, rtol=0)
    torch.testing.assert_close(tb["translation"], ta["translation"])


def test_collate_stacks_and_rejects_mixed_sizes(tiny):
    ds = BOPDataset(tiny, "train_synt")
    images, K, targets = collate([ds[0], ds[1], ds[2]])
    assert images.shape == (3, 3, 48, 64) and K.shape == (3, 3, 3) and len(targets) == 3
    big = BOPDataset(tiny, "train_synt", image_size=(24, 32))
    with pytest.raises(ValueError, match="image_size"):
        collate([ds[0], big[0]])


def test_keyframes_select_images(tiny, tmp_path):
    kf = tmp_path / "keyframe.txt"
    kf.write_text("0000/000002\n0001/000001\n\n")
    ds = BOPDataset(tiny, "train_synt", keyframes=kf)
    assert [(r.scene_id, r.im_id) for r in ds.records] == [(0, 2), (1, 1)]
    targets = os.path.join(tiny, "test_targets_bop19.json")
    assert len(BOPDataset(tiny, "test", keyframes=targets)) == 3
    assert read_keyframes(targets) == {(0, i) for i in range(3)}


def test_symmetric_set_auto_and_explicit(tiny):
    objects = BOPObjects.from_models_dir(os.path.join(tiny, "models"))
    assert [n for n, s in zip(objects.names, objects.symmetric) if s] == ["soup_can", "brick", "bowl"]
    objects = BOPObjects.from_models_dir(os.path.join(tiny, "models"), symmetric=["mug"])
    assert objects.symmetric.tolist() == [n == "mug" for n in objects.names]
    with pytest.raises(ValueError, match="teapot"):
        BOPObjects.from_models_dir(os.path.join(tiny, "models"), symmetric=["teapot"])
    assert len(YCBV_OBJECT_NAMES) == 21 and set(YCBV_SYMMETRIC_NAMES) <= set(YCBV_OBJECT_NAMES)


def test_ycbv_names_and_posecnn_symmetries(tmp_path):
    root = tmp_path / "ycbv"
    models = root / "models"
    models.mkdir(parents=True)
    mesh = PlyMesh(np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0], [0, 0, 50.0]]), np.array([[0, 1, 2], [0, 1, 3]]))
    info = {}
    for i in range(1, 22):
        write_ply(models / f"obj_{i:06d}.ply", mesh)
        info[str(i)] = {
            "diameter": 70.7,
            "min_x": 0,
            "min_y": 0,
            "min_z": 0,
            "size_x": 50,
            "size_y": 50,
            "size_z": 50,
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        }
    (models / "models_info.json").write_text(json.dumps(info))
    objects = BOPObjects.from_models_dir(str(models))
    assert objects.names == list(YCBV_OBJECT_NAMES)
    assert [n for n, s in zip(objects.names, objects.symmetric) if s] == list(YCBV_SYMMETRIC_NAMES)
    assert BOPObjects.from_models_dir(str(models), symmetric="models_info").symmetric.all()


def test_model_points_lie_on_the_model_box(tiny):
    objects = BOPObjects.from_models_dir(os.path.join(tiny, "models"))
    pts = objects.model_points(500)
    assert pts.shape == (8, 500, 3)
    for c, o in enumerate(objects.objects):
        lo, hi = torch.tensor(o.box_min), torch.tensor(o.box_min + o.box_size)
        assert (pts[c] >= lo - 1e-6).all() and (pts[c] <= hi + 1e-6).all()
        span = pts[c].amax(0) - pts[c].amin(0)
        assert (span > 0.8 * torch.tensor(o.box_size, dtype=torch.float32)).all()
        assert pts[c].norm(dim=-1).max() <= o.diameter


# ----------------------------------------------------------------------------- loader on broken data


def _scene_file(root: str, name: str) -> str:
    return os.path.join(root, "train_synt", "000001", name)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda gt: gt["1"][0].pop("cam_R_m2c"), r"scene_gt\.json: image 1, instance 0: missing field cam_R_m2c"),
        (
            lambda gt: gt["0"][1].__setitem__("cam_R_m2c", [1, 0, 0, 0, 1, 0]),
            r"scene_gt\.json: image 0, instance 1: cam_R_m2c must have 9 numbers, got 6",
        ),
        (
            lambda gt: gt["1"][0].__setitem__("cam_t_m2c", [1, "x", 3]),
            r"scene_gt\.json: image 1, instance 0: cam_t_m2c must contain finite numbers only",
        ),
        (lambda gt: gt["0"][0].__setitem__("obj_id", 99), r"scene_gt\.json: image 0, instance 0: obj_id 99"),
        (
            lambda gt: gt["0"][0].__setitem__("cam_R_m2c", [2, 0, 0, 0, 1, 0, 0, 0, 1]),
            r"scene_gt\.json: image 0, instance 0: cam_R_m2c is not a rotation",
        ),
        (
            lambda gt: gt["0"].append(
                {"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 900]}
            ),
            r"scene_gt_info\.json: image 0: must list \d+ instances like scene_gt\.json",
        ),
    ],
)
def test_broken_scene_gt_names_file_image_instance_and_field(tiny, tmp_path, edit, match):
    root = _copy(tiny, tmp_path)
    _edit_json(_scene_file(root, "scene_gt.json"), edit)
    with pytest.raises(BOPFormatError, match=match) as info:
        BOPDataset(root, "train_synt")
    assert os.path.join("train_synt", "000001") in str(info.value)  # the full path of the file


def test_broken_camera_and_info_files(tiny, tmp_path):
    root = _copy(tiny, tmp_path)
    _edit_json(_scene_file(root, "scene_camera.json"), lambda c: c["1"].__setitem__("cam_K", [1, 2, 3]))
    with pytest.raises(BOPFormatError, match=r"scene_camera\.json: image 1: cam_K must have 9 numbers, got 3"):
        BOPDataset(root, "train_synt")
    root = _copy(tiny, tmp_path / "b")
    _edit_json(_scene_file(root, "scene_gt_info.json"), lambda c: c["0"][0].pop("visib_fract"))
    with pytest.raises(BOPFormatError, match=r"scene_gt_info\.json: image 0, instance 0: missing field visib_fract"):
        BOPDataset(root, "train_synt")
    root = _copy(tiny, tmp_path / "c")
    _edit_json(_scene_file(root, "scene_camera.json"), lambda c: c.pop("1"))
    with pytest.raises(BOPFormatError, match=r"scene_camera\.json: image 1: missing"):
        BOPDataset(root, "train_synt")


def test_missing_or_invalid_files_are_named(tiny, tmp_path):
    root = _copy(tiny, tmp_path)
    os.remove(_scene_file(root, os.path.join("rgb", "000001.png")))
    with pytest.raises(BOPFormatError, match=r"000001[/\\]rgb[/\\]000001\.png: image file missing"):
        BOPDataset(root, "train_synt")
    root = _copy(tiny, tmp_path / "b")
    with open(_scene_file(root, "scene_gt.json"), "w") as f:
        f.write('{"0": [')
    with pytest.raises(BOPFormatError, match=r"scene_gt\.json: not valid JSON"):
        BOPDataset(root, "train_synt")
    root = _copy(tiny, tmp_path / "c")
    os.remove(os.path.join(root, "models", "models_info.json"))
    with pytest.raises(BOPFormatError, match=r"models_info\.json: file missing"):
        BOPDataset(root, "train_synt")
    root = _copy(tiny, tmp_path / "d")
    _edit_json(os.path.join(root, "models", "models_info.json"), lambda m: m["3"].pop("size_y"))
    with pytest.raises(BOPFormatError, match=r"models_info\.json: obj_id 3: missing field size_y"):
        BOPDataset(root, "train_synt")
    root = _copy(tiny, tmp_path / "e")
    os.remove(os.path.join(root, "models", "obj_000002.ply"))
    with pytest.raises(BOPFormatError, match=r"obj_000002\.ply: model file missing"):
        BOPDataset(root, "train_synt")
    with pytest.raises(BOPFormatError, match=r"split folder missing .*test"):
        BOPDataset(tiny, "train_pbr")


def test_corrupt_image_fails_when_read_naming_the_file(tiny, tmp_path):
    root = _copy(tiny, tmp_path)
    path = _scene_file(root, os.path.join("rgb", "000000.png"))
    with open(path, "r+b") as f:
        f.truncate(60)
    ds = BOPDataset(root, "train_synt")
    idx = next(i for i, r in enumerate(ds.records) if r.rgb_path == path)
    with pytest.raises(BOPFormatError, match=r"000000\.png"):
        ds[idx]
    ds[(idx + 1) % len(ds)]  # the others still load


def test_bad_keyframe_lines_are_named(tiny, tmp_path):
    kf = tmp_path / "keyframe.txt"
    kf.write_text("0000/000001\n48-1\n")
    with pytest.raises(BOPFormatError, match=r"keyframe\.txt: line 2: expected 'scene/image'"):
        BOPDataset(tiny, "train_synt", keyframes=kf)
    kf.write_text("0007/000001\n")
    with pytest.raises(BOPFormatError, match=r"keyframe\.txt: 1 keyframes are not images .* first 7/1"):
        BOPDataset(tiny, "train_synt", keyframes=kf)


def test_bad_arguments_are_rejected(tiny):
    with pytest.raises(ValueError, match="box"):
        BOPDataset(tiny, "test", box="mask")
    with pytest.raises(ValueError, match="min_visib_fract"):
        BOPDataset(tiny, "test", min_visib_fract=1.5)
    with pytest.raises(ValueError, match="image_size"):
        BOPDataset(tiny, "test", image_size=(0, 10))


# ----------------------------------------------------------------------------- synthetic generator


def test_generation_is_deterministic_for_a_seed(tiny, tmp_path):
    again = generate_dataset(tmp_path / "again", TINY, workers=1, progress=False)
    assert _tree_digest(again) == _tree_digest(tiny)
    other = generate_dataset(tmp_path / "other", SynthConfig(**{**TINY.__dict__, "seed": 4}), workers=1, progress=False)
    assert _tree_digest(other) != _tree_digest(tiny)


def test_train_seed_draws_fresh_training_images_and_keeps_the_test_split(tiny, tmp_path):
    fresh = generate_dataset(tmp_path / "fresh", dataclasses.replace(TINY, train_seed=9), workers=1, progress=False)
    seed9 = generate_dataset(tmp_path / "seed9", dataclasses.replace(TINY, seed=9), workers=1, progress=False)
    # the test split (images and annotations) is seed 3's, the training split seed 9's
    assert _tree_digest(os.path.join(fresh, "test")) == _tree_digest(os.path.join(tiny, "test"))
    assert _tree_digest(os.path.join(fresh, "train_synt")) == _tree_digest(os.path.join(seed9, "train_synt"))
    assert _tree_digest(os.path.join(fresh, "train_synt")) != _tree_digest(os.path.join(tiny, "train_synt"))
    with open(os.path.join(fresh, "posehead_synth.json")) as f:
        assert json.load(f)["train_seed"] == 9
    # its own cache folder; the benchmark's own seed is the same dataset and the same folder
    assert default_dataset_dir(dataclasses.replace(TINY, train_seed=9)) != default_dataset_dir(TINY)
    assert default_dataset_dir(dataclasses.replace(TINY, train_seed=TINY.seed)) == default_dataset_dir(TINY)
    with pytest.raises(ValueError, match=r"train_seed must be a non-negative int or None, got 1\.5"):
        SynthConfig(train_seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="train_seed must be a non-negative int or None, got -1"):
        SynthConfig(train_seed=-1)
    with pytest.raises(ValueError, match="seed must be a non-negative int, got -2"):
        SynthConfig(seed=-2)


def test_generation_does_not_depend_on_worker_count(tmp_path):
    cfg = SynthConfig(train_images=30, test_images=4, size=(24, 32), seed=1)
    one = generate_dataset(tmp_path / "one", cfg, workers=1, progress=False)
    two = generate_dataset(tmp_path / "two", cfg, workers=2, progress=False)
    assert _tree_digest(one) == _tree_digest(two)


def test_generator_refuses_a_non_empty_folder_and_bad_configs(tiny):
    with pytest.raises(FileExistsError, match="not empty"):
        generate_dataset(tiny, TINY, progress=False)
    with pytest.raises(ValueError, match="objects_per_image"):
        SynthConfig(objects_per_image=(0, 3))
    with pytest.raises(ValueError, match="size"):
        SynthConfig(size=(8, 8))


def test_ensure_default_dataset_generates_once(tmp_path):
    cfg = SynthConfig(train_images=3, test_images=2, size=(24, 32))
    root = ensure_default_dataset(tmp_path / "default", cfg, progress=False)
    marker = os.path.join(root, "posehead_synth.json")
    stamp = os.stat(marker).st_mtime_ns
    assert ensure_default_dataset(root, cfg, progress=False) == root
    assert os.stat(marker).st_mtime_ns == stamp
    assert len(BOPDataset(root, "train_synt")) == 3 and len(BOPDataset(root, "test")) == 2
    partial = tmp_path / "partial"
    (partial / "models").mkdir(parents=True)
    with pytest.raises(FileExistsError, match="not a complete"):
        ensure_default_dataset(partial, cfg, progress=False)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-synth-")]


def test_sigterm_stops_posehead_synth_and_its_render_workers(tmp_path):
    """SIGTERM to ``posehead synth`` (a scheduler's time limit) ends it with exit code 143 and a
    line, and its render workers with it: none is left running orphaned."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "synth"
    cmd = [sys.executable, "-m", "posehead", "synth", "--out", str(out), "--images", "5000", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not any(out.glob("*/*/rgb/*.png")):  # the workers are rendering
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "posehead synth: terminated (SIGTERM)" in err
    time.sleep(0.5)
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
    assert not left, left
