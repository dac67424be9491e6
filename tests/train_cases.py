"""What the training tests share: a tiny model, a tiny dataset and a ``TrainConfig`` for it."""

from __future__ import annotations

import json

from posehead.data import SynthConfig, generate_dataset
from posehead.recipe import TrainConfig

# A model small enough for a few CPU steps a second; dropout on, to test the RNG restore.
TINY_MODEL = dict(
    d_model=32, n_heads=2, ffn_dim=64, encoder_layers=1, decoder_layers=2, num_objects=6, stem_channels=8, dropout=0.1
)


def tiny_dataset(folder) -> str:
    """8 training and 2 test images of 48x64 in ``folder / "ds"``; returns its path."""
    cfg = SynthConfig(train_images=8, test_images=2, size=(48, 64), seed=5, objects_per_image=(2, 4))
    return generate_dataset(folder / "ds", cfg, workers=1, progress=False)


def tiny_config(data, out, model=TINY_MODEL, **kw) -> TrainConfig:
    """A CPU ``TrainConfig`` of the baseline at ``model`` size on ``data``; ``kw`` overrides fields."""
    base = dict(
        out=str(out),
        data=data,
        preset="baseline",
        model_overrides=dict(model),
        batch_size=2,
        lr=1e-3,
        warmup_steps=2,
        progress=False,
        eval_every=100,
        log_every=1,
        device="cpu",
    )
    base.update(kw)
    return TrainConfig(**base)


def train_args(data, out, model=TINY_MODEL, *extra: str) -> list[str]:
    """``posehead train`` arguments of a quiet baseline run at ``model`` size, batch 2, plus ``extra``."""
    sets = [a for k, v in model.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    return ["train", "--data", str(data), "--preset", "baseline", "--out", str(out), "--batch-size", "2", "--quiet",
            *sets, *extra]  # fmt: skip
