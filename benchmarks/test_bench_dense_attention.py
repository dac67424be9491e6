"""Micro-benchmarks of the dense attention families — global, shifted window, early fusion —
``reference`` and ``sdpa`` side by side (one ``benchmark.group`` per family × shape × pass),
at a small shape and at a YCB-V-like shape (640×480 images):

* global: 1200 tokens (stride 16), d_model 256 = 8 heads × 32;
* shifted window: a 60×80 map (stride 8), window 7, shift 3, 8 heads × 32;
* early fusion: 60 object queries over 1200 patches + themselves, 8 heads × 32.

Forward for every case, forward+backward at the YCB-V shape. CPU in float32; CUDA (when
present) in bfloat16, synchronised inside the timed call. Run::

    pytest benchmarks/test_bench_dense_attention.py --benchmark-group-by=group
    pytest benchmarks/test_bench_dense_attention.py --benchmark-max-time=0.5 -k ycbv
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from attnops.early_fusion import early_fusion_attention
from attnops.global_attention import global_attention
from attnops.shifted_window import shifted_window_attention

IMPLS = ["reference", "sdpa"]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
DTYPE = {"cpu": torch.float32, "cuda": torch.bfloat16}

SHAPES = {
    "global": {
        "small": dict(B=2, heads=4, N=100, d=16),
        "ycbv": dict(B=2, heads=8, N=1200, d=32),
    },
    "shifted_window": {
        "small": dict(B=2, heads=4, H=14, W=14, d=16, window=7, shift=3),
        "ycbv": dict(B=2, heads=8, H=60, W=80, d=32, window=7, shift=3),
    },
    "early_fusion": {
        "small": dict(B=2, heads=4, Np=100, No=10, d=16),
        "ycbv": dict(B=2, heads=8, Np=1200, No=60, d=32),
    },
}


def make_case(family: str, s: dict, impl: str, device: str, requires_grad: bool):
    """(call, inputs): ``call()`` runs the family's functional core on fresh random inputs."""
    gen = torch.Generator(device=device).manual_seed(0)

    def rand(*shape: int, scale: float = 1.0) -> torch.Tensor:
        t = torch.randn(*shape, generator=gen, device=device, dtype=DTYPE[device]) * scale
        return t.requires_grad_(requires_grad)

    if family == "global":
        inputs = [rand(s["B"], s["heads"], s["N"], s["d"]) for _ in range(3)]
        mask = torch.rand(s["B"], s["N"], generator=gen, device=device) < 0.1  # some padding
        return (lambda: global_attention(*inputs, mask, impl=impl)), inputs
    if family == "shifted_window":
        inputs = [rand(s["B"], s["heads"], s["H"], s["W"], s["d"]) for _ in range(3)]
        inputs.append(rand(s["heads"], (2 * s["window"] - 1) ** 2, scale=0.02))
        q, k, v, table = inputs
        return (lambda: shifted_window_attention(q, k, v, s["window"], s["shift"], table, impl=impl)), inputs
    if family == "early_fusion":
        q_obj, k_obj, v_obj = (rand(s["B"], s["heads"], s["No"], s["d"]) for _ in range(3))
        k_patch, v_patch = (rand(s["B"], s["heads"], s["Np"], s["d"]) for _ in range(2))
        inputs = [q_obj, k_patch, v_patch, k_obj, v_obj]
        return (lambda: early_fusion_attention(*inputs, impl=impl)), inputs
    raise AssertionError(family)


def synchronised(fn: Callable[[], object], device: str) -> Callable[[], object]:
    if device != "cuda":
        return fn

    def run() -> object:
        out = fn()
        torch.cuda.synchronize()
        return out

    return run


def label(benchmark, family: str, shape: str, pass_: str, device: str, impl: str) -> None:
    benchmark.group = f"{family} {shape} {pass_} {device}-{str(DTYPE[device]).replace('torch.', '')}"
    benchmark.extra_info.update(family=family, shape=shape, pass_=pass_, impl=impl, **SHAPES[family][shape])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("shape", ["small", "ycbv"])
@pytest.mark.parametrize("family", list(SHAPES))
def test_forward(benchmark, family, shape, impl, device):
    label(benchmark, family, shape, "forward", device, impl)
    call, _ = make_case(family, SHAPES[family][shape], impl, device, requires_grad=False)
    with torch.no_grad():
        out = benchmark(synchronised(call, device))
    assert out.isfinite().all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("family", list(SHAPES))
def test_forward_backward(benchmark, family, impl, device):
    label(benchmark, family, "ycbv", "forward+backward", device, impl)
    call, inputs = make_case(family, SHAPES[family]["ycbv"], impl, device, requires_grad=True)
    grad_out = torch.randn_like(call().detach())

    def forward_backward():
        # autograd.grad rather than .backward(): nothing accumulates between rounds
        return torch.autograd.grad(call(), inputs, grad_out)

    grads = benchmark(synchronised(forward_backward, device))
    assert all(g.isfinite().all() for g in grads)
