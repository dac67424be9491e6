"""The training loop: ``train`` (AdamW, warm-up + cosine, clipping, AMP, DDP, exact resume); it
evaluates with ``posehead.evaluation.evaluate_model`` (BOP-style scoring of any ``model(images, K)``).

One process (``posehead train ...``) or several through torchrun
(``torchrun --nproc-per-node 2 -m posehead train ...``: NCCL on GPUs, gloo on CPU;
``posehead.distributed``). Rank 0 alone logs, evaluates and writes checkpoints.

Checkpoints (``OUT/last.pt``, written every epoch, at the end, on Ctrl-C/SIGTERM — the step in
flight finishes first; a second Ctrl-C stops at once, unsaved — and before failing on a bad data
file, one process only) are described in
``posehead.checkpoint``. Data order is a pure function of (seed, epoch), so ``--resume``
continues exactly where the interrupted run stopped: same batches, same dropout, same
parameters, bit for bit on CPU.

Evaluation follows ``posehead.metrics`` (the YCB-Video toolbox rules: each ground-truth
instance takes the best prediction of its class; a missing one counts as an infinite error).
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from .checkpoint import (
    CHECKPOINT_FORMAT,
    atomic_save,
    load_checkpoint,
    load_initial_weights,
    load_weights,
    model_code_fingerprint,
    rng_state,
    set_rng_state,
    warn_if_code_changed,
)
from .data import BOPFormatError, collate, ensure_default_dataset
from .data.memory_cache import InMemoryDataset
from .data.target_batch import TargetBatch
from .distributed import init_distributed, synced_seconds
from .evaluation import evaluate_model
from .models import build_model
from .recipe import (
    EpochSampler,
    TrainConfig,
    batches,
    build_criterion,
    compile_model,
    learning_rate_factor,
    open_datasets,
)
from .run_folder import start_run_folder

__all__ = ["TrainResult", "train"]


@dataclasses.dataclass
class TrainResult:
    model: nn.Module
    step: int
    epoch: int
    elapsed_s: float
    interrupted: bool
    history: list
    checkpoint: str | None
    init: dict | None = None  # where a warm start's weights came from (load_initial_weights)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _amp_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    if device.type != "cuda" or amp == "off":
        return None
    if amp == "fp16":
        return torch.float16
    return torch.bfloat16  # auto / bf16


class _StopFlag:
    """Set by SIGINT / SIGTERM; the loop finishes its step, saves and exits."""

    def __init__(self):
        self.signal: int | None = None
        self._old = {}

    def __enter__(self):
        def handler(signum, frame):
            if self.signal is not None and signum == signal.SIGINT:  # second Ctrl-C: stop now
                raise KeyboardInterrupt
            self.signal = signum

        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, handler)
            except ValueError:  # not the main thread: no handlers, training still works
                pass
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def _to_device(targets: Sequence[dict], device: torch.device) -> list[dict]:
    if isinstance(targets, TargetBatch):  # collate's: one copy a field, not one a tensor
        return targets.to(device, non_blocking=True)
    return [{k: v.to(device, non_blocking=True) for k, v in t.items()} for t in targets]


# ----------------------------------------------------------------------------- training


def train(
    config: TrainConfig,
    *,
    resume: str | os.PathLike | None = None,
    model: nn.Module | None = None,
    on_step: Callable[[int, dict], bool | None] | None = None,
) -> TrainResult:
    """Train per ``config``; returns the (unwrapped) model and where the run ended.

    Args:
        resume: a checkpoint of this run to continue from (position, states and RNG).
        model: use this module instead of ``build_model(config.preset, ...)`` (tests, notebooks).
        on_step: called after every optimiser step with (global step, loss terms as floats);
            returning True stops the run as an interruption would (checkpoint, then return).
    """
    dinfo, device = init_distributed(config.device)
    try:
        ckpt = load_checkpoint(resume) if resume is not None else None
        if config.data is None and dinfo.distributed:  # rank 0 generates the default dataset, once
            if dinfo.main:
                ensure_default_dataset(progress=config.progress)
            dist.barrier()
        train_set, test_set, objects = open_datasets(config)
        if config.cache_images:  # before the clock starts: not part of --minutes
            t_fill = time.perf_counter()
            train_set = InMemoryDataset(train_set, workers=config.workers, progress=config.progress and dinfo.main)
            if dinfo.main:  # said even when quiet: the wall time a run spends before its clock starts
                print(
                    f"cached {len(train_set)} training images ({train_set.nbytes / 2**20:.0f} MiB of "
                    f"{train_set.images.dtype}) in {time.perf_counter() - t_fill:.1f} s",
                    file=sys.stderr,
                )
        seed_everything(config.seed)  # identical initial weights on every rank
        if model is None:
            model = build_model(config.preset, num_classes=len(objects), **dict(config.model_overrides))
        init = ckpt.get("init") if ckpt is not None else None  # a resumed run keeps its record
        if ckpt is None and config.init_weights is not None:
            init = load_initial_weights(model, config.init_weights, config.preset, objects.names)
        if dinfo.rank:
            seed_everything(config.seed + 1_000_003 * dinfo.rank)  # but each rank its own dropout
        model.to(device)
        criterion = build_criterion(objects, config.loss_points, config.loss_weights, config.matcher_costs).to(device)
        decay: list[nn.Parameter] = []
        no_decay: list[nn.Parameter] = []
        for name, p in model.named_parameters():
            if p.requires_grad:
                (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
        optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=config.lr,
        )
        amp_dtype = _amp_dtype(config.amp, device)
        scaler = torch.amp.GradScaler("cuda") if amp_dtype == torch.float16 else None

        sampler = EpochSampler(len(train_set), dinfo.world, dinfo.rank, seed=config.seed)
        steps_per_epoch = sampler.per_rank // config.batch_size
        if steps_per_epoch == 0:
            raise ValueError(
                f"the training split has {len(train_set)} images: fewer than batch size "
                f"{config.batch_size} x {dinfo.world} process(es); lower --batch-size"
            )
        total_steps = None
        if config.epochs is not None:
            total_steps = config.epochs * steps_per_epoch
        if config.max_steps is not None:
            total_steps = min(total_steps or config.max_steps, config.max_steps)

        epoch, step_in_epoch, step, elapsed, history = 0, 0, 0, 0.0, []
        code_fingerprint = model_code_fingerprint(model)
        if ckpt is not None:
            warn_if_code_changed(ckpt, model, str(resume))
            load_weights(model, ckpt["model"], f"{resume}", "resume without --set options that change the model")
            optimizer.load_state_dict(ckpt["optimizer"])
            if scaler is not None and "scaler" in ckpt:
                scaler.load_state_dict(ckpt["scaler"])
            epoch, step_in_epoch, step = ckpt["epoch"], ckpt["step_in_epoch"], ckpt["step"]
            elapsed, history = ckpt["elapsed_s"], list(ckpt["history"])
            rngs = ckpt["rng"]
            set_rng_state(rngs[dinfo.rank] if len(rngs) == dinfo.world else rngs[0], device)
            if step_in_epoch >= steps_per_epoch:
                epoch, step_in_epoch = epoch + 1, 0

        ddp_model = model
        if dinfo.distributed:
            ddp_model = nn.parallel.DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None
            )
        ddp_model = compile_model(ddp_model, config.compile)  # the training forward only

        if dinfo.main:
            os.makedirs(config.out, exist_ok=True)
        if ckpt is not None and ckpt.get("world_size", 1) != dinfo.world and dinfo.main:
            print(
                f"warning: {resume} was written by {ckpt.get('world_size')} process(es), resuming with "
                f"{dinfo.world}: the data order of the current epoch changes",
                file=sys.stderr,
            )
        log_path = os.path.join(config.out, "train_log.jsonl")
        ckpt_path = os.path.join(config.out, "last.pt")
        if dinfo.main:
            start_run_folder(config.out, ckpt["step"] if ckpt is not None else None)  # no steps logged twice
            with open(os.path.join(config.out, "config.json"), "w") as f:
                json.dump(config.to_dict(), f, indent=1)

        def progress_fraction() -> float:
            fr = []
            if total_steps:
                fr.append(step / total_steps)
            if config.minutes is not None:
                fr.append(elapsed / (60.0 * config.minutes))
            return max(fr)

        def budget_spent() -> bool:
            return progress_fraction() >= 1.0 or (config.epochs is not None and epoch >= config.epochs)

        def save(reason: str) -> str | None:
            rngs = [rng_state(device)]
            if dinfo.distributed:
                gathered: list[Any] = [None] * dinfo.world  # all_gather_object fills in each rank's dict
                dist.all_gather_object(gathered, rngs[0])
                rngs = [{k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in r.items()} for r in gathered]
            if not dinfo.main:
                return None
            state = {
                "format": CHECKPOINT_FORMAT,
                "reason": reason,
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "epoch": epoch,
                "step_in_epoch": step_in_epoch,
                "step": step,
                "elapsed_s": elapsed,
                "config": config.to_dict(),
                "model_config": {
                    "preset": config.preset,
                    "num_classes": len(objects),
                    "overrides": dict(config.model_overrides),
                },
                "dataset": {
                    "names": list(objects.names),
                    "obj_ids": list(objects.obj_ids),
                    "symmetric": objects.symmetric.tolist(),
                    "diameters": objects.diameters.tolist(),
                    "image_size": list(config.image_size) if config.image_size else None,
                },
                "rng": rngs,
                "history": history,
                "init": init,
                "world_size": dinfo.world,
                "model_code": code_fingerprint,
                "torch_version": str(torch.__version__),
            }
            if scaler is not None:
                state["scaler"] = scaler.state_dict()
            atomic_save(state, ckpt_path)
            return ckpt_path

        def log(record: dict) -> None:
            if dinfo.main:
                with open(log_path, "a") as f:
                    f.write(json.dumps(record) + "\n")

        def on_data_error(e: BOPFormatError) -> BOPFormatError:
            if dinfo.distributed:  # the other ranks wait in a collective: saving would hang
                return e
            save("data error")
            return BOPFormatError(
                f"{e}; saved {ckpt_path} at step {step} (epoch {epoch}, {step_in_epoch}/{steps_per_epoch}): "
                f"fix or replace the file, then continue with --resume {ckpt_path}"
            )

        last_eval_step = [-1]  # shared by all ranks, so they agree on when to evaluate

        def evaluate_now() -> dict:
            result = {}
            last_eval_step[0] = step
            if dinfo.main and test_set is not None:
                ev = evaluate_model(
                    model,
                    test_set,
                    objects,
                    device=device,
                    batch_size=config.batch_size,
                    amp=config.amp,
                    max_images=config.eval_images,
                    progress=config.progress,
                )
                result = {"epoch": epoch, "step": step, **ev.summary()}
                history.append(result)
                log({"eval": result})
                if config.progress:
                    print(
                        f"eval after epoch {epoch}: AUC ADD-S {100 * result['auc_add_s']:.1f}, "
                        f"AUC ADD(-S) {100 * result['auc_add_or_add_s']:.1f}",
                        flush=True,
                    )
                model.train()
            if dinfo.distributed:
                dist.barrier()
            return result

        interrupted = False
        last_saved = None
        with _StopFlag() as stop:
            model.train()
            while not budget_spent() and not interrupted:
                sampler.set_epoch(epoch, step_in_epoch * config.batch_size)
                loader = DataLoader(
                    train_set,
                    batch_size=config.batch_size,
                    sampler=sampler,
                    drop_last=True,
                    num_workers=config.workers,
                    collate_fn=collate,
                    pin_memory=device.type == "cuda",
                    generator=torch.Generator().manual_seed(config.seed * 7919 + epoch),
                    persistent_workers=False,
                )
                bar = tqdm(
                    total=steps_per_epoch,
                    initial=step_in_epoch,
                    desc=f"epoch {epoch}",
                    disable=not (config.progress and dinfo.main),
                    dynamic_ncols=True,
                    leave=False,
                )
                t_mark = time.perf_counter()  # data loading counts towards --minutes, evaluation does not
                for images, K, targets in batches(loader, on_data_error):
                    for group in optimizer.param_groups:
                        group["lr"] = config.lr * learning_rate_factor(
                            step, progress_fraction(), config.warmup_steps, config.min_lr_ratio
                        )
                    images, K = images.to(device, non_blocking=True), K.to(device, non_blocking=True)
                    targets = _to_device(targets, device)
                    with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                        outputs = ddp_model(images, K)
                    outputs = _float_outputs(outputs)
                    terms = criterion(outputs, targets)
                    loss = terms["loss"]
                    if not torch.isfinite(loss):
                        raise FloatingPointError(
                            f"loss is {loss.item()} at step {step} (epoch {epoch}); lower --lr or check the data"
                        )
                    optimizer.zero_grad(set_to_none=True)
                    if scaler is not None:
                        scaler.scale(loss).backward()
                        scaler.unscale_(optimizer)
                    else:
                        loss.backward()
                    if config.clip_grad > 0:
                        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.clip_grad)
                    else:
                        grad_norm = torch.zeros((), device=device)
                    if scaler is not None:
                        scaler.step(optimizer)
                        scaler.update()
                    else:
                        optimizer.step()
                    step += 1
                    step_in_epoch += 1
                    elapsed += synced_seconds(t_mark, device, dinfo)
                    t_mark = time.perf_counter()
                    names = [k for k in terms if not k[-1].isdigit()]  # final layer only, not aux_i
                    numbers = torch.stack([terms[k].detach().float() for k in names] + [grad_norm.float()]).tolist()
                    values = dict(zip(names + ["grad_norm"], numbers))  # one host sync for all
                    values["lr"] = optimizer.param_groups[0]["lr"]
                    bar.update(1)
                    bar.set_postfix({_SHORT.get(k, k): f"{v:.3g}" for k, v in values.items() if k in _SHORT})
                    if step % config.log_every == 0:
                        log({"step": step, "epoch": epoch, "elapsed_s": round(elapsed, 3), **values})
                    asked = on_step is not None and bool(on_step(step, values))
                    want_stop = asked or stop.signal is not None
                    if dinfo.distributed:  # every rank stops at the same step
                        flag = torch.tensor([1.0 if want_stop else 0.0], device=device)
                        dist.all_reduce(flag)
                        want_stop = flag.item() > 0
                    if want_stop:
                        interrupted = True
                        break
                    if budget_spent() or progress_fraction() >= 1.0:
                        break
                bar.close()
                if interrupted:
                    last_saved = save("interrupted")
                    if dinfo.main:
                        name = signal.Signals(stop.signal).name if stop.signal else "stop request"
                        print(
                            f"{name}: saved {ckpt_path} at step {step} (epoch {epoch}, "
                            f"{step_in_epoch}/{steps_per_epoch}); continue with --resume {ckpt_path}",
                            flush=True,
                        )
                    break
                if step_in_epoch >= steps_per_epoch:
                    epoch, step_in_epoch = epoch + 1, 0
                    if epoch % config.eval_every == 0 and not budget_spent():
                        evaluate_now()
                    last_saved = save("epoch")
                if progress_fraction() >= 1.0:
                    break
        if not interrupted:
            if last_eval_step[0] != step:
                evaluate_now()
            last_saved = save("end")
            if dinfo.main and config.progress:
                print(f"done: {step} steps, {epoch} epochs, {elapsed / 60:.1f} min; checkpoint {ckpt_path}", flush=True)
        if dinfo.distributed:
            dist.barrier()  # leave together: no rank tears down while another still talks
        return TrainResult(model, step, epoch, elapsed, interrupted, history, last_saved, init)
    finally:
        if dinfo.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


_SHORT = {
    "loss": "loss",
    "loss_ce": "ce",
    "loss_bbox": "box",
    "loss_giou": "giou",
    "loss_keypoints": "kp",
    "loss_rotation": "rot",
    "loss_translation": "trans",
}


def _float_outputs(outputs):
    """Autocast outputs back to float32 before the loss (the matcher and pose terms want it)."""
    if isinstance(outputs, dict):
        return {k: _float_outputs(v) for k, v in outputs.items()}
    if isinstance(outputs, list):
        return [_float_outputs(v) for v in outputs]
    if isinstance(outputs, torch.Tensor) and outputs.is_floating_point() and outputs.dtype != torch.float32:
        return outputs.float()
    return outputs


# ----------------------------------------------------------------------------- evaluation
