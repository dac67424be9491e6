"""Micro-benchmark of a whole Hugging Face Deformable DETR on the CPU, float32: transformers' own
deformable core and the model routed to attnops (``use_attnops``), one ``benchmark.group`` per
pass. A small model (tiny ResNet, d_model 64, 2 + 2 layers, 20 queries) on one 128x128 image::

    pytest benchmarks/test_bench_hf_deformable.py --benchmark-group-by=group

``python -m benchmarks.hf_deformable`` times a full-size one side by side, with the ratio.
"""

from __future__ import annotations

import contextlib
from typing import Any

import pytest
import torch

pytest.importorskip("transformers")

from attnops.integrations.transformers import use_attnops  # noqa: E402

from .hf_deformable import deformable_detr, model_calls  # noqa: E402

SMALL: dict[str, Any] = dict(backbone="tiny", d_model=64, layers=2, heads=4, points=4, queries=20, ffn=128)
CORES = ["transformers", "attnops"]


@pytest.fixture(autouse=True)
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(min(2, before))
    yield
    torch.set_num_threads(before)


@contextlib.contextmanager
def calls(core: str):
    """``(forward, forward_backward)`` of the small model, routed to attnops while open if asked."""
    model = deformable_detr(**SMALL)
    pixel_values = torch.randn(1, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    with use_attnops(model) if core == "attnops" else contextlib.nullcontext():
        yield model_calls(model, pixel_values)


def label(benchmark, pass_: str, core: str) -> None:
    benchmark.group = f"hf-deformable-detr-{pass_}"
    benchmark.extra_info.update(pass_=pass_, core=core, threads=torch.get_num_threads(), image=(128, 128), **SMALL)


@pytest.mark.parametrize("core", CORES)
def test_forward(benchmark, core):
    label(benchmark, "fwd", core)
    with calls(core) as (forward, _):
        logits, boxes = benchmark(forward)
    assert logits.isfinite().all() and boxes.isfinite().all()


@pytest.mark.parametrize("core", CORES)
def test_forward_backward(benchmark, core):
    label(benchmark, "fwd+bwd", core)
    with calls(core) as (_, forward_backward):
        logits, boxes = benchmark(forward_backward)
    assert logits.isfinite().all() and boxes.isfinite().all()
