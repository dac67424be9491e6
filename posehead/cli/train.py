"""``posehead train``: the command line of ``posehead.engine.train``."""

from __future__ import annotations

import argparse
import sys

from ..checkpoint import load_checkpoint
from ..data import BOPFormatError
from ..engine import train
from ..recipe import TrainConfig
from ..run_folder import refuse_earlier_run
from . import args as shared
from .args import positive_float, positive_int

__all__ = ["DESCRIPTION", "HELP", "add_arguments", "config_from_args", "run"]


HELP = "train a pose model on a BOP-format dataset (DDP via torchrun)"
DESCRIPTION = (
    "Train with AdamW, linear warm-up + cosine decay, gradient clipping and (on GPU) bf16 "
    "autocast. Checkpoints OUT/last.pt every epoch and on Ctrl-C/SIGTERM; --resume continues exactly. "
    "An --out folder holding a run is refused unless --resume or --overwrite. "
    "Several processes: torchrun --nproc-per-node N -m posehead train ..."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    shared.add_data_argument(
        p,
        help="BOP dataset folder (models/, train_*/, test/); default: the embedded synthetic "
        "dataset, generated on first use under $POSEHEAD_DATA or ~/.cache/posehead",
    )
    p.add_argument(
        "--preset",
        default=None,
        help="model preset of posehead.build_model: baseline, model_a, model_b (default), model_c",
    )
    shared.add_set_argument(
        p,
        help="model override passed to build_model, VALUE as JSON "
        "(repeatable: --set d_model=64 --set decoder_layers=2)",
    )
    shared.add_loss_arguments(p)
    shared.add_out_argument(p, help="output folder: last.pt, train_log.jsonl, config.json")
    budget = p.add_argument_group("budget (at least one; the run ends at the first reached)")
    budget.add_argument("--epochs", type=positive_int, default=None, help="number of passes over the training split")
    budget.add_argument(
        "--minutes",
        type=positive_float,
        default=None,
        help="wall-clock training minutes (evaluation excluded); the LR schedule follows time",
    )
    budget.add_argument("--max-steps", type=positive_int, default=None, help="optimiser steps")
    p.add_argument(
        "--resume",
        default=None,
        metavar="CKPT",
        help="continue the run of this checkpoint (its settings are reused; budget options given "
        "here replace its budget)",
    )
    p.add_argument(
        "--init-weights",
        default=None,
        metavar="PATH",
        help="warm start: begin from these weights (a reference-weights folder such as posehead/weights, "
        "or a last.pt) with a fresh optimiser, schedule and step count; the model must have their "
        "configuration, except that --set box_readout=K may add a readout (it starts at zero output); "
        "--resume continues a run instead",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start a new run in an --out folder that holds one, replacing its last.pt, config.json "
        "and train_log.jsonl (without it, or --resume, such a folder is refused)",
    )
    shared.add_batch_size_argument(p, help="images per step per process (default 8)")
    shared.add_lr_argument(p, help="peak AdamW learning rate (default 1e-4)")
    p.add_argument("--weight-decay", type=float, default=None, help="AdamW weight decay (default 1e-4)")
    shared.add_warmup_steps_argument(p, help="linear warm-up steps (default 100)")
    p.add_argument("--clip-grad", type=float, default=None, help="gradient max-norm, 0 = off (default 0.1)")
    # default None: unset, so --resume keeps the checkpoint's setting (TrainConfig holds the defaults)
    shared.add_amp_argument(p, default=None, help="autocast on GPU: auto = bf16 (default); CPU always runs float32")
    shared.add_compile_argument(
        p,
        default=None,
        help="torch.compile the training forward: off (default), default, reduce-overhead (CUDA graphs "
        "on the GPU: these models are launch-bound there), max-autotune",
    )
    shared.add_device_argument(p, default=None, help="auto (default: cuda if available), cpu, cuda, cuda:1")
    shared.add_workers_argument(p, default=None, help="data loader processes (default 0 = in-process)")
    p.add_argument(
        "--cache-images",
        action="store_const",
        const=True,
        default=None,
        help="decode the training split into memory before the first step (the same batches, bit for "
        "bit; 37 KB an image at 96x128): for GPU runs bound by the data loader",
    )
    shared.add_seed_argument(p, default=None, help="seed of initial weights and data order (default 0)")
    shared.add_image_size_argument(p)
    shared.add_train_split_argument(
        p,
        help="training split folder(s), comma-separated (default: the first of train_synt, "
        "train_pbr, train_real, train)",
    )
    shared.add_test_split_argument(p, help="split evaluated during training (default test)")
    p.add_argument("--eval-every", type=positive_int, default=None, help="evaluate every N epochs (default 1)")
    shared.add_eval_images_argument(
        p,
        help="evaluate on the first N test images only (default all; under DDP rank 0 evaluates "
        "while the others wait, so keep it short for large test sets)",
    )
    shared.add_min_visib_fract_argument(p, help="ignore instances less visible than this (default 0.1)")
    shared.add_quiet_argument(p, help="no progress bars")


_CLI_FIELDS = (
    "data",
    "preset",
    "epochs",
    "minutes",
    "max_steps",
    "batch_size",
    "lr",
    "weight_decay",
    "warmup_steps",
    "clip_grad",
    "amp",
    "compile",
    "device",
    "workers",
    "cache_images",
    "seed",
    "init_weights",
    "image_size",
    "train_split",
    "test_split",
    "eval_every",
    "eval_images",
    "min_visib_fract",
)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    given = {k: getattr(args, k) for k in _CLI_FIELDS if getattr(args, k) is not None}
    if args.resume:
        base = load_checkpoint(args.resume)["config"]
        if any(k in given for k in ("epochs", "minutes", "max_steps")):
            for k in ("epochs", "minutes", "max_steps"):
                base[k] = None
        base.update(given)
        base["out"] = args.out
        if args.overrides:
            base["model_overrides"] = {**base.get("model_overrides", {}), **dict(args.overrides)}
        for key in ("loss_weights", "matcher_costs"):
            if getattr(args, key):
                base[key] = {**base.get(key, {}), **dict(getattr(args, key))}
    else:
        base = {
            **given,
            "out": args.out,
            "model_overrides": dict(args.overrides),
            "loss_weights": dict(args.loss_weights),
            "matcher_costs": dict(args.matcher_costs),
        }
    base["progress"] = not args.quiet
    return TrainConfig.from_dict(base)


def run(args: argparse.Namespace) -> int:
    try:
        if args.resume and args.init_weights:
            raise ValueError("--init-weights starts a new run and --resume continues one: give one of them")
        refuse_earlier_run(args.out, "train", resume=bool(args.resume), overwrite=args.overwrite)
        config = config_from_args(args)
        result = train(config, resume=args.resume)
    except (ValueError, FileNotFoundError, BOPFormatError) as e:
        print(f"posehead train: error: {e}", file=sys.stderr)
        return 2
    return 130 if result.interrupted else 0
