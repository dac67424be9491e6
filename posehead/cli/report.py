"""``posehead report``: the command line of ``posehead.report.run_report``.

    posehead report --quick --out benchmarks/results                 # reference weights, CPU figures
    posehead report --quick --train --out runs/quick-train           # retrain every preset, same steps
    posehead report --device cuda --steps-per-model 6000 --train-jobs 4 --train-images 20000 \
        --export-weights posehead/weights --out runs/reference       # how the reference weights were made
    posehead report --minutes-per-model 30 --data /data/ycbv --image-size 240x320 --out runs/ycbv
    posehead report --checkpoint model_b=runs/b/last.pt --operator deformable:reference --out runs/r
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

from ..checkpoint import CheckpointError
from ..data import BOPFormatError
from ..models import PRESET_ORDER, WEIGHT_STORAGES, list_presets
from ..report import model_specs, run_report
from ..report_settings import QUICK, QUICK_TRAIN, ReportSettings
from . import args as shared
from .args import non_negative_int, parse_checkpoint, positive_float, positive_int
from .signals import exit_code, interruption_name

__all__ = ["DESCRIPTION", "HELP", "add_arguments", "run", "settings_from_args"]


HELP = "per-operator report: params, FLOPs, fps and accuracy of every preset (report.md/json, plots)"
DESCRIPTION = (
    "Train (or load) every preset and named operator, then measure parameters, FLOPs, fps and "
    "pose accuracy; writes OUT/report.md, OUT/report.json and PNG plots, updated after every model."
)


#: what ``--train`` changes in ``--quick``'s benchmark configuration (for its help text)
_QUICK_TRAIN_SWITCHES = {
    k: v for k, v in QUICK_TRAIN["model_overrides"].items() if QUICK["model_overrides"].get(k, object()) != v
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    shared.add_out_argument(p, default="report", help="output folder (default ./report)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="the benchmark configuration on a 2-core CPU in a few minutes: evaluate the reference "
        "weights of every preset and measure params, FLOPs and fps: "
        + ", ".join(f"{k}={v}" for k, v in QUICK.items() if k != "model_overrides")
        + "; model "
        + json.dumps(QUICK["model_overrides"]),
    )
    p.add_argument(
        "--train",
        action="store_true",
        help="with --quick: retrain every preset instead of loading the reference weights ("
        + ", ".join(f"{k}={v}" for k, v in QUICK_TRAIN.items() if k not in ("pretrained", "model_overrides"))
        + ", the benchmark configuration with "
        + ", ".join(f"{k}={json.dumps(v)}" for k, v in _QUICK_TRAIN_SWITCHES.items())
        + "; about 15 min on a 2-core CPU)",
    )
    p.add_argument(
        "--pretrained",
        action="store_true",
        help="evaluate the reference weights (posehead/weights) instead of training (--quick's default)",
    )
    p.add_argument(
        "--train-images",
        type=positive_int,
        default=None,
        help="training images of the embedded synthetic benchmark (default 400; rendered once, cached)",
    )
    p.add_argument(
        "--train-seed",
        type=non_negative_int,
        default=None,
        help="render the embedded benchmark's training images from this seed (default: the benchmark's, 0); "
        "the test split stays the same, so a warm-started run can train on fresh images",
    )
    p.add_argument(
        "--train-jobs",
        type=positive_int,
        default=None,
        help="train this many models side by side on the device, each its own process (default 1)",
    )
    p.add_argument(
        "--holdout-seed",
        type=int,
        default=None,
        help="also score every model on a test split rendered from this seed (--quick: 1)",
    )
    p.add_argument(
        "--export-weights",
        default=None,
        metavar="DIR",
        help="write every trained preset as reference weights (DIR/PRESET.pt, float16 or --weight-storage, "
        "and DIR/PRESET.json, its provenance); posehead/weights is where build_model(pretrained=True) reads",
    )
    p.add_argument(
        "--weight-storage",
        choices=WEIGHT_STORAGES,
        default="float16",
        help="how --export-weights stores them: float16 (default), or int8 matrices with a float32 scale per "
        "output channel (half the bytes; the reference weights lost at most 0.3 points of AUC that way)",
    )
    p.add_argument(
        "--init-weights",
        default=None,
        metavar="DIR",
        help="warm start: every trained preset begins from its weights in DIR (e.g. posehead/weights) with a "
        "fresh optimiser and schedule; exported weights record it and count its steps in total_steps",
    )
    shared.add_data_argument(p, help="BOP dataset folder (default: the embedded synthetic benchmark)")
    p.add_argument(
        "--presets",
        default=",".join(PRESET_ORDER),
        help="comma-separated presets to include (default all four; '' for none)",
    )
    p.add_argument(
        "--operator",
        action="append",
        default=[],
        metavar="FAMILY[:IMPL]",
        help="also measure the preset built around FAMILY with implementation IMPL (repeatable), "
        "e.g. deformable:reference",
    )
    p.add_argument(
        "--no-plugins",
        action="store_true",
        help="leave out third-party implementations found in the attnops.operators plugin group",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        type=parse_checkpoint,
        metavar="MODEL=PATH",
        help="evaluate this checkpoint for MODEL instead of training it (repeatable)",
    )
    p.add_argument(
        "--minutes-per-model", type=positive_float, default=None, help="training budget per model in wall-clock minutes"
    )
    p.add_argument("--steps-per-model", type=positive_int, default=None, help="training budget in optimiser steps")
    shared.add_image_size_argument(p)
    shared.add_set_argument(p, help="model override for every model (JSON value; repeatable)")
    shared.add_batch_size_argument(p, help="training / evaluation batch (default 8)")
    shared.add_lr_argument(p, help="peak learning rate (default 1e-4; quick 1e-3)")
    shared.add_warmup_steps_argument(p, type=non_negative_int, help="linear warm-up steps")
    shared.add_loss_arguments(p, note=" (every model the report trains)")
    shared.add_eval_images_argument(p, help="evaluate on the first N test images")
    shared.add_test_split_argument(p, default="test", help="split to evaluate (default test)")
    shared.add_train_split_argument(p, default="auto", help="training split(s) (default: as posehead train)")
    p.add_argument("--fps-batch", type=positive_int, default=None, help="the larger fps batch (default 8)")
    p.add_argument("--fps-seconds", type=positive_float, default=None, help="timed seconds per fps figure (default 2)")
    shared.add_compile_argument(
        p,
        help="torch.compile mode of the training forward and of the CUDA fps figures: off (default), "
        "default, reduce-overhead (CUDA graphs), max-autotune",
    )
    p.add_argument(
        "--cuda-dtype",
        choices=("bfloat16", "float16", "float32"),
        default="bfloat16",
        help="autocast dtype of the CUDA fps figures (float32 is always measured too)",
    )
    p.add_argument(
        "--no-onnxruntime",
        action="store_true",
        help="skip the ONNX Runtime CPU fps (by default each model is exported to ONNX and timed in onnxruntime "
        "when it is installed: 10-40 s of export per model on a 2-core CPU)",
    )
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (quick: 1)")
    shared.add_device_argument(p, help="training / evaluation device: auto (default), cpu, cuda")
    shared.add_seed_argument(p, help="seed of weights and data order (default 0)")
    shared.add_workers_argument(p, type=non_negative_int, help="data loader processes (default 0)")
    p.add_argument(
        "--cache-images",
        action="store_true",
        help="--train: each training process decodes the training split into memory before its first "
        "step (the same batches, bit for bit): for GPU runs bound by the data loader",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="reuse finished models of OUT/report.json (same settings) and resume an interrupted one",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start again in an OUT holding a report, replacing it and its trained models "
        "(without it, or --resume, such a folder is refused)",
    )
    shared.add_quiet_argument(p, help="no progress output")


def settings_from_args(args: argparse.Namespace) -> ReportSettings:
    if args.train and not args.quick:
        raise ValueError("--train goes with --quick (without --quick every model trains unless --pretrained)")
    if args.train and args.pretrained:
        raise ValueError("--train and --pretrained exclude each other")
    q = {**QUICK, **QUICK_TRAIN} if args.train else QUICK if args.quick else {}

    def pick(name: str, default: Any) -> Any:
        v = getattr(args, name, None)
        return v if v is not None else q.get(name, default)

    presets = tuple(p.strip() for p in args.presets.split(",") if p.strip())
    unknown = [p for p in presets if p not in list_presets()]
    if unknown:
        raise ValueError(f"unknown preset(s) {unknown}; presets: {', '.join(list_presets())}")
    checkpoints = dict(args.checkpoint)
    minutes = args.minutes_per_model
    steps = (
        args.steps_per_model if args.steps_per_model is not None else (None if minutes else q.get("steps_per_model"))
    )
    s = ReportSettings(
        out=args.out,
        data=args.data,
        presets=presets,
        operators=tuple(args.operator),
        checkpoints=checkpoints,
        plugins=not args.no_plugins,
        quick=args.quick,
        image_size=pick("image_size", None),
        model_overrides={**q.get("model_overrides", {}), **dict(args.overrides)},
        minutes_per_model=minutes,
        steps_per_model=steps,
        batch_size=pick("batch_size", 8),
        lr=pick("lr", 1e-4),
        warmup_steps=pick("warmup_steps", 100),
        loss_weights=dict(args.loss_weights),
        matcher_costs=dict(args.matcher_costs),
        train_split=args.train_split,
        test_split=args.test_split,
        eval_images=pick("eval_images", None),
        fps_batch=pick("fps_batch", 8),
        fps_seconds=pick("fps_seconds", 2.0),
        cuda_dtype=args.cuda_dtype,
        compile=args.compile,
        onnxruntime_fps=not args.no_onnxruntime,
        threads=pick("threads", None),
        device=args.device,
        seed=args.seed,
        workers=args.workers,
        cache_images=args.cache_images,
        progress=not args.quiet,
        resume=args.resume,
        overwrite=args.overwrite,
        pretrained=args.pretrained or q.get("pretrained", False),
        train_images=pick("train_images", None),
        train_seed=args.train_seed,
        train_jobs=pick("train_jobs", 1),
        holdout_seed=pick("holdout_seed", None),
        export_weights=args.export_weights,
        weight_storage=args.weight_storage,
        init_weights=args.init_weights,
        command=getattr(args, "command_line", None),
    )
    if s.train_seed is not None and s.data is not None:
        raise ValueError(
            f"--train-seed renders the embedded benchmark's training images; it cannot go with --data {s.data}"
        )
    if s.init_weights and s.pretrained:
        raise ValueError(
            "--init-weights warm-starts the models the report trains; the reference weights are evaluated "
            "as they are (--quick without --train, or --pretrained): add --train"
        )
    if s.weight_storage != "float16" and not s.export_weights:
        raise ValueError(
            f"--weight-storage {s.weight_storage} says how --export-weights stores weights: add --export-weights DIR"
        )
    if s.export_weights and s.pretrained:
        raise ValueError(
            "--export-weights writes trained models; it cannot go with the reference weights "
            "(--quick without --train, or --pretrained)"
        )
    return s


def _needs_budget(s: ReportSettings) -> bool:
    return s.minutes_per_model is None and s.steps_per_model is None


def run(args: argparse.Namespace) -> int:
    try:
        s = settings_from_args(args)
        specs, _ = model_specs(s.presets, s.operators, s.checkpoints, s.model_overrides, s.plugins, s.pretrained)
        if not specs:
            raise ValueError("nothing to measure: give --presets, --operator or plugin implementations")
        untrained = [sp.key for sp in specs if not (sp.checkpoint or sp.pretrained)]
        if untrained and _needs_budget(s):
            raise ValueError(
                f"{', '.join(untrained)} need a training budget: --steps-per-model or "
                "--minutes-per-model (or --quick, --pretrained, or --checkpoint MODEL=PATH)"
            )
        start = time.perf_counter()
        report = run_report(s)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM under posehead.cli.main
        print(
            f"\n{interruption_name(e)}: partial report in {os.path.join(args.out, 'report.md')}; "
            "continue with the same command plus --resume",
            file=sys.stderr,
        )
        return exit_code(e)
    except (ValueError, FileNotFoundError, BOPFormatError, CheckpointError) as e:
        print(f"posehead report: error: {e}", file=sys.stderr)
        return 2
    with open(os.path.join(s.out, "report.md")) as f:
        print("\n" + f.read())
    print(
        f"wrote {os.path.join(s.out, 'report.md')}, report.json and plots in "
        f"{(time.perf_counter() - start) / 60:.1f} min"
    )
    failed = [m["key"] for m in report["models"] if m.get("status") != "done"]
    return 1 if failed else 0
