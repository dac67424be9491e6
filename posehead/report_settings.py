"""The settings of a ``posehead report``: what its numbers depend on, and the ``--quick`` preset.

``--quick`` (:data:`QUICK`) measures the four presets at the benchmark configuration
(``posehead.models.BENCHMARK``) on a 2-core CPU in a few minutes: it evaluates the reference
weights (``posehead/weights``) on the benchmark's test split and on a test split rendered from
another seed, and measures parameters, FLOPs and fps on this machine. ``--quick --train``
(:data:`QUICK_TRAIN`) retrains every preset for the same number of optimiser steps instead.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from .models import BENCHMARK, PRESET_ORDER

__all__ = ["QUICK", "QUICK_TRAIN", "ReportSettings", "jsonable"]


#: ``--quick``: the benchmark configuration, the reference weights, CPU measurements.
QUICK: dict[str, Any] = {
    "image_size": BENCHMARK["image_size"],  # the embedded synthetic benchmark's native size: no resizing
    # the dataset decides num_classes; the rest of the benchmark configuration is shared by every preset
    "model_overrides": {k: v for k, v in BENCHMARK.items() if k != "num_classes"},
    "pretrained": True,
    "holdout_seed": 1,
    "fps_batch": 8,
    "fps_seconds": 1.5,
    "threads": 1,  # one thread: on a CPU shared with other jobs, 2 OpenMP threads stall on each other
}

#: ``--quick --train``: retrain every preset for the same number of steps, two at a time (one
#: CPU thread each), on 4000 training images; 11.0 minutes end to end on a 2-core CPU, rendering
#: included (1200 steps leave a margin under 15 for a slow day of a shared VM; CHANGELOG).
QUICK_TRAIN: dict[str, Any] = {
    "pretrained": False,
    "steps_per_model": 1200,
    "train_images": 4000,
    "train_jobs": 2,
    "batch_size": 8,
    "lr": 1e-3,  # about a thousand steps: a high peak rate (clipped at norm 0.1) learns most
    "warmup_steps": 50,
    # At about a thousand steps the class is what is learnt last, and the evaluation takes each
    # object's pose from the top-scoring query of its class: a class head that reads the box
    # readout too (the object's own pixels) took model_b from 8.5-16.1 to 27.4-28.2 AUC ADD-S over
    # three training seeds (CHANGELOG, 2026-12-25). The reference weights were trained without it.
    "model_overrides": {**QUICK["model_overrides"], "readout_class": True},
}


@dataclasses.dataclass
class ReportSettings:
    """Everything the numbers depend on (stored in report.json)."""

    out: str
    data: str | None = None
    presets: tuple[str, ...] = PRESET_ORDER
    operators: tuple[str, ...] = ()
    checkpoints: dict = dataclasses.field(default_factory=dict)
    plugins: bool = True
    quick: bool = False
    image_size: tuple[int, int] | None = None
    model_overrides: dict = dataclasses.field(default_factory=dict)
    minutes_per_model: float | None = None
    steps_per_model: int | None = None
    batch_size: int = 8
    lr: float = 1e-4
    warmup_steps: int = 100
    loss_weights: dict = dataclasses.field(default_factory=dict)  # posehead.losses.LossWeights overrides
    matcher_costs: dict = dataclasses.field(default_factory=dict)  # HungarianMatcher cost overrides
    train_split: str = "auto"
    test_split: str = "test"
    eval_images: int | None = None
    fps_batch: int = 8
    fps_seconds: float = 2.0
    cuda_dtype: str = "bfloat16"
    compile: str = "off"  # torch.compile mode of the training forward and of the CUDA fps figures
    onnxruntime_fps: bool = True  # also time the model exported to ONNX in ONNX Runtime (when installed)
    threads: int | None = None
    device: str = "auto"
    seed: int = 0
    workers: int = 0
    cache_images: bool = False  # decode the training split into memory first (same batches)
    progress: bool = True
    resume: bool = False
    overwrite: bool = False  # replace an earlier report in ``out`` (and its per-model checkpoints)
    pretrained: bool = False
    train_images: int | None = None
    train_seed: int | None = None  # embedded benchmark: render the training split from this seed
    train_jobs: int = 1
    holdout_seed: int | None = None
    export_weights: str | None = None
    weight_storage: str = "float16"  # how export_weights stores them (posehead.models.WEIGHT_STORAGES)
    init_weights: str | None = None  # warm start every trained model from this reference-weights folder
    command: str | None = None  # the command line, for the exported weights' provenance

    def signature(self) -> dict:
        """What a finished model's numbers depend on; --resume reuses a model only if equal."""
        return {
            k: jsonable(getattr(self, k))
            for k in (
                "data",
                "image_size",
                "model_overrides",
                "minutes_per_model",
                "steps_per_model",
                "batch_size",
                "lr",
                "warmup_steps",
                "loss_weights",
                "matcher_costs",
                "train_split",
                "test_split",
                "eval_images",
                "fps_batch",
                "cuda_dtype",
                "threads",
                "device",
                "seed",
                "pretrained",
                "train_images",
                "train_seed",
                "holdout_seed",
                "init_weights",
            )
        }


def jsonable(v: Any) -> Any:
    """``v`` with tuples as lists, keys as strings and non-finite floats as None (strict JSON)."""
    if isinstance(v, (tuple, list)):
        return [jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
