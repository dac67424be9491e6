"""ONNX export (``posehead export``, ``posehead.export``): the written graph, run in ONNX Runtime
on inputs the export never saw, gives PyTorch's outputs; the command refuses to overwrite and
says what is wrong with its arguments; a missing extra is named."""

from __future__ import annotations

import copy
import importlib.util
import os
import sys

import numpy as np
import pytest
import torch
from train_cases import TINY_MODEL, tiny_dataset, train_args

from posehead.checkpoint import build_model_from_checkpoint, load_checkpoint
from posehead.cli import main as posehead_main
from posehead.export import (
    ATOL,
    INPUT_NUDGE,
    RTOL,
    SENSITIVITY_FACTOR,
    OnnxUnavailableError,
    check_onnxruntime,
    export_onnx,
    flatten_outputs,
    nest_outputs,
    onnxruntime_session,
    require_onnx,
)
from posehead.measure import measure_onnxruntime_fps
from posehead.models import build_model

#: The tests that export: they need the onnx extra; the others run without it.
needs_onnxruntime = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("onnx", "onnxruntime", "onnxscript")),
    reason="needs the onnx extra (pip install 'attnops-posehead[onnx]')",
)


def assert_matches_pytorch(path, model, batch: int = 4, seed: int = 123) -> float:
    """Run the ``.onnx`` file at ``path`` in a fresh ONNX Runtime session on a random batch of
    ``batch`` images and compare every output with ``model``'s, within ATOL / RTOL or
    SENSITIVITY_FACTOR times PyTorch's own change on that output for inputs moved by
    INPUT_NUDGE; returns the max abs difference over the outputs held to the plain ATOL bar
    (those PyTorch itself moves by less than ATOL / SENSITIVITY_FACTOR)."""
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(os.fspath(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["images", "K"]
    torch.manual_seed(seed)
    images, K = model.example_inputs(batch)
    with torch.no_grad():
        expected = model.eval()(images, K)
        nudged = dict(flatten_outputs(model(images + INPUT_NUDGE * torch.randn(images.shape), K)))
    names = [o.name for o in session.get_outputs()]
    got = nest_outputs(names, session.run(None, {"images": images.numpy(), "K": K.numpy()}))
    assert set(got) == set(expected) and len(got["aux_outputs"]) == len(expected["aux_outputs"])
    worst = 0.0
    for (name, want), (other, have) in zip(flatten_outputs(expected), flatten_outputs_np(got)):
        assert name == other
        moved = float((nudged[name] - want).abs().max())
        atol = max(ATOL, SENSITIVITY_FACTOR * moved)
        np.testing.assert_allclose(
            have, want.numpy(), atol=atol, rtol=RTOL, err_msg=f"{name} (PyTorch's own change: {moved:.1e})"
        )
        if atol == ATOL:
            worst = max(worst, float(np.abs(have - want.numpy()).max()))
    return worst


def flatten_outputs_np(outputs, prefix=""):
    """:func:`flatten_outputs` for ONNX Runtime's numpy arrays."""
    if isinstance(outputs, np.ndarray):
        return [(prefix, outputs)]
    items = outputs.items() if isinstance(outputs, dict) else enumerate(outputs)
    return [pair for k, v in items for pair in flatten_outputs_np(v, f"{prefix}.{k}" if prefix else str(k))]


def test_flatten_and_nest_outputs_are_inverse():
    t = [torch.full((1,), float(i)) for i in range(5)]
    outputs = {"pred_logits": t[0], "pred_boxes": t[1], "aux_outputs": [{"pred_logits": t[2]}, {"pred_logits": t[3]}]}
    flat = flatten_outputs(outputs)
    assert [n for n, _ in flat] == [
        "pred_logits",
        "pred_boxes",
        "aux_outputs.0.pred_logits",
        "aux_outputs.1.pred_logits",
    ]
    nested = nest_outputs([n for n, _ in flat], [v for _, v in flat])
    assert list(nested) == ["pred_logits", "pred_boxes", "aux_outputs"]
    assert [d["pred_logits"] for d in nested["aux_outputs"]] == [t[2], t[3]]
    with pytest.raises(TypeError, match="aux_outputs.0"):
        flatten_outputs({"aux_outputs": [3]})


@needs_onnxruntime
def test_model_b_exports_with_grid_sample_and_matches_pytorch(tmp_path):
    """The deformable model: GridSample in the graph, its outputs PyTorch's (impl "auto" runs the
    torch implementation, the graph the grid_sample reference); an existing file is replaced
    only with overwrite=True."""
    path = tmp_path / "model_b.onnx"
    path.write_bytes(b"old")
    model = build_model("model_b", pretrained=True)
    with pytest.raises(FileExistsError, match="--overwrite"):
        export_onnx(model, path)
    assert path.read_bytes() == b"old"
    result = export_onnx(model, path, overwrite=True, metadata={"posehead.preset": "model_b"})
    assert result.check.passed and set(result.check.sensitivity) == set(result.output_names)
    assert result.check.batches == (1, 3) and set(result.check.per_output) == set(result.output_names)
    # 4 levels in each of 2 encoder and 2 decoder layers, and the image readout's box crop in the
    # heads of each of the 2 decoder layers
    assert result.ops.get("GridSample") == 4 * (2 + 2) + 2
    assert result.image_size == (96, 128) and result.opset >= 16
    assert os.path.getsize(path) == result.size_bytes and not list(tmp_path.glob("*.tmp*"))
    assert_matches_pytorch(path, model)  # per output: ATOL, or 4x PyTorch's own change for a nudged input
    # the check fails a graph that is off: the same graph against a model one weight moved by 1e-2
    session = onnxruntime_session(path.read_bytes())
    moved = copy.deepcopy(model)
    name, weight = next((n, p) for n, p in moved.named_parameters() if "decoder" in n and p.dim() == 2)
    with torch.no_grad():
        weight[0, 0] += 1e-2
    off = check_onnxruntime(session, moved, result.output_names, result.image_size)
    assert not off.passed, f"{name} moved by 1e-2 passed: {off.summary()}"

    onnx = pytest.importorskip("onnx")
    props = {p.key: p.value for p in onnx.load(os.fspath(path)).metadata_props}
    assert props["posehead.preset"] == "model_b" and props["posehead.image_size"] == "96x128"
    assert props["posehead.outputs"].split(",") == list(result.output_names)


@needs_onnxruntime
def test_cli_exports_the_baseline_and_refuses_to_overwrite(tmp_path, capsys):
    path = tmp_path / "out" / "baseline.onnx"
    assert posehead_main(["export", "--preset", "baseline", "--pretrained", "--onnx", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {path}" in out and "pred_translation" in out
    printed = float(out.split("max abs difference ")[1].split()[0])
    assert printed <= ATOL
    model = build_model("baseline", pretrained=True)
    assert assert_matches_pytorch(path, model) <= ATOL

    before = path.read_bytes()
    assert posehead_main(["export", "--preset", "baseline", "--onnx", str(path)]) == 2
    assert "already exists" in capsys.readouterr().err and path.read_bytes() == before


@needs_onnxruntime
def test_cli_exports_a_checkpoint_at_its_training_size(tmp_path, capsys):
    """--checkpoint: the model of a posehead train run, at the image size it was trained at."""
    data = tiny_dataset(tmp_path)
    run = tmp_path / "run"
    train = train_args(data, run, TINY_MODEL, "--max-steps", "1", "--device", "cpu", "--image-size", "48x64")
    assert posehead_main(train) == 0
    ckpt, path = run / "last.pt", tmp_path / "tiny.onnx"
    assert posehead_main(["export", "--checkpoint", str(ckpt), "--preset", "model_b", "--onnx", str(path)]) == 2
    assert "holds a baseline model, not model_b" in capsys.readouterr().err and not path.exists()
    assert posehead_main(["export", "--checkpoint", str(ckpt), "--onnx", str(path)]) == 0
    assert "images (batch, 3, 48, 64)" in capsys.readouterr().out  # the training size, not the config's 480x640
    model = build_model_from_checkpoint(load_checkpoint(ckpt))
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(os.fspath(path), providers=["CPUExecutionProvider"])
    assert session.get_inputs()[0].shape[1:] == [3, 48, 64]
    images, K = torch.rand(2, 3, 48, 64), model.example_inputs(2)[1]
    with torch.no_grad():
        want = flatten_outputs(model(images, K))
    got = session.run([n for n, _ in want], {"images": images.numpy(), "K": K.numpy()})
    for (name, w), g in zip(want, got):
        np.testing.assert_allclose(g, w.numpy(), atol=ATOL, rtol=RTOL, err_msg=name)


def test_cli_argument_errors(tmp_path, capsys):
    path = tmp_path / "m.onnx"
    with pytest.raises(SystemExit) as e:
        posehead_main(["export", "--preset", "model_z", "--onnx", str(path)])
    assert e.value.code == 2 and "invalid choice: 'model_z'" in capsys.readouterr().err
    missing = tmp_path / "no" / "last.pt"
    assert posehead_main(["export", "--checkpoint", str(missing), "--onnx", str(path)]) == 2
    assert f"{missing}: checkpoint file missing" in capsys.readouterr().err
    assert posehead_main(["export", "--pretrained", "--onnx", str(path)]) == 2
    assert "--preset" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        posehead_main(["export", "--preset", "baseline", "--pretrained", "--checkpoint", "x.pt", "--onnx", str(path)])
    assert "not allowed with argument" in capsys.readouterr().err
    assert not path.exists()


def test_a_missing_extra_is_named(tmp_path, monkeypatch, capsys):
    """Without onnxruntime: the export says which extra to install, the report's measurement
    records it instead of failing."""
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` raises ImportError
    with pytest.raises(OnnxUnavailableError, match=r"onnxruntime not installed.*attnops-posehead\[onnx\]"):
        require_onnx()
    path = tmp_path / "m.onnx"
    assert posehead_main(["export", "--preset", "baseline", "--onnx", str(path)]) == 2
    assert "pip install 'attnops-posehead[onnx]'" in capsys.readouterr().err and not path.exists()
    model = build_model("baseline", d_model=32, n_heads=2, ffn_dim=32, encoder_layers=1, decoder_layers=1)
    record = measure_onnxruntime_fps(model, [model.example_inputs(1)], max_seconds=0.01)
    assert record["status"] == "unavailable" and "attnops-posehead[onnx]" in record["reason"]


@needs_onnxruntime
@pytest.mark.slow
@pytest.mark.parametrize("preset", ["model_a", "model_c"])
def test_shifted_window_and_early_fusion_presets_export(preset, tmp_path):
    """The other two attention designs (about 35 s and 15 s of export on a 2-core CPU)."""
    model = build_model(preset, pretrained=True)
    result = export_onnx(model, tmp_path / f"{preset}.onnx")
    assert result.check.passed
    assert_matches_pytorch(tmp_path / f"{preset}.onnx", model)
