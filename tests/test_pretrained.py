"""Reference weights (``build_model(preset, pretrained=True)``), side-by-side training and the
export that writes them, the presets' paper factors, and the benchmark data's fixed test split."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from report_cases import FAST_REPORT, TINY_MODEL, set_args

import posehead
from posehead.cli import main as posehead_main
from posehead.data import SynthConfig, generate_dataset
from posehead.data.png import read_png
from posehead.models import BENCHMARK, PRESETS
from posehead.models import pretrained as pretrained_mod


def test_proposed_presets_aggregate_and_refine_the_baseline_does_not():
    for preset in ("model_a", "model_b", "model_c"):
        c = posehead.get_config(preset)
        assert (c.aggregation, c.refine) == (3, True), preset
    c = posehead.get_config("baseline")
    assert (c.aggregation, c.refine) == (1, False)
    # one benchmark configuration, applied on top of every preset alike
    sizes = {p: posehead.get_config(p, **BENCHMARK) for p in PRESETS}
    assert len({(c.d_model, c.encoder_layers, c.image_size, c.num_objects) for c in sizes.values()}) == 1


@pytest.fixture
def weights_dir(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained_mod, "WEIGHTS_DIR", str(tmp_path / "weights"))
    return tmp_path / "weights"


#: The benchmark configuration without its box readout (what the reference weights before
#: 2026-12-22 were trained at).
NO_READOUT = dict(box_readout=0, box_readout_source="memory")


def _export(preset, weights_dir, storage="float16", **changes):
    torch.manual_seed(0)
    model = posehead.build_model(preset, **{**BENCHMARK, **changes})
    prov = {"command": "test", "training": {"steps": 1, "minutes": 0.0}, "dataset": {"classes": list("abcdefgh")}}
    pretrained_mod.save_pretrained(model, preset, prov, str(weights_dir), storage=storage)
    return model


def test_pretrained_round_trip_float16(weights_dir):
    saved = _export("model_b", weights_dir).eval()
    loaded = posehead.build_model("model_b", pretrained=True).eval()
    assert loaded.pretrained["preset"] == "model_b" and loaded.pretrained["command"] == "test"
    state = torch.load(weights_dir / "model_b.pt", weights_only=True)
    assert all(v.dtype == torch.float16 for v in state.values() if v.is_floating_point())
    for k, v in saved.state_dict().items():  # every weight within float16 rounding of the original
        torch.testing.assert_close(loaded.state_dict()[k], v.half().float(), rtol=0, atol=0)
    images, K = saved.example_inputs(2)
    with torch.no_grad():
        a, b = saved(images, K), loaded(images, K)
    torch.testing.assert_close(b["pred_translation"], a["pred_translation"], rtol=5e-2, atol=5e-2)
    # an implementation choice leaves the parameters alone, so it is allowed
    assert posehead.build_model("model_b", pretrained=True, impl="reference").config.impl == "reference"


def test_pretrained_round_trip_int8(weights_dir):
    """``storage="int8"``: every matrix and kernel as int8 with a float32 scale per output
    channel (``max |w| / 127``), every weight within half its channel's scale of the original,
    the other floating tensors as float16; the file about half the float16 one's size; the
    record says so; a loaded model computes what the saved one did to the quantisation."""
    torch.manual_seed(1)
    saved = _export("model_b", weights_dir, storage="int8").eval()
    with torch.no_grad():  # trained weights have no all-zero layers: give the zero-initialised ones values
        for v in saved.state_dict().values():
            if v.is_floating_point() and v.dim() >= 2 and not v.any():
                v.normal_(0.0, 0.02)
    pretrained_mod.save_pretrained(
        saved,
        "model_b",
        {"command": "test", "training": {"steps": 1, "minutes": 0.0}},
        str(weights_dir),
        storage="int8",
    )
    int8_bytes = os.path.getsize(weights_dir / "model_b.pt")
    loaded = posehead.build_model("model_b", pretrained=True).eval()
    assert loaded.pretrained["storage"] == "int8"
    state = torch.load(weights_dir / "model_b.pt", weights_only=True)
    matrices = [k for k, v in saved.state_dict().items() if v.is_floating_point() and v.dim() >= 2]
    assert matrices and all(state[k].dtype == torch.int8 for k in matrices)
    for k, v in saved.state_dict().items():
        got = loaded.state_dict()[k]
        if k in matrices:
            scale = v.reshape(v.shape[0], -1).abs().amax(1) / 127
            assert (scale > 0).all(), k
            err = (got - v).reshape(v.shape[0], -1).abs().amax(1)
            assert (err <= scale * (0.5 + 1e-5)).all(), k  # half a step, and float32 rounding of the product
            assert ((got - v).abs() > 0).any() or v.abs().max() == 0, k  # it was rounded, not kept
        elif v.is_floating_point():
            torch.testing.assert_close(got, v.half().float(), rtol=0, atol=0)
        else:
            assert torch.equal(got, v), k
    images, K = saved.example_inputs(2)
    with torch.no_grad():
        a, b = saved(images, K), loaded(images, K)
    for key in ("pred_logits", "pred_translation"):  # one int8 step a weight moves the outputs a little
        assert ((b[key] - a[key]).norm() / a[key].norm()).item() < 0.05, key
    pretrained_mod.save_pretrained(saved, "model_b", {"command": "test"}, str(weights_dir))
    assert 0.45 < int8_bytes / os.path.getsize(weights_dir / "model_b.pt") < 0.6
    with pytest.raises(ValueError, match="storage must be one of float16, int8, got 'int4'"):
        pretrained_mod.save_pretrained(saved, "model_b", {}, str(weights_dir), storage="int4")


def test_int8_weights_without_their_scales_or_of_an_unknown_storage_are_a_clear_error(weights_dir):
    _export("model_b", weights_dir, storage="int8")
    state = torch.load(weights_dir / "model_b.pt", weights_only=True)
    key = next(k for k in state if k.endswith(".__int8_scale__"))
    torch.save({k: v for k, v in state.items() if k != key}, weights_dir / "model_b.pt")
    with pytest.raises(ValueError, match=r"int8 tensor .* has no per-channel scales"):
        posehead.build_model("model_b", pretrained=True)
    meta = json.loads((weights_dir / "model_b.json").read_text())
    (weights_dir / "model_b.json").write_text(json.dumps({**meta, "storage": "int4"}))
    with pytest.raises(ValueError, match="unknown weight storage 'int4' \\(expected one of float16, int8\\)"):
        posehead.build_model("model_b", pretrained=True)


def test_pretrained_errors_say_what_is_wrong(weights_dir):
    with pytest.raises(FileNotFoundError, match="no reference weights for preset 'model_b'.*weights there: none"):
        posehead.build_model("model_b", pretrained=True)
    _export("model_b", weights_dir)
    with pytest.raises(ValueError, match=r"overrides \['d_model'\] would change the architecture"):
        posehead.build_model("model_b", pretrained=True, d_model=32)
    # weights of another configuration under the model_b name: a clear error naming the field
    _export("model_b", weights_dir, n_points=2)
    with pytest.raises(ValueError, match="n_points: weights 2, model 4"):
        posehead.build_model("model_b", pretrained=True)
    # a provenance file of another preset
    meta = json.loads((weights_dir / "model_b.json").read_text())
    (weights_dir / "baseline.json").write_text(json.dumps(meta))
    (weights_dir / "baseline.pt").write_bytes((weights_dir / "model_b.pt").read_bytes())
    with pytest.raises(ValueError, match="not the provenance of 'baseline' weights"):
        posehead.build_model("baseline", pretrained=True)


def test_benchmark_test_split_does_not_depend_on_the_training_images(tmp_path):
    small, big = tmp_path / "small", tmp_path / "big"
    generate_dataset(small, SynthConfig(train_images=3, test_images=2, size=(24, 32)), workers=1, progress=False)
    generate_dataset(big, SynthConfig(train_images=6, test_images=2, size=(24, 32)), workers=1, progress=False)
    for split, ids in (("test", (0, 1)), ("train_synt", (0, 1, 2))):
        for i in ids:
            rel = os.path.join(split, "000000", "rgb", f"{i:06d}.png")
            assert np.array_equal(read_png(str(small / rel)), read_png(str(big / rel))), rel
    gt = lambda root: json.loads((root / "test" / "000000" / "scene_gt.json").read_text())  # noqa: E731
    assert gt(small) == gt(big)


def test_report_train_seed_renders_the_training_split_only():
    from posehead.report import _synthetic_config
    from posehead.report_settings import ReportSettings

    fresh = _synthetic_config(ReportSettings(out="x", train_images=48, train_seed=13))
    assert (fresh.train_images, fresh.train_seed, fresh.seed) == (48, 13, 0)  # test split: the benchmark's seed
    assert _synthetic_config(ReportSettings(out="x")).train_seed is None
    assert ReportSettings(out="x", train_seed=13).signature()["train_seed"] == 13  # --resume tells them apart


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    generate_dataset(root, SynthConfig(train_images=8, test_images=4, size=(32, 48), seed=3), workers=1, progress=False)
    return str(root)


#: a tiny benchmark configuration for the tests (BENCHMARK with smaller widths and depths)
TINY = {**BENCHMARK, **TINY_MODEL}


def test_side_by_side_training_export_and_pretrained_rows(tiny_data, tmp_path, monkeypatch, capsys):
    out, weights = tmp_path / "report", tmp_path / "weights"
    sets = set_args({k: v for k, v in TINY.items() if k != "num_classes"})
    common = [
        "--data",
        tiny_data,
        "--presets",
        "baseline,model_c",
        *FAST_REPORT,
        "--no-onnxruntime",  # the ONNX Runtime column is tests/test_report.py's
        *sets,
    ]
    assert (
        posehead_main(
            [
                "report",
                "--out",
                str(out),
                "--steps-per-model",
                "2",
                "--train-jobs",
                "2",
                "--export-weights",
                str(weights),
                *common,
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    for m in report["models"]:
        assert m["status"] == "done" and m["training"]["source"] == "trained" and m["training"]["steps"] == 2
        assert (out / "checkpoints" / m["key"] / "train.out").is_file()  # each job's own log
    trained = {m["key"]: m["accuracy"] for m in report["models"]}
    for preset in ("baseline", "model_c"):
        meta = json.loads((weights / f"{preset}.json").read_text())
        assert meta["preset"] == preset and meta["training"]["steps"] == 2
        assert meta["metrics"]["test"]["auc_add_s"] == trained[preset]["auc_add_s"]
        assert "--export-weights" in meta["command"] and meta["config"]["d_model"] == 32
    # the exported weights, read back as reference weights, score what the trained models scored
    monkeypatch.setattr(pretrained_mod, "WEIGHTS_DIR", str(weights))
    monkeypatch.setattr(posehead.models.model, "BENCHMARK", TINY)
    again = tmp_path / "again"
    assert posehead_main(["report", "--out", str(again), "--pretrained", *common]) == 0
    rows = json.loads((again / "report.json").read_text())["models"]
    for m in rows:
        assert m["training"]["source"] == "pretrained" and m["training"]["steps"] == 2
        assert m["accuracy"]["auc_add_s"] == pytest.approx(trained[m["key"]]["auc_add_s"], abs=0.02)
    # a warm start from those weights trains on top of them and its export counts both runs' steps
    warm, weights2 = tmp_path / "warm", tmp_path / "weights2"
    warm_args = ["--steps-per-model", "3", "--init-weights", str(weights), "--export-weights", str(weights2)]
    assert posehead_main(["report", "--out", str(warm), *warm_args, "--weight-storage", "int8", *common]) == 0
    for preset in ("baseline", "model_c"):
        meta = json.loads((weights2 / f"{preset}.json").read_text())
        assert (
            meta["storage"] == "int8" and json.loads((weights / f"{preset}.json").read_text())["storage"] == "float16"
        )
        state = torch.load(weights2 / f"{preset}.pt", weights_only=True)
        assert any(v.dtype == torch.int8 for v in state.values())
        tr = meta["training"]
        assert tr["steps"] == 3 and tr["total_steps"] == 5
        assert tr["total_minutes"] == pytest.approx(tr["minutes"] + tr["initialised_from"]["minutes"])
        assert tr["initialised_from"]["source"] == str(weights) and tr["initialised_from"]["steps"] == 2
        assert tr["initialised_from"]["initialised_from"] is None  # those weights were trained from scratch
    # exporting needs trained models, a warm start too; --train needs --quick
    assert (
        posehead_main(["report", "--out", str(tmp_path / "z"), "--pretrained", "--init-weights", str(weights), *common])
        == 2
    )
    assert (
        posehead_main(
            ["report", "--out", str(tmp_path / "x"), "--pretrained", "--export-weights", str(weights), *common]
        )
        == 2
    )
    assert posehead_main(["report", "--out", str(tmp_path / "y"), "--train", *common]) == 2
    capsys.readouterr()
    assert posehead_main(["report", "--out", str(tmp_path / "v"), "--weight-storage", "int8", *common]) == 2
    assert "add --export-weights DIR" in capsys.readouterr().err
    # --train-seed renders the embedded benchmark: with --data it would do nothing, so it is refused
    capsys.readouterr()
    assert posehead_main(["report", "--out", str(tmp_path / "w"), "--train-seed", "5", *common]) == 2
    assert "--train-seed renders the embedded benchmark" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_sigterm_stops_side_by_side_training_and_writes_the_partial_report(tiny_data, tmp_path):
    """SIGTERM to ``posehead report`` (a scheduler's time limit) does what Ctrl-C does: every
    training job finishes its step and checkpoints, the report waits for them, writes what it
    has and says how to resume; no training process is left running, and ``--resume`` continues
    both jobs from their checkpoints."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "report"
    sets = set_args({k: v for k, v in TINY.items() if k != "num_classes"})
    cmd = [sys.executable, "-m", "posehead", "report", "--out", str(out), "--data", tiny_data]
    cmd += ["--presets", "baseline,model_c", "--train-jobs", "2", "--steps-per-model", "100000"]
    cmd += ["--minutes-per-model", "0.4", *FAST_REPORT, "--no-onnxruntime", *sets]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    logs = [out / "checkpoints" / p / "train_log.jsonl" for p in ("baseline", "model_c")]
    deadline = time.monotonic() + 120
    while not all(f.is_file() and f.stat().st_size for f in logs):  # both jobs are stepping
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "terminated (SIGTERM): partial report" in err and "--resume" in err
    models = json.loads((out / "report.json").read_text())["models"]
    assert {m["key"]: m["status"] for m in models} == {"baseline": "interrupted", "model_c": "interrupted"}
    stopped_at = {}
    for p in ("baseline", "model_c"):  # what --resume continues from
        ckpt = torch.load(out / "checkpoints" / p / "last.pt", weights_only=True)
        assert ckpt["reason"] == "interrupted"
        stopped_at[p] = ckpt["step"]
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
    assert not left, left
    # the same command with --resume continues both jobs from their checkpoints, not afresh
    first_lines = {p: (out / "checkpoints" / p / "train_log.jsonl").read_text().splitlines()[0] for p in stopped_at}
    done = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    for p, step in stopped_at.items():
        log = (out / "checkpoints" / p / "train_log.jsonl").read_text().splitlines()
        assert log[0] == first_lines[p]  # the interrupted run's log, continued
        assert torch.load(out / "checkpoints" / p / "last.pt", weights_only=True)["step"] > step


def test_weights_of_other_classes_are_a_clear_error():
    record = {"preset": "model_b", "dataset": {"classes": ["mug", "can"]}}
    pretrained_mod.check_classes(record, ["mug", "can"], "here")  # same classes, same order: fine
    with pytest.raises(ValueError, match=r"trained on the classes \['mug', 'can'\], but here has \['can', 'mug'\]"):
        pretrained_mod.check_classes(record, ["can", "mug"], "here")


def test_warm_start_from_weights_of_other_classes_is_a_clear_error(weights_dir):
    """``--init-weights DIR`` loads reference weights only when their classes are the run's own."""
    from posehead.checkpoint import load_initial_weights

    _export("model_b", weights_dir)  # trained on the classes a..h
    model = posehead.build_model("model_b", **BENCHMARK)
    record = load_initial_weights(model, str(weights_dir), "model_b", list("abcdefgh"))
    assert record["kind"] == "reference weights" and record["command"] == "test"
    with pytest.raises(ValueError, match=r"trained on the classes \['a'.*'h'\], but this run's data has \['h'"):
        load_initial_weights(model, str(weights_dir), "model_b", list("hgfedcba"))


@pytest.mark.parametrize("preset", ["model_b", "model_a"])
def test_warm_start_may_add_stem_blocks_and_computes_what_the_weights_did(weights_dir, tmp_path, preset):
    """Residual stem blocks added to trained weights (``--set stem_blocks=N``) start as the
    identity: the warm-started model's outputs are the weights' own, bit for bit; once their
    last GroupNorm moves, they change the outputs; and weights with blocks do not shrink."""
    from posehead.checkpoint import load_initial_weights

    saved = _export(preset, weights_dir).eval()
    grown = posehead.build_model(preset, **{**BENCHMARK, "stem_blocks": 2}).eval()
    record = load_initial_weights(grown, str(weights_dir), preset, list("abcdefgh"))
    assert record["grown"] == {"stem_blocks": {"weights": 0, "model": 2}}
    plain = posehead.build_model(preset, pretrained=True).eval()  # the same float16-rounded weights
    images, K = saved.example_inputs(2)
    images = images + torch.rand_like(images)
    with torch.no_grad():
        a, b = plain(images, K), grown(images, K)
        for key in ("pred_logits", "pred_boxes", "pred_rotation", "pred_translation"):
            torch.testing.assert_close(b[key], a[key], rtol=0, atol=0)
        for block in grown.patch_embed.stem_blocks:
            block.norm2.weight.fill_(0.5)
        c = grown(images, K)
    assert (c["pred_translation"] - a["pred_translation"]).abs().max() > 1e-4
    _export(preset, weights_dir, stem_blocks=1)
    with pytest.raises(ValueError, match="stem_blocks: weights 1, model 0"):
        load_initial_weights(posehead.build_model(preset, **BENCHMARK), str(weights_dir), preset)


def test_stem_blocks_need_a_stem():
    with pytest.raises(ValueError, match=r"stem_blocks needs a conv stem \(stem_channels > 0\), got stem_blocks=2"):
        posehead.build_model("model_b", **{**BENCHMARK, "stem_channels": 0, "stem_blocks": 2})
    with pytest.raises(ValueError, match="stem_blocks must be an int >= 0"):
        posehead.build_model("model_b", **{**BENCHMARK, "stem_blocks": -1})


def test_warm_start_may_grow_a_box_readout_and_computes_what_the_weights_did(weights_dir, tmp_path):
    """``--init-weights`` into a model with ``box_readout`` on loads weights trained without it
    (folder or ``last.pt``): the added modules start at zero output, so the outputs are the
    weights' own; loading reference weights stays strict, and any other difference is still
    refused."""
    from posehead.checkpoint import load_initial_weights

    def model_b(**changes):
        return posehead.build_model("model_b", **{**BENCHMARK, **changes}).eval()

    saved = _export("model_b", weights_dir, **NO_READOUT).eval()
    grown = model_b(box_readout=2, box_readout_source="memory")
    record = load_initial_weights(grown, str(weights_dir), "model_b", list("abcdefgh"))
    assert record["grown"] == {"box_readout": {"weights": 0, "model": 2}}
    plain = model_b(**NO_READOUT)  # the same float16-rounded weights, loaded strictly
    pretrained_mod.load_pretrained(plain, "model_b")
    images, K = saved.example_inputs(2)
    images = images + torch.rand_like(images)  # random input, not the example's constant
    with torch.no_grad():
        a, b = plain(images, K), grown(images, K)
    for key in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_rotation", "pred_translation"):
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=0)
    assert grown.heads.readout.proj.weight.abs().sum() == 0 and grown.heads.readout.norm.weight.eq(1).all()
    # the image-source readout (its crop CNN included) grows the same way
    pixels = model_b(box_readout=4, box_readout_source="image")
    record = load_initial_weights(pixels, str(weights_dir), "model_b", list("abcdefgh"))
    assert record["grown"] == {
        "box_readout": {"weights": 0, "model": 4},
        "box_readout_source": {"weights": "memory", "model": "image"},
    }
    with torch.no_grad():
        c = pixels(images, K)
    for key in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_rotation", "pred_translation"):
        torch.testing.assert_close(c[key], a[key], rtol=0, atol=0)
    # the benchmark configuration carries a 16x16 image readout: these weights are not its own
    with pytest.raises(ValueError, match="box_readout: weights 0, model 16"):
        posehead.build_model("model_b", pretrained=True)
    with pytest.raises(ValueError, match=r"overrides \['box_readout'\] would change the architecture"):
        posehead.build_model("model_b", pretrained=True, box_readout=2)
    with pytest.raises(ValueError, match="box_readout: weights 0, model 2"):
        pretrained_mod.load_pretrained(model_b(box_readout=2, box_readout_source="memory"), "model_b")
    other = model_b(box_readout=2, box_readout_source="memory", n_points=2)
    with pytest.raises(ValueError, match="n_points: weights 4, model 2") as e:
        load_initial_weights(other, str(weights_dir), "model_b", list("abcdefgh"))
    assert "box_readout" not in str(e.value)
    # weights trained with a readout do not shrink into a model without one
    _export("model_b", weights_dir, box_readout=2, box_readout_source="memory")
    with pytest.raises(ValueError, match="box_readout: weights 2, model 0"):
        load_initial_weights(model_b(**NO_READOUT), str(weights_dir), "model_b")
    # a last.pt of a run without the readout grows the same way
    ckpt = tmp_path / "last.pt"
    from posehead.checkpoint import CHECKPOINT_FORMAT

    state = {"format": CHECKPOINT_FORMAT, "model": saved.state_dict(), "step": 3, "elapsed_s": 6.0, "init": None}
    torch.save({**state, "dataset": {}}, ckpt)
    grown2 = model_b(box_readout=2, box_readout_source="memory")
    record = load_initial_weights(grown2, str(ckpt), "model_b")
    assert record["grown"] == {"initialised modules": ["heads.readout.norm", "heads.readout.proj"]}
    assert record["steps"] == 3


