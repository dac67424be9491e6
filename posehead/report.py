"""``posehead report``: the per-operator comparison of the paper, measured on this machine.

For every model — the four presets (baseline, model_a, model_b, model_c), each
``--operator family[:impl]`` named on the command line, and every third-party implementation
of a built-in family found in the ``attnops.operators`` plugin group — the report measures

* **parameters**: ``sum(p.numel() for p in model.parameters())``;
* **FLOPs** of one forward pass of one image at the input size (``posehead.measure``);
* **fps** at batch 1 and at a larger batch (``posehead.measure``), on the CPU (threads
  recorded) and, when present, on CUDA (bf16 autocast by default); and on the CPU in ONNX
  Runtime, of the model exported to ONNX (``posehead.export``), when onnxruntime is installed;
* **accuracy** after training with a stated budget (``posehead.engine.train``) or from a given
  checkpoint: AUC of ADD-S, AUC of ADD(-S) (0–10 cm) and ADD(-S) < 0.1·diameter
  (``posehead.evaluation.evaluate_model``), on the embedded synthetic benchmark or a BOP dataset
  (``--data``).

It writes ``report.md`` (the paper's table: model | attention | AUC ADD-S | AUC ADD(-S) |
params | FLOPs | fps, then the details), ``report.json`` (every number with its settings:
device, dtype, batch, threads, image size, training budget, dataset, date, torch version) and
PNG plots (``posehead.report_format``, ``posehead.plots``). Both files are rewritten after
every model, so an interrupted run keeps what it finished; ``--resume`` reuses the finished
models of a previous run with the same settings and continues an interrupted training from
its checkpoint.

``--quick`` (``posehead.report_settings.QUICK``) runs all four presets end to end in about
12 minutes on a 2-core CPU. The command line is ``posehead.cli.report``; this module only
composes the models, the engine and the measurements.

    posehead report --quick --out benchmarks/results
    posehead report --minutes-per-model 30 --data /data/ycbv --image-size 240x320 --out runs/ycbv
    posehead report --checkpoint model_b=runs/b/last.pt --operator deformable:reference --out runs/r
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import sys
import time
from typing import Any, cast

import torch
from torch import nn

from attnops.timing import environment

from .data import DEFAULT_CONFIG, BOPDataset, SynthConfig, collate, ensure_default_dataset
from .distributed import resolve_device
from .evaluation import MeanPoseBaseline, evaluate_model
from .export import onnxruntime_version
from .measure import (
    attention_label,
    auto_choices,
    count_model_flops,
    git_commit,
    measure_fps,
    measure_onnxruntime_fps,
)
from .models import PoseHeadConfig
from .recipe import TrainConfig, open_datasets
from .report_format import ort_fps_text, pct_text, write_report
from .report_settings import ReportSettings, jsonable
from .report_specs import ModelSpec, model_specs, plugin_implementations
from .report_training import build_or_train, export_weights, train_side_by_side, trained_side_by_side
from .run_folder import refuse_earlier_run

__all__ = ["REPORT_FORMAT", "ModelSpec", "model_specs", "plugin_implementations", "run_report"]

REPORT_FORMAT = "posehead-report-v1"


# ----------------------------------------------------------------------------- one model


def _train_split_name(train_set) -> str:
    parts = getattr(train_set, "datasets", [train_set])
    return ",".join(str(getattr(p, "split", "?")) for p in parts)


def _example_batch(dataset, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    images, K, _ = collate([dataset[i % len(dataset)] for i in range(batch)])
    return images, K


def _evaluate(model: nn.Module, test_set, objects, s: ReportSettings) -> dict[str, Any]:
    device = resolve_device(s.device)
    model.to(device)
    result = evaluate_model(
        model, test_set, objects, device=device, batch_size=s.batch_size, max_images=s.eval_images, progress=s.progress
    )
    model.cpu()
    summary = result.summary()
    return {
        **{k: _finite_or_none(v) for k, v in summary.items()},
        "split": result.split,
        "device": device.type,
        "seconds_per_image": result.seconds_per_image,
        "per_class": [dataclasses.asdict(r) for r in result.rows],
    }


def _finite_or_none(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _measure_model(model: nn.Module, s: ReportSettings, test_set) -> dict[str, Any]:
    config = cast(PoseHeadConfig, model.config)
    images1, K1 = _example_batch(test_set, 1)
    imagesB, KB = _example_batch(test_set, s.fps_batch)
    entry: dict[str, Any] = {
        "attention": attention_label(config),
        "config": jsonable(dataclasses.asdict(config)),
        "params": sum(p.numel() for p in model.parameters()),
        "trainable_params": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "auto_implementations": {"cpu": auto_choices(config, "cpu")},
    }
    model.cpu()
    entry["flops"] = count_model_flops(model, images1, K1)
    fps = [
        measure_fps(model, images1, K1, "cpu", "float32", s.fps_seconds),
        measure_fps(model, imagesB, KB, "cpu", "float32", s.fps_seconds),
    ]
    entry["onnxruntime"] = (
        measure_onnxruntime_fps(model, [(images1, K1), (imagesB, KB)], s.fps_seconds)
        if s.onnxruntime_fps
        else {"status": "skipped", "reason": "not measured (--no-onnxruntime)"}
    )
    if torch.cuda.is_available():
        entry["auto_implementations"]["cuda"] = auto_choices(config, "cuda")
        for dtype in dict.fromkeys([s.cuda_dtype, "float32"]):
            fps.append(measure_fps(model, images1, K1, "cuda", dtype, s.fps_seconds, compile=s.compile))
            fps.append(measure_fps(model, imagesB, KB, "cuda", dtype, s.fps_seconds, compile=s.compile))
        model.cpu()
    entry["fps"] = fps
    return entry


# ----------------------------------------------------------------------------- data, side-by-side training, export


def _synthetic_config(s: ReportSettings) -> SynthConfig:
    """The embedded benchmark's dataset for ``s``: its test split depends on neither
    ``train_images`` (every image has its own seed) nor ``train_seed``, so every run is scored on
    the same images."""
    return dataclasses.replace(
        DEFAULT_CONFIG, train_images=s.train_images or DEFAULT_CONFIG.train_images, train_seed=s.train_seed
    )


def _holdout_set(s: ReportSettings, test_set) -> BOPDataset | None:
    """The test split rendered from ``s.holdout_seed`` (embedded benchmark only), or None."""
    if s.holdout_seed is None or s.data is not None:
        return None
    if s.holdout_seed == DEFAULT_CONFIG.seed:
        raise ValueError(f"holdout_seed must differ from the benchmark's seed {DEFAULT_CONFIG.seed}")
    cfg = dataclasses.replace(DEFAULT_CONFIG, train_images=0, seed=s.holdout_seed)
    root = ensure_default_dataset(config=cfg, progress=s.progress)
    return BOPDataset(root, cfg.test_split, image_size=s.image_size, min_visib_fract=test_set.min_visib_fract)


# ----------------------------------------------------------------------------- the run


def _load_previous(path: str) -> dict | None:
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    return data if data.get("format") == REPORT_FORMAT else None


def run_report(s: ReportSettings) -> dict[str, Any]:
    """Measure every model of ``s`` and write the report; returns the report dict.

    Raises ``KeyboardInterrupt`` after writing the partial report if interrupted."""
    started = time.perf_counter()
    if s.threads is not None:
        torch.set_num_threads(s.threads)
    refuse_earlier_run(s.out, "report", resume=s.resume, overwrite=s.overwrite)
    os.makedirs(s.out, exist_ok=True)
    json_path = os.path.join(s.out, "report.json")
    previous = _load_previous(json_path) if s.resume else None
    prev_models = {}
    if previous and previous.get("settings", {}).get("signature") == s.signature():
        prev_models = {m["key"]: m for m in previous.get("models", [])}
    elif previous and s.progress:
        print("--resume: the previous report's settings differ; measuring every model again", flush=True)

    root = s.data if s.data is not None else ensure_default_dataset(config=_synthetic_config(s), progress=s.progress)
    data_cfg = TrainConfig(
        out=s.out,
        data=root,
        train_split=s.train_split,
        test_split=s.test_split,
        image_size=s.image_size,
        max_steps=1,
        progress=s.progress,
    )
    train_set, test_set, objects = open_datasets(data_cfg)
    if test_set is None:
        raise FileNotFoundError(f"{root}: no test split {s.test_split!r} to evaluate on")
    specs, notes = model_specs(s.presets, s.operators, s.checkpoints, s.model_overrides, s.plugins, s.pretrained)
    holdout_set = _holdout_set(s, test_set)
    synth_path = os.path.join(root, "posehead_synth.json")
    synthetic = json.load(open(synth_path)) if os.path.isfile(synth_path) else None
    first_image = test_set[0][0]
    image_size = list(first_image.shape[-2:])

    report: dict[str, Any] = {
        "format": REPORT_FORMAT,
        "settings": {
            **jsonable(dataclasses.asdict(s)),
            "signature": s.signature(),
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "git_commit": git_commit(),
            "environment": environment("cpu"),
            "cuda": environment("cuda") if torch.cuda.is_available() else None,
            "onnxruntime": onnxruntime_version(),  # None: not installed, the ONNX Runtime column shows why
            "dataset": {
                "root": os.path.abspath(root),
                "synthetic": synthetic,
                "default": s.data is None,
                "train_split": _train_split_name(train_set),
                "train_images": len(train_set),
                "test_split": s.test_split,
                "test_images": len(test_set),
                "eval_images": min(len(test_set), s.eval_images or len(test_set)),
                "classes": list(objects.names),
                "symmetric": objects.symmetric.tolist(),
                "image_size": image_size,
                "holdout": None
                if holdout_set is None
                else {
                    "root": os.path.abspath(holdout_set.root),
                    "seed": s.holdout_seed,
                    "test_images": len(holdout_set),
                },
            },
            "train_device": resolve_device(s.device).type,
            "notes": notes,
        },
        "models": [],
        "floor": None,
        "wall_seconds": None,
    }

    def save() -> None:
        report["wall_seconds"] = time.perf_counter() - started
        try:
            report["load_average_end"] = round(os.getloadavg()[0], 2)
        except OSError:
            pass
        write_report(report, s.out)

    if s.progress:
        print(
            f"posehead report: {len(specs)} model(s) [{', '.join(sp.key for sp in specs)}] on {root} "
            f"({len(train_set)} train / {report['settings']['dataset']['eval_images']} eval images of "
            f"{image_size[0]}x{image_size[1]}); {torch.get_num_threads()} CPU thread(s); "
            f"training device {report['settings']['train_device']}",
            flush=True,
        )
    try:
        floor_model = MeanPoseBaseline.fit(train_set, len(objects))
        report["floor"] = {
            "predictor": "mean training pose (posehead.evaluation.MeanPoseBaseline)",
            **_evaluate(floor_model, test_set, objects, s),
        }
        if holdout_set is not None:
            report["floor"]["holdout"] = _evaluate(floor_model, holdout_set, objects, s)
        save()
        try:
            trained_elsewhere = train_side_by_side(specs, s, root, prev_models) if s.train_jobs > 1 else {}
        except KeyboardInterrupt:  # the jobs checkpointed: record them so that --resume continues them
            for spec in specs:
                prev = prev_models.get(spec.key)
                if prev is not None and prev.get("status") == "done":
                    report["models"].append(prev)
                elif not (spec.checkpoint or spec.pretrained):
                    report["models"].append({"key": spec.key, "preset": spec.preset, "status": "interrupted"})
            raise
        for i, spec in enumerate(specs, 1):
            prev = prev_models.get(spec.key)
            if prev is not None and prev.get("status") == "done" and prev.get("checkpoint_given") == spec.checkpoint:
                report["models"].append(prev)
                if s.progress:
                    print(f"[{i}/{len(specs)}] {spec.key}: reused from the previous report", flush=True)
                save()
                continue
            if s.progress:
                budget = (
                    f"checkpoint {spec.checkpoint}"
                    if spec.checkpoint
                    else " / ".join(
                        x
                        for x in (
                            f"{s.minutes_per_model:g} min" if s.minutes_per_model else "",
                            f"{s.steps_per_model} steps" if s.steps_per_model else "",
                        )
                        if x
                    )
                )
                print(f"[{i}/{len(specs)}] {spec.key}: {budget}", flush=True)
            entry: dict[str, Any] = {
                "key": spec.key,
                "preset": spec.preset,
                "operator": spec.operator,
                "source": spec.source,
                "overrides": {**s.model_overrides, **spec.overrides},
                "checkpoint_given": spec.checkpoint,
                "status": "running",
            }
            report["models"].append(entry)
            t0 = time.perf_counter()
            try:
                if spec.key in trained_elsewhere:
                    error = trained_elsewhere[spec.key]
                    if error:
                        raise RuntimeError(error)
                    model, training = trained_side_by_side(s, spec.key)
                    interrupted = False
                else:
                    model, training, interrupted = build_or_train(spec, s, root, prev, objects)
                entry["training"] = training
                if interrupted:
                    entry["status"] = "interrupted"
                    save()
                    raise KeyboardInterrupt
                entry.update(_measure_model(model, s, test_set))
                entry["accuracy"] = _evaluate(model, test_set, objects, s)
                if holdout_set is not None:
                    entry["holdout"] = _evaluate(model, holdout_set, objects, s)
                if s.export_weights and training["source"] == "trained" and spec.key == spec.preset:
                    entry["exported"] = export_weights(model, spec, entry, report, s)
            except Exception as e:  # one model that breaks (a NaN loss, a kernel) must not stop the others
                entry.update(status="failed", error=f"{type(e).__name__}: {e}")
                save()
                print(f"  {spec.key} FAILED: {entry['error']}", file=sys.stderr, flush=True)
                continue
            entry["status"] = "done"
            entry["seconds"] = time.perf_counter() - t0
            save()
            if s.progress:
                acc = entry["accuracy"]
                print(
                    f"  {spec.key}: AUC ADD-S {pct_text(acc['auc_add_s'])}, AUC ADD(-S) {pct_text(acc['auc_add_or_add_s'])}, "
                    f"{entry['params'] / 1e6:.2f} M params, {entry['flops']['total'] / 1e9:.3f} GFLOPs, "
                    f"{entry['fps'][0]['fps']:.1f} fps (CPU, batch 1), {ort_fps_text(entry, 1)} in ONNX Runtime; "
                    f"{entry['seconds']:.0f} s",
                    flush=True,
                )
    except KeyboardInterrupt:
        for m in report["models"]:
            if m.get("status") == "running":
                m["status"] = "interrupted"
        save()
        raise
    save()
    return report
