"""Micro-benchmarks of the deformable attention core on the CPU, float32: ``reference`` and
``torch`` side by side, one ``benchmark.group`` per shape x pass:

* ``small``: two levels (12, 16), (6, 8), 240 queries, 4 heads x 16, 2 points;
* ``ycbv-enc``: a Deformable-DETR encoder layer on a 640x480 image, batch 1: levels
  (60, 80), (30, 40), (15, 20), (8, 10), S = Q = 6380, 8 heads x 32, 4 points.

Locations are encoder-like (around each query's own pixel). Run::

    pytest benchmarks/test_bench_deformable_cpu.py --benchmark-group-by=group
    pytest benchmarks/test_bench_deformable_cpu.py -k small --benchmark-max-time=0.5

``benchmarks/deformable_cpu.py`` prints the same comparison as a table with the ratio.
"""

from __future__ import annotations

import pytest
import torch

from attnops.deformable import ms_deform_attn

IMPLS = ["reference", "torch"]

SHAPES = {
    "small": dict(levels=[(12, 16), (6, 8)], heads=4, head_dim=16, points=2),
    "ycbv-enc": dict(levels=[(60, 80), (30, 40), (15, 20), (8, 10)], heads=8, head_dim=32, points=4),
}


def make_inputs(levels, heads, head_dim, points, seed=0):
    """value, shapes, starts, locations, weights with every token also a query."""
    g = torch.Generator().manual_seed(seed)
    shapes = torch.tensor(levels)
    L, S = len(levels), sum(h * w for h, w in levels)
    centres = torch.cat(
        [
            torch.stack(torch.meshgrid((torch.arange(w) + 0.5) / w, (torch.arange(h) + 0.5) / h, indexing="xy"), -1).view(-1, 2)
            for h, w in levels
        ]
    )
    wh = shapes.flip(-1).float().view(1, 1, 1, L, 1, 2)
    locations = centres.view(1, S, 1, 1, 1, 2) + 2.0 * torch.randn(1, S, heads, L, points, 2, generator=g) / wh
    value = torch.randn(1, S, heads, head_dim, generator=g)
    weights = torch.rand(1, S, heads, L, points, generator=g).softmax(-1)
    starts = torch.cat([torch.zeros(1, dtype=torch.long), (shapes[:, 0] * shapes[:, 1]).cumsum(0)[:-1]])
    return value, shapes, starts, locations, weights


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
    value, shapes, starts, locations, weights = make_inputs(**SHAPES[shape])
    with torch.no_grad():
        out = benchmark(lambda: ms_deform_attn(value, shapes, starts, locations, weights, impl=impl))
    assert out.isfinite().all()


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("shape", list(SHAPES))
def test_forward_backward(benchmark, shape, impl):
    label(benchmark, shape, "fwd+bwd", impl)
    value, shapes, starts, locations, weights = make_inputs(**SHAPES[shape])
    leaves = [t.requires_grad_() for t in (value, locations, weights)]
    grad_out = torch.randn(1, locations.shape[1], value.shape[2] * value.shape[3])

    def forward_backward():
        # autograd.grad rather than .backward(): nothing accumulates between rounds
        out = ms_deform_attn(leaves[0], shapes, starts, leaves[1], leaves[2], impl=impl)
        return torch.autograd.grad(out, leaves, grad_out)

    grads = benchmark(forward_backward)
    assert all(g.isfinite().all() for g in grads)
