"""What a training run is made of: its settings (``TrainConfig``) and what is built from them —
the datasets, the Hungarian criterion, the data order (``EpochSampler``, ``batches``) and the LR
schedule.

``posehead.engine.train`` runs a recipe; ``posehead.checkpoint`` stores it with the run.
Data order is a pure function of (seed, epoch), so a resumed run sees the same batches.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterator
from typing import Any, cast

import torch
from torch import nn
from torch.utils.data import ConcatDataset, DataLoader, Sampler

from .data import BOPDataset, BOPFormatError, ensure_default_dataset
from .losses import HungarianPoseLoss
from .matcher import HungarianMatcher

__all__ = [
    "MATCHER_COSTS",
    "EpochSampler",
    "TrainConfig",
    "batches",
    "COMPILE_MODES",
    "build_criterion",
    "compile_model",
    "learning_rate_factor",
    "open_datasets",
]


#: ``TrainConfig.compile`` / ``--compile``: ``off`` runs eagerly; the others are ``torch.compile``
#: modes (``reduce-overhead`` adds CUDA graphs on the GPU, where these small models spend their
#: time launching kernels).
COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune")


def compile_model(model: nn.Module, mode: str) -> nn.Module:
    """``model`` itself for ``mode="off"``, else ``torch.compile(model, mode=...)``.

    The compiled wrapper shares the module's parameters; checkpoints and evaluation keep using
    the module itself, so nothing stored depends on the mode."""
    if mode not in COMPILE_MODES:
        raise ValueError(f"compile mode must be one of {', '.join(COMPILE_MODES)}; got {mode!r}")
    if mode == "off":
        return model
    return cast(nn.Module, torch.compile(model, mode=None if mode == "default" else mode))


@dataclasses.dataclass
class TrainConfig:
    """Everything a run depends on. Stored in the checkpoint; ``--resume`` reuses it.

    ``data=None`` uses the embedded default synthetic dataset (generated once, cached).
    ``epochs`` and/or ``minutes`` bound the run; the LR schedule follows whichever ends first
    (step-based for epochs, time-based for minutes).
    ``init_weights`` warm-starts the model from a reference-weights folder or a ``last.pt``
    (:func:`posehead.checkpoint.load_initial_weights`); optimiser, schedule and steps start fresh.
    ``cache_images`` decodes the training split into memory before the first step
    (:class:`posehead.data.memory_cache.InMemoryDataset`): the same batches, bit for bit, without
    reading a file per item; the time it takes is not part of ``minutes``.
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
    compile: str = "off"
    device: str = "auto"
    workers: int = 0
    cache_images: bool = False
    seed: int = 0
    init_weights: str | None = None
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
        if self.compile not in COMPILE_MODES:
            raise ValueError(f"compile must be one of {', '.join(COMPILE_MODES)}; got {self.compile!r}")
        if self.image_size is not None:
            self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["image_size"] = list(self.image_size) if self.image_size else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# ----------------------------------------------------------------------------- data


def open_datasets(config: TrainConfig):
    """(train dataset, test dataset or None, BOPObjects) for ``config``."""
    root = config.data if config.data is not None else ensure_default_dataset(progress=config.progress)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"--data {root}: no such dataset folder")
    splits = config.train_split
    if splits == "auto":
        found = [s for s in ("train_synt", "train_pbr", "train_real", "train") if os.path.isdir(os.path.join(root, s))]
        if not found:
            raise FileNotFoundError(
                f"{root}: no training split found (looked for train_synt, train_pbr, train_real, "
                "train); name one with --train-split"
            )
        splits = found[0]
    kw: dict[str, Any] = dict(image_size=config.image_size, min_visib_fract=config.min_visib_fract)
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
        return iter(order[self.rank : total : self.num_replicas][self.start :])

    def __len__(self) -> int:
        return self.per_rank - self.start


def batches(loader: DataLoader, on_data_error: Callable[[BOPFormatError], BOPFormatError]):
    """``loader``'s batches; a bad file (BOPFormatError) raises what ``on_data_error`` returns
    (``train`` saves the checkpoint there), so a run that meets one can be resumed once it is fixed."""
    batches = iter(loader)
    while True:
        try:
            batch = next(batches)
        except StopIteration:
            return
        except BOPFormatError as e:
            raise on_data_error(e) from e
        yield batch


# ----------------------------------------------------------------------------- loss and schedule


MATCHER_COSTS = ("class", "bbox", "giou")


def build_criterion(
    objects, loss_points: int = 500, weights: dict | None = None, matcher_costs: dict | None = None
) -> nn.Module:
    """The Hungarian pose loss for the dataset's classes (model points sampled from the meshes).

    ``weights`` overrides ``posehead.losses.LossWeights`` fields (e.g. ``{"ce": 2.0}``);
    ``matcher_costs`` overrides the matcher's ``class`` / ``bbox`` / ``giou`` costs (1, 5, 2)."""
    costs = dict(matcher_costs or {})
    unknown = sorted(set(costs) - set(MATCHER_COSTS))
    if unknown:
        raise ValueError(f"unknown matcher costs {unknown}; valid: {', '.join(MATCHER_COSTS)}")
    matcher = None
    if costs:
        defaults = HungarianMatcher()
        matcher = HungarianMatcher(  # checks the values (a finite number >= 0 each)
            costs.get("class", defaults.cost_class),
            costs.get("bbox", defaults.cost_bbox),
            costs.get("giou", defaults.cost_giou),
        )
    return HungarianPoseLoss(
        len(objects),
        objects.model_points(loss_points),
        objects.symmetric,
        matcher=matcher,
        weights=dict(weights) if weights else None,
    )


def learning_rate_factor(step: int, progress: float, warmup_steps: int, min_lr_ratio: float) -> float:
    """Linear warm-up over ``warmup_steps`` steps, then cosine from 1 to ``min_lr_ratio`` as
    ``progress`` (fraction of the budget spent, 0..1) goes from 0 to 1."""
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    p = min(max(progress, 0.0), 1.0)
    return warm * (min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))
