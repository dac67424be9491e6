"""``posehead report``: the per-operator comparison of the paper, measured on this machine.

For every model — the four presets (baseline, model_a, model_b, model_c), each
``--operator family[:impl]`` named on the command line, and every third-party implementation
of a built-in family found in the ``attnops.operators`` plugin group — the report measures

* **parameters**: ``sum(p.numel() for p in model.parameters())``;
* **FLOPs** of one forward pass of one image at the input size (``posehead.measure``);
* **fps** at batch 1 and at a larger batch (``posehead.measure``), on the CPU (threads
  recorded) and, when present, on CUDA (bf16 autocast by default);
* **accuracy** after training with a stated budget (``posehead.engine.train``) or from a given
  checkpoint: AUC of ADD-S, AUC of ADD(-S) (0–10 cm) and ADD(-S) < 0.1·diameter
  (``posehead.engine.evaluate_model``), on the embedded synthetic benchmark or a BOP dataset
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
from collections.abc import Sequence
from typing import Any

import attnops
import torch
from attnops.timing import environment
from torch import nn

from .checkpoint import build_model_from_checkpoint, load_checkpoint
from .data import collate, ensure_default_dataset
from .engine import evaluate_model, train
from .evaluation import MeanPoseBaseline
from .measure import attention_label, auto_choices, count_model_flops, families_in_config, git_commit, measure_fps
from .models import FAMILY_PRESET, PRESET_ORDER, get_config
from .recipe import TrainConfig, open_datasets
from .report_format import pct_text, write_report
from .report_settings import ReportSettings, jsonable

__all__ = [
    "REPORT_FORMAT",
    "ModelSpec",
    "model_specs",
    "plugin_implementations",
    "run_report",
]

REPORT_FORMAT = "posehead-report-v1"


# ----------------------------------------------------------------------------- what is measured


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """One row of the report.

    Attributes:
        key: unique name (``"model_b"``, ``"model_b[deformable:reference]"``).
        preset: ``posehead.build_model`` preset.
        overrides: model overrides on top of the report's (e.g. ``{"impl": "reference"}``).
        operator: ``"family:impl"`` this row is about, or None for a plain preset.
        checkpoint: evaluate this checkpoint instead of training.
        source: ``"preset"``, ``"--operator"`` or ``"plugin <module>"``.
    """

    key: str
    preset: str
    overrides: dict = dataclasses.field(default_factory=dict)
    operator: str | None = None
    checkpoint: str | None = None
    source: str = "preset"


def _families_in(preset: str, overrides: dict) -> list[str]:
    """The attnops families a model built from ``preset`` calls."""
    return families_in_config(get_config(preset, **{k: v for k, v in overrides.items() if k != "impl"}))


def _operator_spec(text: str, base_overrides: dict, source: str = "--operator") -> ModelSpec:
    family, _, impl = text.partition(":")
    impl = impl or "auto"
    if family not in FAMILY_PRESET:
        known = ", ".join(FAMILY_PRESET)
        if family in attnops.list_operators():
            raise ValueError(
                f"--operator {text}: the pose model has no encoder built from operator family {family!r} "
                f"(it builds {known}); a new family needs an encoder in posehead/models/encoders.py")
        raise ValueError(f"--operator {text}: unknown operator family {family!r}; pose-model families: {known}")
    if impl != "auto":
        attnops.registry.implementation(family, impl)  # unknown names fail here, with the known ones
    preset = FAMILY_PRESET[family]
    missing = [f for f in _families_in(preset, base_overrides)
               if impl != "auto" and impl not in attnops.get(f).implementations]
    if missing:
        # posehead's config has one ``impl`` for every operator of the model
        raise ValueError(
            f"--operator {text}: {preset} also calls {', '.join(missing)}, which have no implementation "
            f"{impl!r}, and PoseHeadConfig.impl applies to every operator of the model; a per-family "
            "impl setting in posehead.models.config is needed for this")
    key = preset if impl == "auto" else f"{preset}[{family}:{impl}]"
    return ModelSpec(key, preset, {} if impl == "auto" else {"impl": impl}, f"{family}:{impl}", source=source)


def plugin_implementations() -> list[tuple[str, str, str]]:
    """(family, impl, module) of implementations of the pose-model families that come from
    outside the attnops package (third-party plugins of the ``attnops.operators`` group)."""
    found = []
    for family in FAMILY_PRESET:
        for name, impl in attnops.get(family).implementations.items():
            module = getattr(impl.fn, "__module__", "") or ""
            if not (module == "attnops" or module.startswith("attnops.")):
                found.append((family, name, module))
    return found


def model_specs(
    presets: Sequence[str] = PRESET_ORDER,
    operators: Sequence[str] = (),
    checkpoints: dict[str, str] | None = None,
    base_overrides: dict | None = None,
    plugins: bool = True,
) -> tuple[list[ModelSpec], list[str]]:
    """The rows of the report and notes about plugin operators that cannot be measured."""
    checkpoints = dict(checkpoints or {})
    base = dict(base_overrides or {})
    specs: list[ModelSpec] = []
    notes: list[str] = []

    def add(spec: ModelSpec) -> None:
        if all(s.key != spec.key for s in specs):
            specs.append(dataclasses.replace(spec, checkpoint=checkpoints.pop(spec.key, None)))

    for preset in presets:
        add(ModelSpec(preset, preset))
    for text in operators:
        add(_operator_spec(text, base))
    if plugins:
        for family, impl, module in plugin_implementations():
            try:
                add(_operator_spec(f"{family}:{impl}", base, source=f"plugin {module}"))
            except ValueError as e:
                notes.append(f"plugin implementation {family}:{impl} ({module}) not measured: {e}")
        for name in attnops.list_operators():
            op = attnops.get(name)
            if op.source != "builtin" and name not in FAMILY_PRESET:
                notes.append(f"plugin operator {name!r} ({op.source}) not measured: the pose model has no "
                             "encoder built from it")
    if checkpoints:
        raise ValueError(f"--checkpoint for unknown model(s) {sorted(checkpoints)}; models: "
                         f"{', '.join(s.key for s in specs)}")
    return specs, notes


# ----------------------------------------------------------------------------- one model


def _train_device(setting: str) -> torch.device:
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(setting)


def _build_or_train(spec: ModelSpec, s: ReportSettings, root: str, previous: dict | None):
    """(model on CPU, training record, interrupted?)."""
    if spec.checkpoint:
        ckpt = load_checkpoint(spec.checkpoint)
        model = build_model_from_checkpoint(ckpt)
        record = {"source": "checkpoint", "checkpoint": spec.checkpoint, "steps": int(ckpt["step"]),
                  "epochs": int(ckpt["epoch"]), "minutes": float(ckpt["elapsed_s"]) / 60.0,
                  "preset": ckpt["model_config"]["preset"], "overrides": ckpt["model_config"]["overrides"],
                  "trained_on": ckpt.get("dataset", {}).get("names")}
        return model, record, False
    out = os.path.join(s.out, "checkpoints", _safe(spec.key))
    os.makedirs(out, exist_ok=True)
    ignore = os.path.join(s.out, "checkpoints", ".gitignore")
    if not os.path.exists(ignore):  # checkpoints are large and reproducible: keep them out of git
        with open(ignore, "w") as f:
            f.write("*\n")
    config = TrainConfig(
        out=out, data=root, preset=spec.preset, model_overrides={**s.model_overrides, **spec.overrides},
        train_split=s.train_split, test_split="",  # evaluated by the report, not during training
        image_size=s.image_size, minutes=s.minutes_per_model, max_steps=s.steps_per_model,
        batch_size=s.batch_size, lr=s.lr, warmup_steps=s.warmup_steps, device=s.device, seed=s.seed,
        workers=s.workers, progress=s.progress, log_every=10,
    )
    resume = None
    ckpt_path = os.path.join(out, "last.pt")
    if s.resume and previous is not None and previous.get("status") == "interrupted" and os.path.isfile(ckpt_path):
        resume = ckpt_path
    last: dict = {}

    def on_step(step: int, values: dict) -> None:
        last.update(values)

    result = train(config, resume=resume, on_step=on_step)
    record = {"source": "trained", "checkpoint": result.checkpoint, "steps": result.step, "epochs": result.epoch,
              "minutes": result.elapsed_s / 60.0, "resumed_from": resume,
              "budget": {"minutes": s.minutes_per_model, "max_steps": s.steps_per_model},
              "final_loss": last.get("loss", _last_loss(os.path.join(out, "train_log.jsonl"))),
              "final_loss_terms": {k: v for k, v in last.items() if k.startswith("loss")}}
    return result.model.cpu(), record, result.interrupted


def _last_loss(log_path: str) -> float | None:
    last = None
    try:
        with open(log_path) as f:
            for line in f:
                rec = json.loads(line)
                if "loss" in rec:
                    last = rec["loss"]
    except (OSError, ValueError):
        return None
    return last


def _train_split_name(train_set) -> str:
    parts = getattr(train_set, "datasets", [train_set])
    return ",".join(str(getattr(p, "split", "?")) for p in parts)


def _safe(key: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in key)


def _example_batch(dataset, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    images, K, _ = collate([dataset[i % len(dataset)] for i in range(batch)])
    return images, K


def _evaluate(model: nn.Module, test_set, objects, s: ReportSettings) -> dict[str, Any]:
    device = _train_device(s.device)
    model.to(device)
    result = evaluate_model(model, test_set, objects, device=device, batch_size=s.batch_size,
                            max_images=s.eval_images, progress=s.progress)
    model.cpu()
    summary = result.summary()
    return {**{k: _finite_or_none(v) for k, v in summary.items()}, "split": result.split,
            "device": device.type, "seconds_per_image": result.seconds_per_image,
            "per_class": [dataclasses.asdict(r) for r in result.rows]}


def _finite_or_none(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _measure_model(model: nn.Module, s: ReportSettings, test_set) -> dict[str, Any]:
    config = model.config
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
    fps = [measure_fps(model, images1, K1, "cpu", "float32", s.fps_seconds),
           measure_fps(model, imagesB, KB, "cpu", "float32", s.fps_seconds)]
    if torch.cuda.is_available():
        entry["auto_implementations"]["cuda"] = auto_choices(config, "cuda")
        for dtype in dict.fromkeys([s.cuda_dtype, "float32"]):
            fps.append(measure_fps(model, images1, K1, "cuda", dtype, s.fps_seconds))
            fps.append(measure_fps(model, imagesB, KB, "cuda", dtype, s.fps_seconds))
        model.cpu()
    entry["fps"] = fps
    return entry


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
    os.makedirs(s.out, exist_ok=True)
    json_path = os.path.join(s.out, "report.json")
    previous = _load_previous(json_path) if s.resume else None
    prev_models = {}
    if previous and previous.get("settings", {}).get("signature") == s.signature():
        prev_models = {m["key"]: m for m in previous.get("models", [])}
    elif previous and s.progress:
        print("--resume: the previous report's settings differ; measuring every model again", flush=True)

    root = s.data if s.data is not None else ensure_default_dataset(progress=s.progress)
    data_cfg = TrainConfig(out=s.out, data=root, train_split=s.train_split, test_split=s.test_split,
                           image_size=s.image_size, max_steps=1, progress=s.progress)
    train_set, test_set, objects = open_datasets(data_cfg)
    if test_set is None:
        raise FileNotFoundError(f"{root}: no test split {s.test_split!r} to evaluate on")
    specs, notes = model_specs(s.presets, s.operators, s.checkpoints, s.model_overrides, s.plugins)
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
            "dataset": {"root": os.path.abspath(root), "synthetic": synthetic,
                        "default": s.data is None, "train_split": _train_split_name(train_set),
                        "train_images": len(train_set), "test_split": s.test_split, "test_images": len(test_set),
                        "eval_images": min(len(test_set), s.eval_images or len(test_set)),
                        "classes": list(objects.names), "symmetric": objects.symmetric.tolist(),
                        "image_size": image_size},
            "train_device": _train_device(s.device).type,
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
        print(f"posehead report: {len(specs)} model(s) [{', '.join(sp.key for sp in specs)}] on {root} "
              f"({len(train_set)} train / {report['settings']['dataset']['eval_images']} eval images of "
              f"{image_size[0]}x{image_size[1]}); {torch.get_num_threads()} CPU thread(s); "
              f"training device {report['settings']['train_device']}", flush=True)
    try:
        floor_model = MeanPoseBaseline.fit(train_set, len(objects))
        report["floor"] = {"predictor": "mean training pose (posehead.evaluation.MeanPoseBaseline)",
                           **_evaluate(floor_model, test_set, objects, s)}
        save()
        for i, spec in enumerate(specs, 1):
            prev = prev_models.get(spec.key)
            if prev is not None and prev.get("status") == "done" and prev.get("checkpoint_given") == spec.checkpoint:
                report["models"].append(prev)
                if s.progress:
                    print(f"[{i}/{len(specs)}] {spec.key}: reused from the previous report", flush=True)
                save()
                continue
            if s.progress:
                budget = (f"checkpoint {spec.checkpoint}" if spec.checkpoint else
                          " / ".join(x for x in (f"{s.minutes_per_model:g} min" if s.minutes_per_model else "",
                                                 f"{s.steps_per_model} steps" if s.steps_per_model else "") if x))
                print(f"[{i}/{len(specs)}] {spec.key}: {budget}", flush=True)
            entry: dict[str, Any] = {"key": spec.key, "preset": spec.preset, "operator": spec.operator,
                                     "source": spec.source, "overrides": {**s.model_overrides, **spec.overrides},
                                     "checkpoint_given": spec.checkpoint, "status": "running"}
            report["models"].append(entry)
            t0 = time.perf_counter()
            try:
                model, training, interrupted = _build_or_train(spec, s, root, prev)
                entry["training"] = training
                if interrupted:
                    entry["status"] = "interrupted"
                    save()
                    raise KeyboardInterrupt
                entry.update(_measure_model(model, s, test_set))
                entry["accuracy"] = _evaluate(model, test_set, objects, s)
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
                print(f"  {spec.key}: AUC ADD-S {pct_text(acc['auc_add_s'])}, AUC ADD(-S) {pct_text(acc['auc_add_or_add_s'])}, "
                      f"{entry['params'] / 1e6:.2f} M params, {entry['flops']['total'] / 1e9:.3f} GFLOPs, "
                      f"{entry['fps'][0]['fps']:.1f} fps (CPU, batch 1); {entry['seconds']:.0f} s", flush=True)
    except KeyboardInterrupt:
        for m in report["models"]:
            if m.get("status") == "running":
                m["status"] = "interrupted"
        save()
        raise
    save()
    return report
