"""Micro-benchmarks of the deformable attention core on the CPU, float32: ``reference`` and
``torch`` side by side, one ``benchmark.group`` per shape x pass:

* ``small``: two levels (12, 16), (6, 8), 240 queries, 4 heads x 16, 2 points;
* ``ycbv-enc``: a Deformable-DETR encoder layer on a 640x480 image, batch 1: levels
  (60, 80), (30, 40), (15, 20), (8, 10), S = Q = 6380, 8 heads x 32, 4 points.

Locations are encoder-like (around each query's own pixel). Run::

    pytest benchmarks/test_bench_deformable_cpu.py --benchmark-group-by=group
    pytest benchmarks/test_bench_deformable_cpu.py -k small --benchmark-max-time=0.5

``python -m benchmarks.deformable_cpu`` prints the same comparison as a table with the ratio.
"""

from __future__ import annotations

import pytest
import torch

from .common import YCBV_LEVELS, deformable_calls, encoder_inputs

IMPLS = ["reference", "torch"]

SHAPES = {
    "small": dict(levels=[(12, 16), (6, 8)], heads=4, head_dim=16, points=2),
    "ycbv-enc": dict(levels=YCBV_LEVELS, heads=8, head_dim=32, points=4),
}


@pytest.fixture(autouse=True)
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(min(2, before))
    yield
    torch.set_num_threads(before)


def label(benchmark, shape: str, pass_: str, impl: str) -> None:
    benchmark.group = f"deformable-{shape}-{pass_}"
    benchmark.extra_info.update(shape=shape, pass_=pass_, impl=impl, threads=torch.get_num_threads(), **SHAPES[shape])


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("shape", list(SHAPES))
def test_forward(benchmark, shape, impl):
    label(benchmark, shape, "fwd", impl)
    forward, _ = deformable_calls(*encoder_inputs(**SHAPES[shape]), impl)
    out = benchmark(forward)
    assert out.isfinite().all()


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("shape", list(SHAPES))
def test_forward_backward(benchmark, shape, impl):
    label(benchmark, shape, "fwd+bwd", impl)
    _, forward_backward = deformable_calls(*encoder_inputs(**SHAPES[shape]), impl)
    grads = benchmark(forward_backward)
    assert len(grads) == 3 and all(g.isfinite().all() for g in grads)
