"""The Triton shifted-window kernels on a CUDA GPU (skipped without one).

Run: ``python -m pytest tests/gpu -q``. Checks: fp32/fp16/bf16 forward and the four gradients
against the fp64 reference (relative norm error), every output element written (outputs
pre-filled with NaN), the Swin-T stage-1 and posehead model_a shapes, windows of 8 and 10
(a full 64-slot tile, a 128-slot tile), float64 on the GPU, the module's strided qkv views,
a bitwise reproducible backward, ``impl="auto"`` choosing the kernels, ``torch.compile``
(Inductor, fullgraph) of a Swin block, and ``opcheck`` on CUDA.
"""

from __future__ import annotations

import math

import pytest
import torch

pytestmark = pytest.mark.gpu  # skipped without a CUDA device (tests/conftest.py)

if torch.cuda.is_available():
    pytest.importorskip("triton")

import attnops  # noqa: E402
from attnops.shifted_window.reference import shifted_window_attention_reference  # noqa: E402

F64 = torch.float64
# relative norm error against the fp64 reference evaluated on the same (rounded) inputs
REL_TOL = {torch.float32: 1e-5, torch.float16: 2e-3, torch.bfloat16: 1e-2}

# name: (B, heads, H, W, d, window, shift)
CASES = {
    "odd": (2, 3, 9, 13, 5, 4, 2),
    "swin_t_stage1_b1": (1, 3, 120, 160, 32, 7, 3),
    "model_a_stage0": (2, 2, 24, 32, 16, 7, 3),
    "model_a_stage3": (2, 4, 3, 4, 16, 7, 3),
    "w8_full_tile": (1, 2, 20, 17, 32, 8, 4),
    "w10_tile128": (1, 2, 21, 23, 16, 10, 5),
    "no_shift_d64": (1, 2, 28, 28, 64, 7, 0),
}


def kernels():
    from attnops.shifted_window import triton_kernels as k

    return k


def make_inputs(B, heads, H, W, d, w, dtype, seed=0):
    gen = torch.Generator(device="cuda").manual_seed(seed)
    q, k, v = (torch.randn(B, heads, H, W, d, generator=gen, device="cuda", dtype=F64).to(dtype) for _ in range(3))
    table = (0.5 * torch.randn(heads, (2 * w - 1) ** 2, generator=gen, device="cuda", dtype=F64)).to(dtype)
    return q, k, v, table


def rel_err(x, ref):
    x, ref = x.to(F64), ref.to(F64)
    return ((x - ref).norm() / ref.norm().clamp_min(1e-300)).item()


def reference_with_grads(q, k, v, w, s, table, grad_out):
    leaves = [t.detach().to(F64).requires_grad_() for t in (q, k, v, table)]
    out = shifted_window_attention_reference(*leaves[:3], w, s, leaves[3])
    return out.detach(), torch.autograd.grad(out, leaves, grad_out.to(F64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("case", list(CASES))
def test_matches_fp64_reference_and_writes_every_element(case, dtype):
    B, heads, H, W, d, w, s = CASES[case]
    k = kernels()
    q, kk, v, table = make_inputs(B, heads, H, W, d, w, dtype)
    grad_out = torch.randn(B, heads, H, W, d, device="cuda").to(dtype)
    ref, ref_grads = reference_with_grads(q, kk, v, w, s, table, grad_out)
    out = k.token_major_empty(B, heads, H, W, d, dtype, "cuda").fill_(math.nan)
    k.shifted_window_attention_forward_triton(q, kk, v, w, s, table, out=out)
    assert not out.isnan().any()
    assert rel_err(out, ref) <= REL_TOL[dtype], rel_err(out, ref)
    grads = tuple(k.token_major_empty(B, heads, H, W, d, dtype, "cuda").fill_(math.nan) for _ in range(3))
    dq, dk, dv, dtable = k.shifted_window_attention_backward_triton(grad_out, q, kk, v, w, s, table, out=grads)
    for name, got, want in zip(("q", "k", "v", "table"), (dq, dk, dv, dtable), ref_grads):
        assert not got.isnan().any(), name
        err = rel_err(got, want)
        assert err <= REL_TOL[dtype] * (2 if name in ("q", "k") else 1), f"grad {name}: {err:.2e}"


def test_float64_on_cuda():
    """float64 inputs run the float64 kernels on the GPU too (the CPU tests' dtype)."""
    q, k, v, table = make_inputs(2, 3, 9, 13, 5, 4, F64)
    grad_out = torch.randn_like(q)
    ref, ref_grads = reference_with_grads(q, k, v, 4, 2, table, grad_out)
    leaves = [t.clone().requires_grad_() for t in (q, k, v, table)]
    out = attnops.shifted_window_attention(*leaves[:3], 4, 2, leaves[3], impl="triton")
    torch.testing.assert_close(out, ref, atol=1e-10, rtol=1e-8)
    for got, want in zip(torch.autograd.grad(out, leaves, grad_out), ref_grads):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-8)


def test_backward_is_bitwise_reproducible():
    """The bias gradient sums every window without atomics: identical bits run to run."""
    q, k, v, table = make_inputs(4, 3, 56, 80, 32, 7, torch.bfloat16)
    grad_out = torch.randn_like(q)
    runs = [
        kernels().shifted_window_attention_backward_triton(grad_out, q, k, v, 7, 3, table.float()) for _ in range(3)
    ]
    for other in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(runs[0], other))


def test_auto_picks_triton_and_module_views_agree_with_sdpa():
    """impl='auto' runs the Triton kernels on CUDA; a SwinBlock (strided qkv views) gives the
    sdpa implementation's output and gradients."""
    q, k, v, table = make_inputs(1, 2, 14, 14, 16, 7, torch.float32)
    inputs = dict(q=q, k=k, v=v, window_size=7, shift_size=3, rel_pos_bias=table)
    assert attnops.select("shifted_window", "auto", inputs).name == "triton"
    torch.manual_seed(0)
    block = attnops.SwinBlock(48, 3, window_size=7, shift_size=3).cuda()
    x = torch.randn(2, 30, 45, 48, device="cuda")
    results = {}
    for impl in ("triton", "sdpa"):
        block.attn.impl = impl
        xi = x.clone().requires_grad_()
        out = block(xi)
        out.square().sum().backward()
        results[impl] = (out.detach(), xi.grad, block.attn.relative_position_bias_table.grad.clone())
        block.zero_grad()
    for a, b in zip(results["triton"], results["sdpa"]):
        assert rel_err(a, b) <= 1e-5


def test_torch_compile_inductor_fullgraph():
    torch.manual_seed(0)
    block = attnops.SwinBlock(64, 2, window_size=7, shift_size=3, impl="triton").cuda()
    x = torch.randn(2, 24, 32, 64, device="cuda", requires_grad=True)
    compiled = torch.compile(block, fullgraph=True)
    got = compiled(x)
    (gx,) = torch.autograd.grad(got.sum(), x)
    want = block(x)
    (wx,) = torch.autograd.grad(want.sum(), x)
    assert rel_err(got, want) <= 1e-5 and rel_err(gx, wx) <= 1e-5


def test_opcheck_cuda():
    q, k, v, table = make_inputs(1, 2, 5, 6, 16, 3, torch.float32)
    args = (q.requires_grad_(), k.requires_grad_(), v.requires_grad_(), 3, 1, table.requires_grad_())
    torch.library.opcheck(torch.ops.attnops.shifted_window_attention.default, args)
