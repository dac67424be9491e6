"""Evaluation: an oracle scores perfectly, units are right, CSV/JSON/table, the baseline, the CLI."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn

from posehead.data import BOPDataset, SynthConfig, generate_dataset
from posehead.engine import train
from posehead.evaluation import MeanPoseBaseline, evaluate_model, write_evaluation
from posehead.recipe import TrainConfig

TINY_MODEL = dict(d_model=32, n_heads=2, ffn_dim=64, encoder_layers=1, decoder_layers=2, num_objects=6, stem_channels=8)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> str:
    cfg = SynthConfig(train_images=6, test_images=4, size=(48, 64), seed=8, objects_per_image=(2, 4))
    return generate_dataset(tmp_path_factory.mktemp("eval") / "ds", cfg, workers=1, progress=False)


class Oracle(nn.Module):
    """Answers the ground truth of the images in dataset order (plus an offset on t), then
    empty queries; one decoy query per image with the wrong class and a low score."""

    def __init__(self, dataset, num_queries=8, offset=(0.0, 0.0, 0.0)):
        super().__init__()
        self.targets = [dataset.annotations(i)[1] for i in range(len(dataset))]
        self.C, self.N, self.offset, self.seen = len(dataset.objects), num_queries, torch.tensor(offset), 0

    def forward(self, images, K):
        B, C, N = images.shape[0], self.C, self.N
        logits = torch.full((B, N, C + 1), -5.0)
        logits[..., C] = 5.0  # no object
        R = torch.eye(3).expand(B, N, 3, 3).clone()
        t = torch.zeros(B, N, 3)
        for b in range(B):
            tg = self.targets[self.seen + b]
            n = len(tg["labels"])
            logits[b, torch.arange(n), tg["labels"]] = 10.0
            logits[b, torch.arange(n), C] = -5.0
            R[b, :n], t[b, :n] = tg["rotation"], tg["translation"] + self.offset
            decoy = (tg["labels"][0] + 1) % C if n else 0
            logits[b, N - 1, decoy], logits[b, N - 1, C] = 0.0, 0.0
        self.seen += B
        return {
            "pred_logits": logits,
            "pred_boxes": torch.full((B, N, 4), 0.5),
            "pred_keypoints": torch.zeros(B, N, 32, 2),
            "pred_rotation": R,
            "pred_translation": t,
        }


def test_oracle_scores_perfectly_and_a_2cm_shift_scores_0_8(data):
    test = BOPDataset(data, "test")
    perfect = evaluate_model(Oracle(test), test, batch_size=3, progress=False)
    s = perfect.summary()
    assert s["instances"] == sum(len(test.annotations(i)[1]["labels"]) for i in range(len(test))) > 0
    assert s["auc_add_s"] == pytest.approx(1.0, abs=1e-4) and s["auc_add_or_add_s"] == pytest.approx(1.0, abs=1e-4)
    assert s["accuracy_add_or_add_s_01d"] == 1.0 and s["detected_fraction"] == 1.0
    shifted = evaluate_model(Oracle(test, offset=(0.0, 0.02, 0.0)), test, batch_size=2, progress=False)
    asymmetric = ~test.objects.symmetric.numpy()[shifted.labels]
    assert asymmetric.any() and (~asymmetric).any()
    np.testing.assert_allclose(shifted.add_or_add_s[asymmetric], 0.02, atol=1e-5)  # ADD of a pure 2 cm shift
    assert (shifted.add_s <= shifted.add_or_add_s + 1e-9).all()
    for row in shifted.rows[:-1]:
        # n errors all equal to d = 2 cm: the toolbox's VOCap gives 1 - d/10cm + d/(10cm n)
        expect = 0.8 + 0.2 / row.count
        if not row.name.endswith("*"):
            assert row.auc_add_or_add_s == pytest.approx(expect, abs=1e-3)
        assert row.auc_add_s >= expect - 1e-3  # ADD-S <= ADD


def test_breakdown_puts_the_error_where_it_was_made(data, tmp_path):
    """A pure 2 cm shift across the optical axis: the true translation makes it perfect, the
    true rotation changes nothing, the rotation error is 0 and the translation error 20 mm / 0."""
    test = BOPDataset(data, "test")
    shifted = evaluate_model(Oracle(test, offset=(0.0, 0.02, 0.0)), test, batch_size=2, progress=False)
    s = shifted.summary()
    assert s["auc_add_or_add_s_true_translation"] == pytest.approx(1.0, abs=1e-4)
    assert s["auc_add_or_add_s"] < 0.99  # the 2 cm shift costs ADD(-S)
    assert s["auc_add_or_add_s_true_rotation"] == pytest.approx(s["auc_add_or_add_s"], abs=1e-9)
    assert s["median_rotation_error_deg"] == pytest.approx(0.0, abs=0.05)  # float32 rotations
    assert s["median_translation_error_xy_mm"] == pytest.approx(20.0, abs=1e-3)
    assert s["median_translation_error_z_mm"] == pytest.approx(0.0, abs=1e-3)
    sym = test.objects.symmetric.numpy()[shifted.labels]
    assert np.isnan(shifted.breakdown["rotation_deg"][sym]).all()  # not reported for symmetric classes
    assert np.isfinite(shifted.breakdown["rotation_deg"][~sym]).all()
    table = shifted.breakdown_table()
    assert "| AUC ADD(-S) with the true translation put in | 100.0 |" in table
    assert "| median translation error across / along the optical axis (mm) | 20.0 / 0.0 |" in table
    write_evaluation(shifted, str(tmp_path))
    assert "what the error is made of" in (tmp_path / "table.md").read_text()
    assert json.loads((tmp_path / "metrics.json").read_text())["median_translation_error_xy_mm"] == pytest.approx(20.0)


def test_written_csv_is_bop_format_in_millimetres(data, tmp_path):
    test = BOPDataset(data, "test")
    result = evaluate_model(Oracle(test), test, batch_size=4, progress=False)
    paths = write_evaluation(result, str(tmp_path), {"title": "oracle"})
    with open(paths["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    with open(os.path.join(data, "test", "000000", "scene_gt.json")) as f:
        gt = json.load(f)
    truth = {(int(im), g["obj_id"]): g for im, v in gt.items() for g in v}
    matched = 0
    for r in rows:
        R = np.array(r["R"].split(), float)
        t = np.array(r["t"].split(), float)
        assert R.shape == (9,) and t.shape == (3,) and float(r["time"]) >= 0
        g = truth.get((int(r["im_id"]), int(r["obj_id"])))
        if g is not None and float(r["score"]) > 0.9:
            np.testing.assert_allclose(t, g["cam_t_m2c"], atol=2e-3)  # mm, as scene_gt.json
            np.testing.assert_allclose(R, g["cam_R_m2c"], atol=1e-5)
            matched += 1
    assert matched == result.summary()["instances"]
    metrics = json.load(open(paths["json"]))
    assert metrics["auc_add_s"] == pytest.approx(1.0, abs=1e-4) and metrics["per_class"][-1]["name"] == "mean"
    table = open(paths["table"]).read()
    assert "| Object | AUC ADD-S | AUC ADD(-S) |" in table and "| **mean** | 100.0 | 100.0 |" in table


def test_mean_pose_baseline_predicts_the_training_means(data):
    train_set = BOPDataset(data, "train_synt")
    C = len(train_set.objects)
    base = MeanPoseBaseline.fit(train_set, C)
    sums, counts = torch.zeros(C, 3, dtype=torch.float64), torch.zeros(C)
    for i in range(len(train_set)):
        t = train_set.annotations(i)[1]
        for c, tr in zip(t["labels"], t["translation"]):
            sums[c] += tr.double()
            counts[c] += 1
    seen = counts > 0
    assert (~seen).any()  # this tiny split misses a class: it gets the overall mean
    torch.testing.assert_close(base.translation[seen], (sums / counts[:, None]).float()[seen])
    overall = (sums.sum(0) / counts.sum()).float()
    torch.testing.assert_close(base.translation[~seen], overall.expand(int((~seen).sum()), 3))
    R = base.rotation
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand(C, 3, 3), atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(C), atol=1e-5)
    out = base(torch.zeros(2, 3, 48, 64), torch.eye(3).expand(2, 3, 3))
    assert out["pred_logits"].argmax(-1)[0].tolist() == list(range(C))
    result = evaluate_model(base, BOPDataset(data, "test"), progress=False)
    assert result.summary()["detected_fraction"] == 1.0  # every class predicted in every image
    assert result.summary()["auc_add_s"] < 0.9


def test_cli_evaluates_a_checkpoint_and_the_baseline(data, tmp_path):
    cfg = TrainConfig(
        out=str(tmp_path / "run"),
        data=data,
        preset="baseline",
        model_overrides=TINY_MODEL,
        max_steps=2,
        batch_size=2,
        progress=False,
    )
    train(cfg)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = tmp_path / "eval"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "posehead",
            "evaluate",
            "--checkpoint",
            str(tmp_path / "run" / "last.pt"),
            "--split",
            "test",
            "--out",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "| Object | AUC ADD-S" in done.stdout
    m = json.load(open(out / "metrics.json"))
    assert m["preset"] == "baseline" and m["train_step"] == 2 and m["images"] == 4
    assert 0.0 <= m["auc_add_s"] <= 1.0 and os.path.getsize(out / "predictions.csv") > 0
    base = tmp_path / "base"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "posehead",
            "evaluate",
            "--mean-pose-baseline",
            "--data",
            data,
            "--out",
            str(base),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    b = json.load(open(base / "metrics.json"))
    assert b["predictor"] == "mean_pose_baseline" and b["detected_fraction"] == 1.0 and not math.isnan(b["auc_add_s"])
    bad = subprocess.run(
        # --out reuses the baseline's folder (evaluated above), so --overwrite: the missing file is the error
        [sys.executable, "-m", "posehead", "evaluate", "--checkpoint", str(tmp_path / "nope.pt")]
        + ["--out", str(base), "--overwrite"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert bad.returncode == 2 and "nope.pt: checkpoint file missing" in bad.stderr


def test_cli_evaluate_refuses_earlier_outputs_unless_overwrite(data, tmp_path, capsys):
    from posehead.cli import main as posehead_main

    out = tmp_path / "eval"
    args = ["evaluate", "--mean-pose-baseline", "--data", data, "--out", str(out), "--quiet"]
    assert posehead_main(args) == 0
    first = (out / "metrics.json").read_text()
    os.utime(out / "metrics.json", (0, 0))
    capsys.readouterr()
    assert posehead_main([*args, "--max-images", "1"]) == 2
    err = capsys.readouterr().err
    assert "already holds" in err and "metrics.json" in err and "--overwrite" in err
    assert (out / "metrics.json").read_text() == first and os.path.getmtime(out / "metrics.json") == 0
    assert posehead_main([*args, "--max-images", "1", "--overwrite"]) == 0
    assert json.loads((out / "metrics.json").read_text())["images"] == 1


def test_a_checkpoint_whose_settings_do_not_fit_its_weights_is_a_clear_error(data, tmp_path, capsys):
    from posehead.checkpoint import build_model_from_checkpoint, load_checkpoint
    from posehead.cli import main as posehead_main

    cfg = TrainConfig(
        out=str(tmp_path / "run"),
        data=data,
        preset="baseline",
        model_overrides=TINY_MODEL,
        max_steps=1,
        batch_size=2,
        progress=False,
    )
    train(cfg)
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    ckpt["model_config"]["overrides"] = {**TINY_MODEL, "d_model": 48, "decoder_layers": 3}  # edited by hand
    torch.save(ckpt, tmp_path / "edited.pt")
    with pytest.raises(ValueError, match="do not fit") as info:
        build_model_from_checkpoint(ckpt, "edited.pt")
    message = str(info.value)
    assert "edited.pt" in message and "d_model" in message and "decoder.layers.2" in message
    assert "shape" in message and "missing" in message and message.count("\n") < 8
    assert posehead_main(["evaluate", "--checkpoint", str(tmp_path / "edited.pt"), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "do not fit" in err and "Traceback" not in err and len(err.splitlines()) < 8


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_cli_device_that_cannot_be_used_is_a_clear_error(data, tmp_path, capsys):
    # --device tpu ended in torch.device's RuntimeError traceback, and evaluate --device cuda on a
    # machine without CUDA in an AssertionError ("Torch not compiled with CUDA enabled")
    from posehead.cli import main as posehead_main

    args = ["evaluate", "--mean-pose-baseline", "--data", data, "--quiet"]
    with pytest.raises(SystemExit):
        posehead_main([*args, "--out", str(tmp_path / "a"), "--device", "tpu"])
    assert "argument --device: expected auto, cpu, cuda or cuda:N, got 'tpu'" in capsys.readouterr().err
    assert posehead_main([*args, "--out", str(tmp_path / "b"), "--device", "cuda"]) == 2
    assert "--device cuda: CUDA is not available here" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        posehead_main(["train", "--data", data, "--out", str(tmp_path / "c"), "--max-steps", "1", "--device", "gpu"])
    assert "argument --device: expected auto, cpu, cuda or cuda:N, got 'gpu'" in capsys.readouterr().err
    from posehead.distributed import resolve_device  # posehead report's training and evaluation device

    with pytest.raises(ValueError, match="--device cuda: CUDA is not available here"):
        resolve_device("cuda")


def test_evaluate_model_takes_zero_images_and_refuses_a_negative_count(data):
    test = BOPDataset(data, "test")
    model = Oracle(test)
    empty = evaluate_model(model, test, max_images=0, progress=False)
    assert empty.images == 0 and empty.labels.size == 0 and math.isnan(empty.summary()["auc_add_s"])
    # max_images=-1 was range(-1): silently no image at all
    with pytest.raises(ValueError, match="max_images must be None or an int >= 0, got -1"):
        evaluate_model(model, test, max_images=-1, progress=False)
