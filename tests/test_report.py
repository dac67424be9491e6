"""``posehead report`` end to end on a tiny generated dataset: files, and numbers that agree
with what they claim (parameters = sum of numel, FLOPs = a recount, fps = batch / median)."""

from __future__ import annotations

import json
import math
import os
import shutil

import pytest
import torch
from report_cases import FAST_REPORT, TINY_MODEL, set_args

import posehead
from posehead.checkpoint import build_model_from_checkpoint, load_checkpoint
from posehead.cli import main as posehead_main
from posehead.data import SynthConfig, generate_dataset
from posehead.measure import count_model_flops
from posehead.report import model_specs
from posehead.report_format import format_markdown, pct_text

TINY = set_args(TINY_MODEL)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    generate_dataset(root, SynthConfig(train_images=8, test_images=4, size=(32, 48), seed=3), workers=1, progress=False)
    return str(root)


def _report_args(data, out, *extra):
    return [
        "report",
        "--data",
        data,
        "--out",
        str(out),
        "--presets",
        "baseline",
        "--steps-per-model",
        "3",
        *FAST_REPORT,
        *TINY,
        *extra,
    ]


@pytest.fixture(scope="module")
def tiny_report(tiny_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert posehead_main(_report_args(tiny_data, out)) == 0
    return out


def _finite_numbers(obj, path="report"):
    """Every number in a JSON tree is finite (NaN / inf are not valid JSON anyway)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite_numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _finite_numbers(v, f"{path}[{i}]")
    elif isinstance(obj, float):
        assert math.isfinite(obj), path


def test_writes_markdown_json_and_plots(tiny_report):
    for name in ("report.md", "report.json", "accuracy_vs_fps.png", "flops_params.png"):
        assert (tiny_report / name).is_file() and (tiny_report / name).stat().st_size > 0, name
    for png in ("accuracy_vs_fps.png", "flops_params.png"):
        assert (tiny_report / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (tiny_report / "report.md").read_text()
    assert (
        "| model | attention | AUC ADD-S | AUC ADD(-S) | ADD(-S) < 0.1d | × floor | other-seed test | params | "
        "FLOPs | fps (CPU, batch 1) |"
    ) in md
    assert "| baseline | global (enc + dec) |" in md
    assert "3 optimiser steps per model" in md and "1 torch thread(s)" in md
    assert "**ADD-S** the mean distance from each predicted point to the nearest true one" in md  # the definitions
    row = next(line for line in md.splitlines() if line.startswith("| baseline |"))
    report = json.loads((tiny_report / "report.json").read_text())
    # what the error is made of: one row per model and the floor, from report.json's numbers
    acc = report["models"][0]["accuracy"]
    breakdown = md.split("## What the error is made of", 1)[1]
    b_row = next(line for line in breakdown.splitlines() if line.startswith("| baseline |"))
    assert b_row.startswith(
        f"| baseline | {pct_text(acc['auc_add_or_add_s'])} | {pct_text(acc['auc_add_or_add_s_true_rotation'])} |"
    )
    assert "| *mean training pose* |" in breakdown
    model_auc, floor_auc = report["models"][0]["accuracy"]["auc_add_s"], report["floor"]["auc_add_s"]
    if floor_auc > 0:
        assert f"| {model_auc / floor_auc:.1f}× |" in row and (("below the floor" in row) == (model_auc <= floor_auc))
    else:  # a floor of zero has no ratio
        assert "| - |" in row


def test_json_numbers_are_finite_and_consistent(tiny_report):
    report = json.loads((tiny_report / "report.json").read_text())
    _finite_numbers(report)
    s = report["settings"]
    assert s["environment"]["torch"] == str(torch.__version__) and s["environment"]["threads"] == 1
    assert s["dataset"]["image_size"] == [32, 48] and s["dataset"]["train_images"] == 8
    assert s["steps_per_model"] == 3 and s["batch_size"] == 2 and s["date"]
    (m,) = report["models"]
    assert m["status"] == "done" and m["key"] == "baseline" and m["training"]["steps"] == 3

    model = build_model_from_checkpoint(load_checkpoint(m["training"]["checkpoint"]))
    assert m["params"] == sum(p.numel() for p in model.parameters())
    images, K = torch.rand(1, 3, 32, 48), torch.eye(3)[None]
    assert m["flops"]["total"] == count_model_flops(model, images, K)["total"] > 0
    assert m["flops"]["total"] == sum(m["flops"]["by_op"].values())

    assert [(f["device"], f["batch"]) for f in m["fps"]][:2] == [("cpu", 1), ("cpu", 2)]
    for f in m["fps"]:
        assert f["fps"] == pytest.approx(f["batch"] / f["median_s"])
        assert f["threads"] == 1 and f["runs"] >= 5 and f["dtype"] in ("float32", "bfloat16", "float16")
    acc = m["accuracy"]
    for key in ("auc_add_s", "auc_add_or_add_s", "accuracy_add_or_add_s_01d"):
        assert 0.0 <= acc[key] <= 1.0
    assert acc["auc_add_or_add_s"] <= acc["auc_add_s"] + 1e-9  # ADD >= ADD-S, so its AUC is lower
    assert acc["images"] == 4
    assert 0.0 <= report["floor"]["auc_add_s"] <= 1.0


def test_onnxruntime_fps_beside_pytorch(tiny_report):
    """The model exported to ONNX, checked against PyTorch, timed in ONNX Runtime at the PyTorch
    CPU batches with as many threads; its figures in the main table and the details."""
    ort = pytest.importorskip("onnxruntime")
    report = json.loads((tiny_report / "report.json").read_text())
    assert report["settings"]["onnxruntime"] == ort.__version__ and report["settings"]["onnxruntime_fps"]
    (m,) = report["models"]
    rec = m["onnxruntime"]
    assert rec["status"] == "done" and rec["threads"] == 1 == report["settings"]["environment"]["threads"]
    assert rec["export"]["max_abs_diff"] <= 1e-4 and rec["export"]["opset"] >= 16
    assert [(f["batch"], f["runtime"], f["device"]) for f in rec["fps"]] == [
        (1, "onnxruntime", "cpu"),
        (2, "onnxruntime", "cpu"),
    ]
    for f in rec["fps"]:
        assert f["fps"] == pytest.approx(f["batch"] / f["median_s"]) and f["runs"] >= 5 and f["threads"] == 1
        assert f["image_size"] == [32, 48]
    md = (tiny_report / "report.md").read_text()
    assert "| FLOPs | fps (CPU, batch 1) | fps (ONNX Runtime CPU, batch 1) |" in md
    row = next(line for line in md.splitlines() if line.startswith("| baseline |"))
    assert row.endswith(f"| {m['fps'][0]['fps']:.1f} | {rec['fps'][0]['fps']:.1f} |")
    assert (
        "| fps cpu float32 b1 | fps cpu float32 b2 | fps ONNX Runtime cpu float32 b1 | fps ONNX Runtime cpu float32 b2 |"
        in md
    )
    assert f"in onnxruntime {ort.__version__} (CPUExecutionProvider, intra-op threads = the torch threads)" in md


def test_onnxruntime_column_says_why_it_is_empty(tiny_report):
    """'–' with a footnote naming the models and the reason (here: onnxruntime not installed);
    a report from before the column renders without it."""
    report = json.loads((tiny_report / "report.json").read_text())
    reason = (
        "ONNX export needs the optional 'onnx' extra (onnxruntime not installed): pip install 'attnops-posehead[onnx]'"
    )
    report["models"][0]["onnxruntime"] = {"status": "unavailable", "reason": reason}
    md = format_markdown(report)
    row = next(line for line in md.splitlines() if line.startswith("| baseline |"))
    assert row.endswith(f"| {report['models'][0]['fps'][0]['fps']:.1f} | – |")
    assert f"- ONNX Runtime CPU – (baseline): {reason}" in md and "none measured" in md
    details = [line for line in md.splitlines() if line.startswith("| baseline |")][1]
    assert "| – | – |" in details  # both ONNX Runtime batches
    del report["settings"]["onnxruntime_fps"]
    assert "ONNX Runtime" not in format_markdown(report)


def test_checkpoint_and_resume(tiny_data, tiny_report, tmp_path):
    """--checkpoint evaluates without training; --resume reuses a finished model."""
    report = json.loads((tiny_report / "report.json").read_text())
    ckpt = report["models"][0]["training"]["checkpoint"]
    out = tmp_path / "from_ckpt"
    assert posehead_main(_report_args(tiny_data, out, "--checkpoint", f"baseline={ckpt}", "--no-onnxruntime")) == 0
    (m,) = json.loads((out / "report.json").read_text())["models"]
    assert m["training"]["source"] == "checkpoint" and m["training"]["steps"] == 3
    assert m["params"] == report["models"][0]["params"]

    assert (
        posehead_main(_report_args(tiny_data, out, "--checkpoint", f"baseline={ckpt}", "--resume", "--no-onnxruntime"))
        == 0
    )
    (again,) = json.loads((out / "report.json").read_text())["models"]
    assert again["seconds"] == m["seconds"]  # the same record, not a new measurement


def test_an_earlier_report_is_refused_unless_resume_or_overwrite(tiny_data, tiny_report, tmp_path, capsys):
    """A second report into the same folder stops before measuring anything; --overwrite starts
    again, and its side-by-side training jobs replace the earlier per-model checkpoints."""
    out = tmp_path / "again"
    shutil.copytree(tiny_report, out)
    before = (out / "report.json").read_text()
    capsys.readouterr()
    assert posehead_main(_report_args(tiny_data, out)) == 2
    err = capsys.readouterr().err
    assert "already holds" in err and "report.json" in err and "--resume" in err and "--overwrite" in err
    assert (out / "report.json").read_text() == before
    assert posehead_main(_report_args(tiny_data, out, "--resume", "--overwrite")) == 2
    assert "exclude each other" in capsys.readouterr().err
    ckpt = out / "checkpoints" / "baseline" / "last.pt"
    os.utime(ckpt, (0, 0))
    assert posehead_main(_report_args(tiny_data, out, "--overwrite", "--train-jobs", "2", "--no-onnxruntime")) == 0
    (m,) = json.loads((out / "report.json").read_text())["models"]
    assert m["status"] == "done" and m["training"]["steps"] == 3
    assert os.path.getmtime(ckpt) > 0 and load_checkpoint(ckpt)["step"] == 3  # trained again, by the job
    assert m["training"]["checkpoint"] == str(ckpt)


def test_operator_variants_and_errors(capsys):
    specs, notes = model_specs(["baseline"], ["deformable:reference", "global"], plugins=False)
    assert [(s.key, s.preset, s.overrides) for s in specs] == [
        ("baseline", "baseline", {}),
        ("model_b[deformable:reference]", "model_b", {"impl": "reference"}),
    ]
    with pytest.raises(ValueError, match="unknown operator family"):
        model_specs([], ["linear"])
    with pytest.raises(ValueError, match="unknown implementation"):
        model_specs([], ["deformable:no_such_impl"])
    # the pose model has one impl for all its operators: a deformable-only one cannot be used yet
    with pytest.raises(ValueError, match="per-family impl"):
        model_specs([], ["deformable:torch"])
    with pytest.raises(ValueError, match="--checkpoint for unknown model"):
        model_specs(["baseline"], checkpoints={"model_q": "x.pt"})
    assert posehead_main(["report", "--out", "/nonexistent/x", "--presets", "baseline"]) == 2
    assert "need a training budget" in capsys.readouterr().err


def test_presets_are_the_papers_four():
    from posehead.models import PRESET_ORDER

    assert set(PRESET_ORDER) == set(posehead.list_presets())


def test_quick_train_settings_carry_the_recipe_and_the_loss_options(tmp_path):
    """``--quick --train`` trains with QUICK_TRAIN's recipe (the benchmark configuration with the
    class head on the readout), and ``--loss-weight`` / ``--matcher-cost`` reach the settings."""
    import argparse

    from posehead.cli.report import add_arguments, settings_from_args
    from posehead.report_settings import QUICK, QUICK_TRAIN

    def settings(*extra: str):
        p = argparse.ArgumentParser()
        add_arguments(p)
        return settings_from_args(p.parse_args(["--out", str(tmp_path / "r"), *extra]))

    s = settings("--quick", "--train")
    assert s.model_overrides == {**QUICK["model_overrides"], "readout_class": True}
    assert s.steps_per_model == QUICK_TRAIN["steps_per_model"] and s.lr == QUICK_TRAIN["lr"]
    assert s.loss_weights == {} and s.matcher_costs == {}
    s = settings("--quick", "--train", "--loss-weight", "ce=3", "--matcher-cost", "class=2", "--set", "d_model=32")
    assert s.loss_weights == {"ce": 3} and s.matcher_costs == {"class": 2}
    assert s.model_overrides["d_model"] == 32 and s.model_overrides["readout_class"] is True
    assert "readout_class" not in settings("--quick").model_overrides  # the reference weights' own config
    assert "loss_weights" in s.signature() and "matcher_costs" in s.signature()
