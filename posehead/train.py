"""Training: ``posehead train`` — AdamW, warm-up + cosine, clipping, AMP, DDP, exact resume.

One process (``posehead train ...``) or several through torchrun
(``torchrun --nproc-per-node 2 -m posehead train ...``: NCCL on GPUs, gloo on CPU). Rank 0
alone logs, evaluates and writes checkpoints.

Checkpoints (``OUT/last.pt``, written every epoch, at the end, and on Ctrl-C/SIGTERM — the step
in flight finishes first; a second Ctrl-C stops at once, unsaved) hold only
tensors and primitive containers, so they load with ``torch.load(weights_only=True)``: model,
optimiser, AMP scaler, position (epoch, step in epoch, global step, elapsed seconds), the
configuration, the dataset's classes, and every rank's RNG states (torch, CUDA, numpy, python).
Data order is a pure function of (seed, epoch), so ``--resume`` continues exactly where the
interrupted run stopped: same batches, same dropout, same parameters, bit for bit on CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import inspect
import json
import math
import os
import random
import signal
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import ConcatDataset, DataLoader, Sampler

CHECKPOINT_FORMAT = "posehead-checkpoint-v1"

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "EpochSampler",
    "TrainConfig",
    "TrainResult",
    "build_criterion",
    "build_model_from_checkpoint",
    "learning_rate_factor",
    "load_checkpoint",
    "model_code_fingerprint",
    "open_datasets",
    "train",
]


class CheckpointError(ValueError):
    """A file that is not a readable posehead checkpoint; the message names the file."""


@dataclasses.dataclass
class TrainConfig:
    """Everything a run depends on. Stored in the checkpoint; ``--resume`` reuses it.

    ``data=None`` uses the embedded default synthetic dataset (generated once, cached).
    ``epochs`` and/or ``minutes`` bound the run; the LR schedule follows whichever ends first
    (step-based for epochs, time-based for minutes).
    """

    out: str
    data: str | None = None
    preset: str = "model_b"
    model_overrides: dict = dataclasses.field(default_factory=dict)
    loss_weights: dict = dataclasses.field(default_factory=dict)
    matcher_costs: dict = dataclasses.field(default_factory=dict)
    train_split: str = "auto"
    test_split: str = "test"
    image_size: tuple[int, int] | None = None
    min_visib_fract: float = 0.1
    epochs: int | None = None
    minutes: float | None = None
    max_steps: int | None = None
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_lr_ratio: float = 0.01
    clip_grad: float = 0.1
    amp: str = "auto"
    device: str = "auto"
    workers: int = 0
    seed: int = 0
    eval_every: int = 1
    eval_images: int | None = None
    loss_points: int = 500
    log_every: int = 10
    progress: bool = True

    def __post_init__(self):
        if self.epochs is None and self.minutes is None and self.max_steps is None:
            raise ValueError("give a budget: epochs, minutes or max_steps (e.g. --epochs 20 or --minutes 15)")
        for name in ("epochs", "max_steps", "batch_size", "eval_every", "loss_points", "log_every"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v <= 0):
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        for name in ("minutes", "lr"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be positive, got {v!r}")
        if self.weight_decay < 0 or self.warmup_steps < 0 or self.clip_grad < 0 or self.workers < 0:
            raise ValueError("weight_decay, warmup_steps, clip_grad and workers must be >= 0")
        if self.amp not in ("auto", "bf16", "fp16", "off"):
            raise ValueError(f"amp must be one of auto, bf16, fp16, off; got {self.amp!r}")
        if self.image_size is not None:
            self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["image_size"] = list(self.image_size) if self.image_size else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclasses.dataclass
class TrainResult:
    model: nn.Module
    step: int
    epoch: int
    elapsed_s: float
    interrupted: bool
    history: list
    checkpoint: str | None


# ----------------------------------------------------------------------------- data


def open_datasets(config: TrainConfig):
    """(train dataset, test dataset or None, BOPObjects) for ``config``."""
    from .data import BOPDataset, ensure_default_dataset

    root = config.data if config.data is not None else ensure_default_dataset(progress=config.progress)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"--data {root}: no such dataset folder")
    splits = config.train_split
    if splits == "auto":
        found = [s for s in ("train_synt", "train_pbr", "train_real", "train") if os.path.isdir(os.path.join(root, s))]
        if not found:
            raise FileNotFoundError(f"{root}: no training split found (looked for train_synt, train_pbr, train_real, "
                                    "train); name one with --train-split")
        splits = found[0]
    kw = dict(image_size=config.image_size, min_visib_fract=config.min_visib_fract)
    parts = [BOPDataset(root, s, skip_empty=True, **kw) for s in splits.split(",")]
    for p in parts[1:]:
        if p.objects.names != parts[0].objects.names:
            raise ValueError(f"splits {splits} have different objects")
    train_set = parts[0] if len(parts) == 1 else ConcatDataset(parts)
    test_set = None
    if config.test_split and os.path.isdir(os.path.join(root, config.test_split)):
        test_set = BOPDataset(root, config.test_split, **kw)
    return train_set, test_set, parts[0].objects


class EpochSampler(Sampler[int]):
    """Shuffled indices that depend only on (seed, epoch), split over ``num_replicas`` ranks
    like ``DistributedSampler`` (padded by repetition), and able to start mid-epoch."""

    def __init__(self, size: int, num_replicas: int = 1, rank: int = 0, seed: int = 0, shuffle: bool = True):
        self.size, self.num_replicas, self.rank, self.seed, self.shuffle = size, num_replicas, rank, seed, shuffle
        self.per_rank = math.ceil(size / num_replicas)
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Yield epoch ``epoch``'s indices from position ``start`` (in samples) of this rank's share."""
        self.epoch, self.start = epoch, start

    def __iter__(self) -> Iterator[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
            order = torch.randperm(self.size, generator=g).tolist()
        else:
            order = list(range(self.size))
        total = self.per_rank * self.num_replicas
        order = (order * math.ceil(total / max(self.size, 1)))[:total]
        return iter(order[self.rank:total:self.num_replicas][self.start:])

    def __len__(self) -> int:
        return self.per_rank - self.start


# ----------------------------------------------------------------------------- model and loss


def build_model(preset: str, num_classes: int, overrides: dict) -> nn.Module:
    import posehead

    return posehead.build_model(preset, num_classes=num_classes, **overrides)


MATCHER_COSTS = ("class", "bbox", "giou")


def build_criterion(objects, loss_points: int = 500, weights: dict | None = None,
                    matcher_costs: dict | None = None) -> nn.Module:
    """The Hungarian pose loss for the dataset's classes (model points sampled from the meshes).

    ``weights`` overrides ``posehead.losses.LossWeights`` fields (e.g. ``{"ce": 2.0}``);
    ``matcher_costs`` overrides the matcher's ``class`` / ``bbox`` / ``giou`` costs (1, 5, 2)."""
    from .losses import HungarianPoseLoss
    from .matcher import HungarianMatcher

    costs = dict(matcher_costs or {})
    unknown = sorted(set(costs) - set(MATCHER_COSTS))
    if unknown:
        raise ValueError(f"unknown matcher costs {unknown}; valid: {', '.join(MATCHER_COSTS)}")
    matcher = None
    if costs:
        defaults = HungarianMatcher()
        matcher = HungarianMatcher(float(costs.get("class", defaults.cost_class)),
                                   float(costs.get("bbox", defaults.cost_bbox)),
                                   float(costs.get("giou", defaults.cost_giou)))
    return HungarianPoseLoss(len(objects), objects.model_points(loss_points), objects.symmetric,
                             matcher=matcher, weights=dict(weights) if weights else None)


def learning_rate_factor(step: int, progress: float, warmup_steps: int, min_lr_ratio: float) -> float:
    """Linear warm-up over ``warmup_steps`` steps, then cosine from 1 to ``min_lr_ratio`` as
    ``progress`` (fraction of the budget spent, 0..1) goes from 0 to 1."""
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    p = min(max(progress, 0.0), 1.0)
    return warm * (min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


# ----------------------------------------------------------------------------- RNG state as tensors


def _rng_state(device: torch.device) -> dict:
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]), "numpy_has_gauss": int(np_state[3]), "numpy_gauss": float(np_state[4]),
        "python": torch.tensor(py_internal, dtype=torch.int64), "python_version": int(py_version),
        "python_gauss": py_gauss,
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_has_gauss"], state["numpy_gauss"]))
    random.setstate((state["python_version"], tuple(state["python"].tolist()), state["python_gauss"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ----------------------------------------------------------------------------- checkpoints


def load_checkpoint(path: str | os.PathLike) -> dict:
    """A checkpoint written by ``train`` (``weights_only=True``: tensors and primitives only)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: checkpoint file missing")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated file, pickle with arbitrary objects, not a torch file
        raise CheckpointError(f"{path}: cannot load as a weights-only torch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a posehead checkpoint (no format={CHECKPOINT_FORMAT!r} entry)")
    return ckpt


def model_code_fingerprint(model: nn.Module) -> str:
    """A short hash of the source the model runs: the files of its posehead/attnops module
    classes plus the whole attnops package (the kernels). Same weights + other code = other
    outputs, so checkpoints record it and loading warns when it changed."""
    import attnops

    files = set()
    for m in model.modules():
        if type(m).__module__.split(".")[0] in ("posehead", "attnops"):
            files.add(inspect.getsourcefile(type(m)))
    root = os.path.dirname(attnops.__file__)
    for dirpath, _, names in os.walk(root):
        files.update(os.path.join(dirpath, n) for n in names if n.endswith(".py"))
    h = hashlib.sha256()
    for f in sorted(x for x in files if x):
        h.update(os.path.basename(f).encode())
        with open(f, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:16]


def _warn_if_code_changed(ckpt: dict, model: nn.Module, what: str) -> None:
    saved = ckpt.get("model_code")
    if saved and saved != model_code_fingerprint(model):
        warnings.warn(f"{what}: the model code changed since this checkpoint was written (fingerprint {saved} -> "
                      f"{model_code_fingerprint(model)}); the same weights may now give different outputs",
                      stacklevel=3)


def build_model_from_checkpoint(ckpt: dict) -> nn.Module:
    """The model of a checkpoint, weights loaded, in eval mode, on the CPU. Warns when the model
    code differs from the code that wrote the checkpoint."""
    mc = ckpt["model_config"]
    model = build_model(mc["preset"], mc["num_classes"], dict(mc["overrides"]))
    model.load_state_dict(ckpt["model"])
    _warn_if_code_changed(ckpt, model, "checkpoint")
    return model.eval()


def _atomic_save(obj: dict, path: str) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- distributed


@dataclasses.dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialised_here: bool = False
    #: launched by torchrun (a process group exists, DDP wraps the model), even with one process
    distributed: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_arg: str) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    info = _Dist()
    use_cuda = torch.cuda.is_available() and device_arg in ("auto", "cuda") or device_arg.startswith("cuda")
    # torchrun sets RANK and MASTER_ADDR: use a process group and DDP even for one process
    # (``--nproc_per_node=1`` then runs the same NCCL/gloo code path as N processes)
    if world > 1 or ("RANK" in os.environ and "MASTER_ADDR" in os.environ):
        info = _Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")), distributed=True)
        if not dist.is_initialized():
            backend = "nccl" if use_cuda else "gloo"
            if use_cuda:
                torch.cuda.set_device(info.local_rank)
            # A finite collective timeout turns a desynchronised rank into an error, not a hang.
            timeout = float(os.environ.get("POSEHEAD_DIST_TIMEOUT_S", "1800"))
            dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout))
            info.initialised_here = True
            if info.main:
                print(f"distributed: {dist.get_backend()} backend, {world} process(es)", file=sys.stderr, flush=True)
        device = torch.device("cuda", info.local_rank) if use_cuda else torch.device("cpu")
    elif device_arg == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(device_arg)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"--device {device_arg}: CUDA is not available here (torch {torch.__version__})")
    return info, device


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
    return [{k: v.to(device, non_blocking=True) for k, v in t.items()} for t in targets]


# ----------------------------------------------------------------------------- the loop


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
    from .evaluate import evaluate_model

    dinfo, device = _init_distributed(config.device)
    try:
        ckpt = load_checkpoint(resume) if resume is not None else None
        if config.data is None and dinfo.distributed:  # rank 0 generates the default dataset, once
            if dinfo.main:
                from .data import ensure_default_dataset

                ensure_default_dataset(progress=config.progress)
            dist.barrier()
        train_set, test_set, objects = open_datasets(config)
        _seed_everything(config.seed)  # identical initial weights on every rank
        if model is None:
            model = build_model(config.preset, len(objects), dict(config.model_overrides))
        if dinfo.rank:
            _seed_everything(config.seed + 1_000_003 * dinfo.rank)  # but each rank its own dropout
        model.to(device)
        criterion = build_criterion(objects, config.loss_points, config.loss_weights, config.matcher_costs).to(device)
        decay, no_decay = [], []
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
            raise ValueError(f"the training split has {len(train_set)} images: fewer than batch size "
                             f"{config.batch_size} x {dinfo.world} process(es); lower --batch-size")
        total_steps = None
        if config.epochs is not None:
            total_steps = config.epochs * steps_per_epoch
        if config.max_steps is not None:
            total_steps = min(total_steps or config.max_steps, config.max_steps)

        epoch, step_in_epoch, step, elapsed, history = 0, 0, 0, 0.0, []
        code_fingerprint = model_code_fingerprint(model)
        if ckpt is not None:
            _warn_if_code_changed(ckpt, model, str(resume))
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            if scaler is not None and "scaler" in ckpt:
                scaler.load_state_dict(ckpt["scaler"])
            epoch, step_in_epoch, step = ckpt["epoch"], ckpt["step_in_epoch"], ckpt["step"]
            elapsed, history = ckpt["elapsed_s"], list(ckpt["history"])
            rngs = ckpt["rng"]
            _set_rng_state(rngs[dinfo.rank] if len(rngs) == dinfo.world else rngs[0], device)
            if step_in_epoch >= steps_per_epoch:
                epoch, step_in_epoch = epoch + 1, 0

        ddp_model = model
        if dinfo.distributed:
            ddp_model = nn.parallel.DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None)

        if dinfo.main:
            os.makedirs(config.out, exist_ok=True)
        if ckpt is not None and ckpt.get("world_size", 1) != dinfo.world and dinfo.main:
            print(f"warning: {resume} was written by {ckpt.get('world_size')} process(es), resuming with "
                  f"{dinfo.world}: the data order of the current epoch changes", file=sys.stderr)
        log_path = os.path.join(config.out, "train_log.jsonl")
        ckpt_path = os.path.join(config.out, "last.pt")
        if dinfo.main:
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
            rngs = [_rng_state(device)]
            if dinfo.distributed:
                gathered = [None] * dinfo.world
                dist.all_gather_object(gathered, rngs[0])
                rngs = [{k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in r.items()} for r in gathered]
            if not dinfo.main:
                return None
            state = {
                "format": CHECKPOINT_FORMAT, "reason": reason,
                "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "epoch": epoch, "step_in_epoch": step_in_epoch, "step": step, "elapsed_s": elapsed,
                "config": config.to_dict(),
                "model_config": {"preset": config.preset, "num_classes": len(objects),
                                 "overrides": dict(config.model_overrides)},
                "dataset": {"names": list(objects.names), "obj_ids": list(objects.obj_ids),
                            "symmetric": objects.symmetric.tolist(), "diameters": objects.diameters.tolist(),
                            "image_size": list(config.image_size) if config.image_size else None},
                "rng": rngs, "history": history, "world_size": dinfo.world, "model_code": code_fingerprint,
                "torch_version": str(torch.__version__),
            }
            if scaler is not None:
                state["scaler"] = scaler.state_dict()
            _atomic_save(state, ckpt_path)
            return ckpt_path

        def log(record: dict) -> None:
            if dinfo.main:
                with open(log_path, "a") as f:
                    f.write(json.dumps(record) + "\n")

        last_eval_step = [-1]  # shared by all ranks, so they agree on when to evaluate

        def evaluate_now() -> dict:
            result = {}
            last_eval_step[0] = step
            if dinfo.main and test_set is not None:
                ev = evaluate_model(model, test_set, objects, device=device, batch_size=config.batch_size,
                                    amp=config.amp, max_images=config.eval_images, progress=config.progress)
                result = {"epoch": epoch, "step": step, **ev.summary()}
                history.append(result)
                log({"eval": result})
                if config.progress:
                    print(f"eval after epoch {epoch}: AUC ADD-S {100 * result['auc_add_s']:.1f}, "
                          f"AUC ADD(-S) {100 * result['auc_add_or_add_s']:.1f}", flush=True)
                model.train()
            if dinfo.distributed:
                dist.barrier()
            return result

        from tqdm import tqdm

        interrupted = False
        last_saved = None
        with _StopFlag() as stop:
            model.train()
            while not budget_spent() and not interrupted:
                sampler.set_epoch(epoch, step_in_epoch * config.batch_size)
                loader = DataLoader(
                    train_set, batch_size=config.batch_size, sampler=sampler, drop_last=True,
                    num_workers=config.workers, collate_fn=_collate, pin_memory=device.type == "cuda",
                    generator=torch.Generator().manual_seed(config.seed * 7919 + epoch),
                    persistent_workers=False,
                )
                bar = tqdm(total=steps_per_epoch, initial=step_in_epoch, desc=f"epoch {epoch}",
                           disable=not (config.progress and dinfo.main), dynamic_ncols=True, leave=False)
                t_mark = time.perf_counter()  # data loading counts towards --minutes, evaluation does not
                for images, K, targets in loader:
                    for group in optimizer.param_groups:
                        group["lr"] = config.lr * learning_rate_factor(step, progress_fraction(), config.warmup_steps,
                                                                        config.min_lr_ratio)
                    images, K = images.to(device, non_blocking=True), K.to(device, non_blocking=True)
                    targets = _to_device(targets, device)
                    with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                        outputs = ddp_model(images, K)
                    outputs = _float_outputs(outputs)
                    terms = criterion(outputs, targets)
                    loss = terms["loss"]
                    if not torch.isfinite(loss):
                        raise FloatingPointError(f"loss is {loss.item()} at step {step} (epoch {epoch}); "
                                                 "lower --lr or check the data")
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
                    elapsed += _synced_seconds(t_mark, device, dinfo)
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
                        print(f"{name}: saved {ckpt_path} at step {step} (epoch {epoch}, "
                              f"{step_in_epoch}/{steps_per_epoch}); continue with --resume {ckpt_path}", flush=True)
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
        return TrainResult(model, step, epoch, elapsed, interrupted, history, last_saved)
    finally:
        if dinfo.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


_SHORT = {"loss": "loss", "loss_ce": "ce", "loss_bbox": "box", "loss_giou": "giou", "loss_keypoints": "kp",
          "loss_rotation": "rot", "loss_translation": "trans"}


def _collate(batch):
    from .data import collate

    return collate(batch)


def _float_outputs(outputs):
    """Autocast outputs back to float32 before the loss (the matcher and pose terms want it)."""
    if isinstance(outputs, dict):
        return {k: _float_outputs(v) for k, v in outputs.items()}
    if isinstance(outputs, list):
        return [_float_outputs(v) for v in outputs]
    if isinstance(outputs, torch.Tensor) and outputs.is_floating_point() and outputs.dtype != torch.float32:
        return outputs.float()
    return outputs


def _synced_seconds(t0: float, device: torch.device, dinfo: _Dist) -> float:
    """Wall seconds since ``t0``, identical on every rank (so time budgets stop all ranks together)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    dt = time.perf_counter() - t0
    if dinfo.distributed:
        t = torch.tensor([dt], dtype=torch.float64, device=device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        dt = float(t.item())
    return dt


# ----------------------------------------------------------------------------- CLI


def _parse_override(text: str) -> tuple[str, object]:
    from .cli import split_key_value

    key, value = split_key_value(text, "--set takes KEY=VALUE (e.g. --set d_model=64)")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value  # a bare string, e.g. impl=reference
    return key, parsed


def add_subparser(subparsers) -> None:
    from .cli import parse_size, positive_float, positive_int

    p = subparsers.add_parser(
        "train",
        help="train a pose model on a BOP-format dataset (DDP via torchrun)",
        description="Train with AdamW, linear warm-up + cosine decay, gradient clipping and (on GPU) bf16 "
        "autocast. Checkpoints OUT/last.pt every epoch and on Ctrl-C/SIGTERM; --resume continues exactly. "
        "Several processes: torchrun --nproc-per-node N -m posehead train ...",
    )
    p.add_argument("--data", default=None,
                   help="BOP dataset folder (models/, train_*/, test/); default: the embedded synthetic "
                   "dataset, generated on first use under $POSEHEAD_DATA or ~/.cache/posehead")
    p.add_argument("--preset", default=None, help="model preset of posehead.build_model: baseline, model_a, "
                   "model_b (default), model_c")
    p.add_argument("--set", dest="overrides", type=_parse_override, action="append", default=[],
                   metavar="KEY=VALUE", help="model override passed to build_model, VALUE as JSON "
                   "(repeatable: --set d_model=64 --set num_decoder_layers=2)")
    p.add_argument("--loss-weight", dest="loss_weights", type=_parse_override, action="append", default=[],
                   metavar="NAME=VALUE", help="loss weight override, NAME a posehead.losses.LossWeights field "
                   "(ce, bbox, giou, keypoints, cross_ratio, rotation, translation), e.g. --loss-weight ce=2")
    p.add_argument("--matcher-cost", dest="matcher_costs", type=_parse_override, action="append", default=[],
                   metavar="NAME=VALUE", help="Hungarian matching cost override: class (default 1), bbox (5), "
                   "giou (2), e.g. --matcher-cost class=5")
    p.add_argument("--out", required=True, help="output folder: last.pt, train_log.jsonl, config.json")
    budget = p.add_argument_group("budget (at least one; the run ends at the first reached)")
    budget.add_argument("--epochs", type=positive_int, default=None, help="number of passes over the training split")
    budget.add_argument("--minutes", type=positive_float, default=None,
                        help="wall-clock training minutes (evaluation excluded); the LR schedule follows time")
    budget.add_argument("--max-steps", type=positive_int, default=None, help="optimiser steps")
    p.add_argument("--resume", default=None, metavar="CKPT",
                   help="continue the run of this checkpoint (its settings are reused; budget options given "
                   "here replace its budget)")
    p.add_argument("--batch-size", type=positive_int, default=None, help="images per step per process (default 8)")
    p.add_argument("--lr", type=positive_float, default=None, help="peak AdamW learning rate (default 1e-4)")
    p.add_argument("--weight-decay", type=float, default=None, help="AdamW weight decay (default 1e-4)")
    p.add_argument("--warmup-steps", type=int, default=None, help="linear warm-up steps (default 100)")
    p.add_argument("--clip-grad", type=float, default=None, help="gradient max-norm, 0 = off (default 0.1)")
    p.add_argument("--amp", choices=("auto", "bf16", "fp16", "off"), default=None,
                   help="autocast on GPU: auto = bf16 (default); CPU always runs float32")
    p.add_argument("--device", default=None, help="auto (default: cuda if available), cpu, cuda, cuda:1")
    p.add_argument("--workers", type=int, default=None, help="data loader processes (default 0 = in-process)")
    p.add_argument("--seed", type=int, default=None, help="seed of initial weights and data order (default 0)")
    p.add_argument("--image-size", type=parse_size, default=None, help="resize images to HEIGHTxWIDTH")
    p.add_argument("--train-split", default=None,
                   help="training split folder(s), comma-separated (default: the first of train_synt, "
                   "train_pbr, train_real, train)")
    p.add_argument("--test-split", default=None, help="split evaluated during training (default test)")
    p.add_argument("--eval-every", type=positive_int, default=None, help="evaluate every N epochs (default 1)")
    p.add_argument("--eval-images", type=positive_int, default=None,
                   help="evaluate on the first N test images only (default all; under DDP rank 0 evaluates "
                   "while the others wait, so keep it short for large test sets)")
    p.add_argument("--min-visib-fract", type=float, default=None,
                   help="ignore instances less visible than this (default 0.1)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_train)


_CLI_FIELDS = ("data", "preset", "epochs", "minutes", "max_steps", "batch_size", "lr", "weight_decay", "warmup_steps",
               "clip_grad", "amp", "device", "workers", "seed", "image_size", "train_split", "test_split",
               "eval_every", "eval_images", "min_visib_fract")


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
        base = {**given, "out": args.out, "model_overrides": dict(args.overrides),
                "loss_weights": dict(args.loss_weights), "matcher_costs": dict(args.matcher_costs)}
    base["progress"] = not args.quiet
    return TrainConfig.from_dict(base)


def _run_train(args: argparse.Namespace) -> int:
    from .data import BOPFormatError

    try:
        config = config_from_args(args)
        result = train(config, resume=args.resume)
    except (ValueError, FileNotFoundError, BOPFormatError) as e:
        print(f"posehead train: error: {e}", file=sys.stderr)
        return 2
    return 130 if result.interrupted else 0
