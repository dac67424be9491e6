"""How a report row gets its model.

Trained here (one at a time in this process, or ``--train-jobs`` side by side as ``posehead train``
processes, :mod:`posehead.train_jobs`), loaded from a checkpoint, or the reference weights
(``build_model(preset, pretrained=True)``); and ``--export-weights``, which writes a trained
preset as reference weights with its provenance.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from collections.abc import Sequence

from torch import nn

from .checkpoint import build_model_from_checkpoint, load_checkpoint, warm_start_totals
from .engine import train
from .models import build_model, check_classes, save_pretrained, weights_path
from .recipe import TrainConfig
from .report_settings import ReportSettings
from .report_specs import ModelSpec
from .train_jobs import TrainJob, run_train_jobs

__all__ = ["build_or_train", "checkpoint_dir", "export_weights", "train_side_by_side", "trained_side_by_side"]


def _checkpoint_record(path: str, source: str = "checkpoint") -> tuple[nn.Module, dict]:
    ckpt = load_checkpoint(path)
    record = {
        "source": source,
        "checkpoint": path,
        "steps": int(ckpt["step"]),
        "epochs": int(ckpt["epoch"]),
        "minutes": float(ckpt["elapsed_s"]) / 60.0,
        "preset": ckpt["model_config"]["preset"],
        "overrides": ckpt["model_config"]["overrides"],
        "trained_on": ckpt.get("dataset", {}).get("names"),
        "final_loss": _last_loss(os.path.join(os.path.dirname(path), "train_log.jsonl")),
        "init": ckpt.get("init"),
    }
    return build_model_from_checkpoint(ckpt, path), record


def _pretrained_model(spec: ModelSpec, objects) -> tuple[nn.Module, dict]:
    model = build_model(spec.preset, pretrained=True, **spec.overrides)
    prov = model.pretrained
    check_classes(prov, objects.names, "the report's dataset")
    record = {
        "source": "pretrained",
        "weights": weights_path(spec.preset),
        "steps": prov["training"].get("total_steps", prov["training"]["steps"]),
        "epochs": prov["training"].get("epochs"),
        "minutes": prov["training"].get("total_minutes", prov["training"]["minutes"]),
        "preset": spec.preset,
        "trained_on": prov.get("device"),
        "final_loss": prov["training"].get("final_loss"),
        "command": prov.get("command"),
    }
    return model, record


def checkpoint_dir(s: ReportSettings, key: str) -> str:
    out = os.path.join(s.out, "checkpoints", _safe(key))
    os.makedirs(out, exist_ok=True)
    ignore = os.path.join(s.out, "checkpoints", ".gitignore")
    if not os.path.exists(ignore):  # checkpoints are large and reproducible: keep them out of git
        with open(ignore, "w") as f:
            f.write("*\n")
    return out


def _train_config(spec: ModelSpec, s: ReportSettings, root: str) -> TrainConfig:
    """The training run of one report row, in this process or as a ``posehead train`` job."""
    return TrainConfig(
        out=checkpoint_dir(s, spec.key),
        data=root,
        preset=spec.preset,
        model_overrides={**s.model_overrides, **spec.overrides},
        train_split=s.train_split,
        test_split="",  # evaluated by the report, not during training
        image_size=s.image_size,
        minutes=s.minutes_per_model,
        max_steps=s.steps_per_model,
        batch_size=s.batch_size,
        lr=s.lr,
        warmup_steps=s.warmup_steps,
        loss_weights=dict(s.loss_weights),
        matcher_costs=dict(s.matcher_costs),
        compile=s.compile,
        device=s.device,
        seed=s.seed,
        init_weights=s.init_weights,
        workers=s.workers,
        cache_images=s.cache_images,
        progress=s.progress,
        log_every=10,
    )


def build_or_train(spec: ModelSpec, s: ReportSettings, root: str, previous: dict | None, objects):
    """(model on CPU, training record, interrupted?)."""
    if spec.pretrained:
        return (*_pretrained_model(spec, objects), False)
    if spec.checkpoint:
        return (*_checkpoint_record(spec.checkpoint), False)
    config = _train_config(spec, s, root)
    out = config.out
    resume = None
    ckpt_path = os.path.join(out, "last.pt")
    if s.resume and previous is not None and previous.get("status") == "interrupted" and os.path.isfile(ckpt_path):
        resume = ckpt_path
    last: dict = {}

    def on_step(step: int, values: dict) -> None:
        last.update(values)

    result = train(config, resume=resume, on_step=on_step)
    record = {
        "source": "trained",
        "checkpoint": result.checkpoint,
        "steps": result.step,
        "epochs": result.epoch,
        "minutes": result.elapsed_s / 60.0,
        "resumed_from": resume,
        "init": result.init,
        "budget": {"minutes": s.minutes_per_model, "max_steps": s.steps_per_model},
        "final_loss": last.get("loss", _last_loss(os.path.join(out, "train_log.jsonl"))),
        "final_loss_terms": {k: v for k, v in last.items() if k.startswith("loss")},
    }
    return result.model.cpu(), record, result.interrupted


def trained_side_by_side(s: ReportSettings, key: str) -> tuple[nn.Module, dict]:
    """(model on CPU, training record) of a row :func:`train_side_by_side` trained."""
    model, record = _checkpoint_record(os.path.join(checkpoint_dir(s, key), "last.pt"), source="trained")
    record["budget"] = {"minutes": s.minutes_per_model, "max_steps": s.steps_per_model}
    return model, record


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


def _safe(key: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in key)


def train_side_by_side(specs: Sequence[ModelSpec], s: ReportSettings, root: str, prev_models: dict) -> dict:
    """Train every spec that needs training as ``s.train_jobs`` parallel ``posehead train``
    processes (:mod:`posehead.train_jobs`); key → error text or None."""
    todo = [
        sp
        for sp in specs
        if not (sp.checkpoint or sp.pretrained) and prev_models.get(sp.key, {}).get("status") != "done"
    ]
    if not todo:
        return {}
    jobs = []
    for sp in todo:
        config = dataclasses.replace(_train_config(sp, s, root), progress=False)  # each job logs to its train.out
        out = config.out
        resume = (
            s.resume
            and prev_models.get(sp.key, {}).get("status") == "interrupted"
            and os.path.isfile(os.path.join(out, "last.pt"))
        )
        # a report run again (--overwrite, or --resume of a model it cannot resume) trains that
        # model afresh in its own folder, which the earlier report left a run in
        overwrite = (s.overwrite or s.resume) and not resume
        jobs.append(TrainJob(sp.key, config, resume, overwrite))
    if s.progress:
        print(f"training {len(jobs)} model(s), {s.train_jobs} at a time", flush=True)
    return run_train_jobs(jobs, s.train_jobs, threads=s.threads, progress=s.progress)


def export_weights(model: nn.Module, spec: ModelSpec, entry: dict, report: dict, s: ReportSettings) -> dict:
    """Write ``model`` as ``spec.preset``'s reference weights into ``s.export_weights``."""
    settings, tr = report["settings"], entry["training"]
    total_steps, total_minutes = warm_start_totals(tr["steps"], tr["minutes"], tr.get("init"))
    cuda = settings.get("cuda") or {}
    device = cuda.get("device_name") if settings["train_device"] == "cuda" else settings["environment"]["device_name"]
    summary = ("auc_add_s", "auc_add_or_add_s", "accuracy_add_or_add_s_01d", "detected_fraction", "instances")
    provenance = {
        "command": s.command or " ".join(sys.argv),
        "commit": settings.get("git_commit"),
        "date": settings["date"],
        "device": device,
        "torch": settings["environment"]["torch"],
        "training": {
            "steps": tr["steps"],
            "epochs": tr.get("epochs"),
            "minutes": tr["minutes"],
            "final_loss": tr.get("final_loss"),
            "batch_size": s.batch_size,
            "lr": s.lr,
            "warmup_steps": s.warmup_steps,
            "seed": s.seed,
            # a warm start (--init-weights) trained these steps on top of the weights it began from
            "initialised_from": tr.get("init"),
            "total_steps": total_steps,
            "total_minutes": total_minutes,
        },
        "dataset": {k: settings["dataset"][k] for k in ("synthetic", "train_images", "test_images", "classes")},
        "metrics": {
            "test": {k: entry["accuracy"].get(k) for k in summary},
            "holdout": {k: entry["holdout"].get(k) for k in summary} if entry.get("holdout") else None,
            "floor": {k: report["floor"].get(k) for k in summary},
        },
    }
    assert s.export_weights is not None  # the report exports only when a folder is set
    pt, meta = save_pretrained(model, spec.preset, provenance, s.export_weights, storage=s.weight_storage)
    if s.progress:
        print(f"  exported {pt} and {meta}", flush=True)
    return {"weights": pt, "provenance": meta}
