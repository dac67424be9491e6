"""``posehead evaluate``: score a checkpoint (or the mean-pose baseline) on a split.

Writes ``OUT/predictions.csv`` (BOP results format), ``OUT/metrics.json`` and ``OUT/table.md``
(``posehead.evaluation.write_evaluation``).
"""

from __future__ import annotations

import argparse
import sys

from torch import nn

from ..checkpoint import CheckpointError, build_model_from_checkpoint, load_checkpoint
from ..data import BOPDataset, BOPFormatError, ensure_default_dataset
from ..distributed import resolve_device
from ..evaluation import MeanPoseBaseline, evaluate_model, write_evaluation
from ..models import build_model, check_classes, list_presets, weights_path
from ..recipe import TrainConfig, open_datasets
from ..run_folder import refuse_earlier_run
from . import args as shared
from .args import positive_int

__all__ = ["DESCRIPTION", "HELP", "add_arguments", "run"]


HELP = "score a checkpoint (or the mean-pose baseline) on a split: BOP CSV, metrics JSON, table"
DESCRIPTION = (
    "Run a trained checkpoint on a BOP split and write OUT/predictions.csv (BOP results format), "
    "OUT/metrics.json and OUT/table.md (per-class AUC of ADD-S, AUC of ADD(-S), ADD(-S) < 0.1 d). "
    "--mean-pose-baseline scores the predictor that always answers the mean training pose instead."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="CKPT", help="a last.pt written by posehead train")
    src.add_argument(
        "--pretrained",
        metavar="PRESET",
        choices=list_presets(),
        help="the reference weights of PRESET (posehead/weights), at the benchmark configuration; "
        "default data: the embedded synthetic benchmark",
    )
    src.add_argument(
        "--mean-pose-baseline",
        action="store_true",
        help="evaluate the mean-training-pose predictor (fitted on the training split's annotations)",
    )
    shared.add_data_argument(
        p, help="BOP dataset folder; default: the checkpoint's training data (or the embedded synthetic dataset)"
    )
    p.add_argument("--split", default="test", help="split folder to evaluate (default test)")
    shared.add_train_split_argument(
        p,
        help="with --mean-pose-baseline: split(s) the mean is taken over (default: as posehead train)",
    )
    p.add_argument(
        "--keyframes",
        default=None,
        help="only these images: a keyframe.txt ('0048/000001' lines) or a BOP test_targets json",
    )
    shared.add_out_argument(p, help="output folder for predictions.csv, metrics.json, table.md")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the outputs of an earlier evaluation in --out (without it such a folder is refused)",
    )
    shared.add_batch_size_argument(p, default=8, help="images per forward pass (default 8)")
    shared.add_device_argument(p, help="auto (default), cpu, cuda, cuda:1")
    shared.add_amp_argument(p, help="autocast on GPU (auto = bf16); CPU runs float32")
    shared.add_image_size_argument(p, help="resize images to HEIGHTxWIDTH (default: the checkpoint's training size)")
    p.add_argument("--max-images", type=positive_int, default=None, help="evaluate the first N images only")
    shared.add_min_visib_fract_argument(
        p,
        default=0.1,
        help="ground-truth instances less visible than this are not scored (default 0.1)",
    )
    p.add_argument(
        "--points", type=positive_int, default=1000, help="model points per object for ADD/ADD-S (default 1000)"
    )
    shared.add_workers_argument(p, help="data loader processes (default 0)")
    shared.add_quiet_argument(p)


def run(args: argparse.Namespace) -> int:
    try:
        refuse_earlier_run(args.out, "evaluate", resume=False, overwrite=args.overwrite)
        device = resolve_device(args.device)
        ckpt = load_checkpoint(args.checkpoint) if args.checkpoint else None
        cfg = ckpt["config"] if ckpt else {}
        data = args.data or cfg.get("data") or ensure_default_dataset(progress=not args.quiet)
        image_size = args.image_size or (tuple(cfg["image_size"]) if cfg.get("image_size") else None)
        dataset = BOPDataset(
            data, args.split, image_size=image_size, min_visib_fract=args.min_visib_fract, keyframes=args.keyframes
        )
        model: nn.Module  # a PoseHeadModel or the mean-pose baseline
        if args.pretrained:
            model = build_model(args.pretrained, pretrained=True)
            prov = model.pretrained
            check_classes(prov, dataset.objects.names, data)
            extra = {
                "title": f"{args.pretrained} reference weights on {args.split}",
                "preset": args.pretrained,
                "weights": weights_path(args.pretrained),
                "train_step": prov["training"]["steps"],
                "train_minutes": prov["training"]["minutes"],
            }
        elif ckpt:
            if dataset.objects.names != list(ckpt["dataset"]["names"]):
                raise ValueError(
                    f"{args.checkpoint} was trained on objects {ckpt['dataset']['names']}, "
                    f"but {data} has {dataset.objects.names}"
                )
            model = build_model_from_checkpoint(ckpt, args.checkpoint)
            extra = {
                "title": f"{ckpt['config']['preset']} on {args.split}",
                "checkpoint": args.checkpoint,
                "preset": ckpt["config"]["preset"],
                "train_step": ckpt["step"],
                "train_minutes": ckpt["elapsed_s"] / 60.0,
            }
        else:
            tcfg = TrainConfig(
                out=args.out,
                data=data,
                train_split=args.train_split or "auto",
                test_split="",
                image_size=image_size,
                min_visib_fract=args.min_visib_fract,
                max_steps=1,
                progress=not args.quiet,
            )
            train_set, _, objects = open_datasets(tcfg)
            model = MeanPoseBaseline.fit(train_set, len(objects))
            extra = {"title": f"mean training pose baseline on {args.split}", "predictor": "mean_pose_baseline"}
        model.to(device)
        result = evaluate_model(
            model,
            dataset,
            device=device,
            batch_size=args.batch_size,
            amp=args.amp,
            max_images=args.max_images,
            eval_points=args.points,
            workers=args.workers,
            progress=not args.quiet,
        )
        extra["data"] = data
        paths = write_evaluation(result, args.out, extra)
    except (ValueError, FileNotFoundError, BOPFormatError, CheckpointError) as e:
        print(f"posehead evaluate: error: {e}", file=sys.stderr)
        return 2
    print(result.table())
    if result.breakdown:
        print("\n" + result.breakdown_table())
    s = result.summary()
    print(
        f"\nmean AUC ADD-S {100 * s['auc_add_s']:.1f}, AUC ADD(-S) {100 * s['auc_add_or_add_s']:.1f} over "
        f"{s['instances']} instances; wrote {', '.join(paths.values())}"
    )
    return 0