def test_warm_start_may_switch_the_class_head_onto_the_readout(weights_dir):
    """``readout_class`` adds no parameters: a warm start from reference weights trained without
    it loads every tensor as it is (the record's ``"switched"``) and the class logits then read the
    box readout; loading the reference weights into such a model stays strict."""
    from posehead.checkpoint import load_initial_weights

    saved = _export("model_b", weights_dir)
    torch.nn.init.normal_(saved.heads.readout.proj.weight, std=0.5)  # a readout that outputs something
    pretrained_mod.save_pretrained(
        saved, "model_b", {**pretrained_mod.pretrained_provenance("model_b", str(weights_dir))}, str(weights_dir)
    )
    switched = posehead.build_model("model_b", **{**BENCHMARK, "readout_class": True}).eval()
    record = load_initial_weights(switched, str(weights_dir), "model_b", list("abcdefgh"))
    assert record["switched"] == {"readout_class": {"weights": False, "model": True}} and "grown" not in record
    plain = posehead.build_model("model_b", pretrained=True).eval()
    for (k, a), b in zip(plain.state_dict().items(), switched.state_dict().values()):
        assert torch.equal(a, b), k
    images, K = plain.example_inputs(2)
    images = images + torch.rand_like(images)
    with torch.no_grad():
        a, b = plain(images, K), switched(images, K)
    torch.testing.assert_close(b["pred_boxes"], a["pred_boxes"], rtol=0, atol=0)
    assert (a["pred_logits"] - b["pred_logits"]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="readout_class: weights False, model True"):
        pretrained_mod.load_pretrained(switched, "model_b")
