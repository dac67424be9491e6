"""The settings of a ``posehead report``: what its numbers depend on, and the ``--quick`` preset.

``--quick`` is the small setting that runs all four presets end to end in about 12 minutes on
a 2-core CPU (see :data:`QUICK`); its numbers show the tooling works and how the operators
compare in cost, not what the models reach with a real training budget.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from .models import PRESET_ORDER

__all__ = ["QUICK", "ReportSettings", "jsonable"]


#: ``--quick``: small enough for four models in under 15 minutes on a shared 2-core CPU.
QUICK: dict[str, Any] = {
    "image_size": (96, 128),  # the embedded synthetic benchmark's native size: no resizing
    "model_overrides": dict(d_model=64, n_heads=4, ffn_dim=128, encoder_layers=2, decoder_layers=2,
                            num_objects=10, stem_channels=16, dropout=0.0),
    "minutes_per_model": 2.25,
    "batch_size": 8,
    "lr": 1e-3,  # a few hundred steps: a high peak rate (clipped at norm 0.1) learns most
    "warmup_steps": 50,
    "eval_images": 60,
    "fps_batch": 8,
    "fps_seconds": 1.5,
    "threads": 1,  # one thread: on a CPU shared with other jobs, 2 OpenMP threads stall on each other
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
    train_split: str = "auto"
    test_split: str = "test"
    eval_images: int | None = None
    fps_batch: int = 8
    fps_seconds: float = 2.0
    cuda_dtype: str = "bfloat16"
    threads: int | None = None
    device: str = "auto"
    seed: int = 0
    workers: int = 0
    progress: bool = True
    resume: bool = False

    def signature(self) -> dict:
        """What a finished model's numbers depend on; --resume reuses a model only if equal."""
        return {k: jsonable(getattr(self, k)) for k in (
            "data", "image_size", "model_overrides", "minutes_per_model", "steps_per_model", "batch_size",
            "lr", "warmup_steps", "train_split", "test_split", "eval_images", "fps_batch", "cuda_dtype",
            "threads", "device", "seed")}


def jsonable(v: Any) -> Any:
    """``v`` with tuples as lists, keys as strings and non-finite floats as None (strict JSON)."""
    if isinstance(v, (tuple, list)):
        return [jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
