"""attnops.triton_launch.CachedKernel on a CUDA GPU (skipped without one): the four launch sites
(shifted-window and deformable, forward and backward) write through the cached runner what a
plain ``kernel[grid]`` launch writes, for new data of a cached signature and for a new shape.

Run: ``python -m pytest tests/gpu -q``.
"""

from __future__ import annotations

import pytest
import torch

pytestmark = pytest.mark.gpu  # skipped without a CUDA device (tests/conftest.py)

if torch.cuda.is_available():
    pytest.importorskip("triton")

import attnops  # noqa: E402
from attnops.triton_launch import cached_launches  # noqa: E402


def _swin_step(seed, shape, dtype):
    B, heads, H, W, d, w, s = shape
    gen = torch.Generator(device="cuda").manual_seed(seed)
    q, k, v = (torch.randn(B, heads, H, W, d, generator=gen, device="cuda").to(dtype) for _ in range(3))
    table = (0.02 * torch.randn(heads, (2 * w - 1) ** 2, generator=gen, device="cuda")).to(dtype)
    leaves = [t.requires_grad_() for t in (q, k, v, table)]
    out = attnops.shifted_window_attention(*leaves[:3], w, s, leaves[3], impl="triton")
    grad = torch.randn(out.shape, generator=gen, device="cuda").to(dtype)
    return (out.detach(), *torch.autograd.grad(out, leaves, grad))


def _deform_step(seed, B, Q):
    levels = [(12, 16), (6, 8), (3, 4)]
    M, D, P = 4, 16, 4
    gen = torch.Generator(device="cuda").manual_seed(seed)
    S = sum(h * w for h, w in levels)
    value = torch.randn(B, S, M, D, generator=gen, device="cuda")
    loc = torch.rand(B, Q, M, len(levels), P, 2, generator=gen, device="cuda") * 1.2 - 0.1
    attn = torch.randn(B, Q, M, len(levels) * P, generator=gen, device="cuda").softmax(-1).view(B, Q, M, -1, P)
    leaves = [t.requires_grad_() for t in (value, loc, attn)]
    out = attnops.ms_deform_attn(leaves[0], levels, None, leaves[1], leaves[2], impl="triton")
    grad = torch.randn(out.shape, generator=gen, device="cuda")
    return (out.detach(), *torch.autograd.grad(out, leaves, grad))


def _launch_sites():
    from attnops.deformable import triton_backward as db
    from attnops.deformable import triton_forward as df
    from attnops.shifted_window import triton_backward as sb
    from attnops.shifted_window import triton_forward as sf

    return {
        "swin fwd": sf._swin_attn_fwd_launch,
        "swin bwd": sb._swin_attn_bwd_launch,
        "deform fwd": df._ms_deform_attn_fwd_launch,
        "deform bwd": db._ms_deform_attn_bwd_launch,
    }


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_shifted_window_cached_launches_equal_plain_ones_bitwise(dtype):
    for shape in ((2, 3, 14, 21, 32, 7, 3), (1, 2, 9, 13, 16, 7, 0)):
        for seed in (0, 1, 2):  # seed 0 compiles and caches, 1 and 2 are new data of the signature
            cached = _swin_step(seed, shape, dtype)
            with cached_launches(False):
                plain = _swin_step(seed, shape, dtype)
            for c, p in zip(cached, plain):
                assert torch.equal(c, p)
    sites = _launch_sites()
    assert sites["swin fwd"]._direct and sites["swin bwd"]._direct  # the runner path was taken
    assert sites["swin fwd"]._compiled and sites["swin bwd"]._compiled


def test_deformable_cached_launches_equal_plain_ones():
    for B, Q in ((2, 60), (1, 37)):
        for seed in (0, 1, 2):
            cached = _deform_step(seed, B, Q)
            with cached_launches(False):
                plain = _deform_step(seed, B, Q)
            assert torch.equal(cached[0], plain[0])  # the forward has no atomics: bit for bit
            for c, p in zip(cached[1:], plain[1:]):  # float atomics in the backward: order only
                assert torch.allclose(c, p, rtol=1e-5, atol=1e-6)
    sites = _launch_sites()
    assert sites["deform fwd"]._direct and sites["deform bwd"]._direct
    assert sites["deform fwd"]._compiled and sites["deform bwd"]._compiled


@pytest.mark.parametrize("shapes_as", ["list", "tensor"])
def test_deformable_remembered_calls_equal_validated_ones_bitwise(shapes_as):
    """``attnops.deformable.call_cache`` on CUDA, where tensor shapes are remembered too (their
    values are never read there): a remembered call, forward and backward, writes what a
    validated one writes, for new data and for a new tensor of the same shapes."""
    from attnops.deformable.call_cache import call_cache

    levels = [(12, 16), (6, 8), (3, 4)]

    def shapes():
        return levels if shapes_as == "list" else torch.tensor(levels, device="cuda")

    def step(seed):
        gen = torch.Generator(device="cuda").manual_seed(seed)
        S = sum(h * w for h, w in levels)
        value = torch.randn(2, S, 4, 16, generator=gen, device="cuda").requires_grad_()
        loc = (torch.rand(2, 9, 4, 3, 4, 2, generator=gen, device="cuda") * 1.2 - 0.1).requires_grad_()
        attn = torch.rand(2, 9, 4, 3, 4, generator=gen, device="cuda").requires_grad_()
        out = attnops.ms_deform_attn(value, shapes(), None, loc, attn, impl="triton")
        return (out.detach(), *torch.autograd.grad(out, (value, loc, attn), torch.ones_like(out)))

    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)  # the fixed-point backward: the same bits every run
    try:
        step(0)  # remembered
        for seed in (1, 2):
            got = step(seed)
            with call_cache(False):
                want = step(seed)
            for a, b in zip(got, want):
                assert torch.equal(a, b)
    finally:
        torch.use_deterministic_algorithms(before)
