"""The Triton shifted-window kernels and their ``torch.library`` ops, on CPU.

The kernels run on CPU tensors under the Triton interpreter (tests/interpreter_cases.py says
how the file chooses it): run on its own, every test runs in-process; collected after something
imported triton, ``test_interpreter_tests_in_a_fresh_process`` runs them in one child pytest,
together with the registry-generated ``triton`` cases of tests/test_shifted_window.py
(equivalence with the reference and the per-position definition, padding, gradcheck) and
tests/test_flops.py, which only exist on CPU there (with the ``interpreter`` hypothesis
profile, 10 examples a test; run ``TRITON_INTERPRET=1 pytest tests/test_shifted_window.py``
for the full 25).

Shapes are tiny (the interpreter runs every program in Python) and cover shifts 0 and w // 2,
maps not divisible by the window, windows larger than the map, several heads, odd head dims,
several windows a program, strided inputs in NaN-filled storage, and NaN-poisoned outputs.
"""

from __future__ import annotations

import math
import os

from interpreter_cases import (
    CHILD,
    count_applies,
    interpreter_marks,
    run_in_fresh_process,
    skip_cpu_kernel_not_run_here,
    use_interpreter_if_possible,
)

use_interpreter_if_possible()  # before anything imports triton

import pytest  # noqa: E402
import torch  # noqa: E402

pytest.importorskip("triton")

import attnops  # noqa: E402
from attnops import triton_support  # noqa: E402
from attnops.flops import shifted_window_attention_flops  # noqa: E402
from attnops.registry import registry  # noqa: E402
from attnops.shifted_window import triton as triton_impl  # noqa: E402
from attnops.shifted_window import triton_common  # noqa: E402
from attnops.shifted_window import triton_kernels as kernels  # noqa: E402
from attnops.shifted_window.reference import shifted_window_attention_reference  # noqa: E402

INTERPRETED = triton_impl.kernels_interpreted()
needs_interpreter, not_in_child = interpreter_marks(INTERPRETED)

F64 = torch.float64

# (B, heads, H, W, d, window, shift): shift 0 and w // 2, maps not divisible by the window,
# a window larger than the map, one head, odd head dims, 7 x 7 windows (49 slots in a 64 tile)
CASES = {
    "w4_s2_pad": (2, 3, 9, 11, 5, 4, 2),
    "w4_s0_pad": (1, 2, 9, 6, 3, 4, 0),
    "w3_s1_one_head": (2, 1, 7, 8, 4, 3, 1),
    "w7_s3_pad": (1, 2, 16, 10, 8, 7, 3),
    "w7_s0_larger_than_map": (2, 2, 3, 5, 2, 7, 0),
    "w2_s1": (1, 2, 5, 4, 1, 2, 1),
}
#: several windows a program, so a program's loop and its bias partial sum cover many windows
SMALL = kernels.KernelConfig(windows_per_program=3, num_warps=4)


def make_inputs(B, heads, H, W, d, w, dtype=F64, seed=0, bias=True):
    gen = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(B, heads, H, W, d, generator=gen, dtype=F64).to(dtype) for _ in range(3))
    table = torch.randn(heads, (2 * w - 1) ** 2, generator=gen, dtype=F64).to(dtype) if bias else None
    return q, k, v, table


def reference_with_grads(q, k, v, w, s, table, grad_out):
    """fp64 reference output and its gradients w.r.t. q, k, v and the table (None if no table)."""
    leaves = [t.detach().to(F64).requires_grad_() for t in (q, k, v)]
    tb = None if table is None else table.detach().to(F64).requires_grad_()
    out = shifted_window_attention_reference(*leaves, w, s, tb)
    grads = torch.autograd.grad(out, leaves + ([tb] if tb is not None else []), grad_out.to(F64))
    return out.detach(), tuple(grads) + ((None,) if tb is None else ())


def rel_err(x, ref):
    x, ref = x.to(F64), ref.to(F64)
    return ((x - ref).norm() / ref.norm().clamp_min(1e-300)).item()


def nan_like(t):
    return torch.full_like(t, math.nan)


# ----------------------------------------------------------------------------- kernels
@needs_interpreter
@pytest.mark.parametrize("config", [None, SMALL], ids=["default_blocks", "3_windows_a_program"])
@pytest.mark.parametrize("bias", [True, False], ids=["bias", "no_bias"])
@pytest.mark.parametrize("case", list(CASES))
def test_kernels_match_reference_fp64_every_output_written(case, bias, config):
    """Forward and all four gradients equal the fp64 reference; every output starts as NaN
    (in a layout of its own), so every element must be written."""
    B, heads, H, W, d, w, s = CASES[case]
    q, k, v, table = make_inputs(B, heads, H, W, d, w, bias=bias)
    grad_out = torch.randn(B, heads, H, W, d, dtype=F64, generator=torch.Generator().manual_seed(1))
    ref, ref_grads = reference_with_grads(q, k, v, w, s, table, grad_out)

    out = nan_like(ref)  # contiguous (B, heads, H, W, d): not the launcher's own layout
    kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table, out=out, config=config)
    assert not out.isnan().any()
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)

    grads = tuple(nan_like(t) for t in (q, k, v))
    dq, dk, dv, dtable = kernels.shifted_window_attention_backward_triton(
        grad_out, q, k, v, w, s, table, out=grads, config=config
    )
    assert all(got is want for got, want in zip((dq, dk, dv), grads))
    assert (dtable is None) == (table is None)
    for name, got, want in zip(("q", "k", "v", "table"), (dq, dk, dv, dtable), ref_grads):
        if want is None:
            continue
        assert not got.isnan().any(), name
        torch.testing.assert_close(got, want, atol=1e-11, rtol=1e-9, msg=f"grad {name}")


@needs_interpreter
def test_strided_views_in_nan_storage_are_read_in_place():
    """q, k, v as the module makes them (views of one (B, H, W, 3, heads, d) qkv tensor), inside
    storage that is NaN everywhere else (an extra row, column and channel), and an expanded
    (stride 0) output gradient: outputs and gradients are the reference's, so nothing outside
    the views is read."""
    B, heads, H, W, d, w, s = 2, 3, 6, 9, 4, 4, 2
    q0, k0, v0, table = make_inputs(B, heads, H, W, d, w, seed=3)
    storage = torch.full((B, H + 1, W + 2, 3, heads, d + 1), math.nan, dtype=F64)
    qkv = storage[:, :H, :W, :, :, :d]
    for n, t in enumerate((q0, k0, v0)):
        qkv[:, :, :, n] = t.permute(0, 2, 3, 1, 4)
    q, k, v = qkv.permute(3, 0, 4, 1, 2, 5)
    assert not q.is_contiguous() and torch.equal(q, q0)
    grad_out = torch.tensor(0.5, dtype=F64).expand(B, heads, H, W, d)
    ref, ref_grads = reference_with_grads(q0, k0, v0, w, s, table, grad_out)
    out = kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)
    grads = kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table)
    for got, want in zip(grads, ref_grads):
        torch.testing.assert_close(got, want, atol=1e-11, rtol=1e-9)


@needs_interpreter
def test_output_layout_is_token_major():
    """The output (and dq, dk, dv) are (B, heads, H, W, d) laid out as (B, H, W, heads, d): the
    module's merge of the heads is a view."""
    q, k, v, table = make_inputs(1, 2, 5, 6, 4, 3)
    out = kernels.shifted_window_attention_forward_triton(q, k, v, 3, 1, table)
    assert out.permute(0, 2, 3, 1, 4).is_contiguous()
    merged = out.permute(0, 2, 3, 1, 4).reshape(1, 5, 6, 8)
    assert merged.data_ptr() == out.data_ptr()
    for g in kernels.shifted_window_attention_backward_triton(torch.ones_like(q), q, k, v, 3, 1, table)[:3]:
        assert g.stride() == out.stride()


@needs_interpreter
def test_kernels_fp32_within_fp32_rounding_of_fp64():
    B, heads, H, W, d, w, s = CASES["w7_s3_pad"]
    q, k, v, table = make_inputs(B, heads, H, W, d, w)
    grad_out = torch.randn(B, heads, H, W, d, dtype=F64)
    ref, ref_grads = reference_with_grads(q, k, v, w, s, table, grad_out)
    q32, k32, v32, t32, g32 = (t.float() for t in (q, k, v, table, grad_out))
    out = kernels.shifted_window_attention_forward_triton(q32, k32, v32, w, s, t32)
    assert out.dtype == torch.float32 and rel_err(out, ref) <= 1e-6
    grads = kernels.shifted_window_attention_backward_triton(g32, q32, k32, v32, w, s, t32)
    for got, want in zip(grads, ref_grads):
        assert got.dtype == torch.float32 and rel_err(got, want) <= 1e-5


@needs_interpreter
def test_int64_index_path_matches(monkeypatch):
    """The int64 token-offset variant (tensors whose elements span more than 2**31) computes
    the same bits."""
    B, heads, H, W, d, w, s = CASES["w4_s2_pad"]
    q, k, v, table = make_inputs(B, heads, H, W, d, w)
    grad_out = torch.randn_like(q)
    out32 = kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table)
    grads32 = kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table)
    config = kernels.KernelConfig()
    assert not triton_common._common_args(q, w, s, (q, k, v), config)[1]["USE_INT64"]
    monkeypatch.setattr(triton_common, "_INT32_SAFE_EXTENT", 0)
    assert triton_common._common_args(q, w, s, (q, k, v), config)[1]["USE_INT64"]  # not a cached answer
    out64 = kernels.shifted_window_attention_forward_triton(q, k, v, w, s, table)
    grads64 = kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table)
    assert torch.equal(out32, out64)
    assert all(torch.equal(a, b) for a, b in zip(grads32, grads64))


def test_int64_offsets_follow_the_extent_not_the_storage(monkeypatch):
    """int64 offsets exactly where a tensor's elements span more than the int32-safe extent: a
    view of a large storage whose own extent is small stays int32."""
    monkeypatch.setattr(triton_common, "_INT32_SAFE_EXTENT", 100)
    storage = torch.zeros(400)
    assert not triton_common._needs_int64([storage[:50]])  # small storage
    assert not triton_common._needs_int64([storage[200:260]])  # large storage, extent 60
    assert triton_common._needs_int64([storage[::3]])  # extent 398
    assert triton_common._needs_int64([storage[:50], storage[:101]])  # any of them


@needs_interpreter
def test_backward_is_reproducible_and_grouping_changes_only_the_bias_sum_order():
    """Two backward passes give identical bits; walking 1 or 5 windows a program gives the
    same dq, dk, dv bits (each token's gradient comes from its own window alone) and the same
    bias gradient up to the order of its sum."""
    B, heads, H, W, d, w, s = CASES["w3_s1_one_head"]
    q, k, v, table = (t.float() for t in make_inputs(B, heads, H, W, d, w))
    grad_out = torch.randn_like(q)

    def backward(per_program):
        cfg = kernels.KernelConfig(windows_per_program=per_program)
        return kernels.shifted_window_attention_backward_triton(grad_out, q, k, v, w, s, table, config=cfg)

    first, second, grouped = backward(1), backward(1), backward(5)
    assert all(torch.equal(a, b) for a, b in zip(first, second))
    assert all(torch.equal(a, b) for a, b in zip(first[:3], grouped[:3]))
    torch.testing.assert_close(first[3], grouped[3], atol=1e-5, rtol=1e-5)


@not_in_child
def test_bias_grad_from_pairs_sums_each_offset():
    """The pair tables send every (query, key) slot pair of a window to its bias entry, once."""
    w = 3
    N = w * w
    ds = torch.randn(2, N * N, dtype=F64)
    got = kernels.bias_grad_from_pairs(torch.cat([ds, torch.zeros(2, 1, dtype=F64)], 1), w)
    index = attnops.shifted_window.reference.relative_position_index(w).flatten()
    want = torch.zeros(2, (2 * w - 1) ** 2, dtype=F64).index_add_(1, index, ds)
    torch.testing.assert_close(got, want)


@pytest.mark.parametrize(
    "field, bad", [("windows_per_program", 0), ("num_warps", 3), ("num_stages", -1), ("num_warps", 4.0)]
)
def test_kernel_config_rejects_bad_values(field, bad):
    with pytest.raises(ValueError, match=rf"KernelConfig\.{field} must be"):
        kernels.KernelConfig(**{field: bad})


# ----------------------------------------------------------------------------- the ops
@pytest.fixture(params=["torch", pytest.param("triton", marks=pytest.mark.slow)])
def cpu_kernel(request):
    """The ops' CPU kernels (the op's ``cpu_kernel`` argument): plain PyTorch, or the Triton
    kernels under the interpreter (what ``impl="triton"`` runs)."""
    skip_cpu_kernel_not_run_here(request.param, INTERPRETED)
    return request.param


@pytest.mark.parametrize("bias", [True, False], ids=["bias", "no_bias"])
def test_op_autograd_matches_reference(cpu_kernel, bias):
    """Through ``attnops::shifted_window_attention`` and its registered autograd."""
    B, heads, H, W, d, w, s = CASES["w4_s2_pad"]
    q, k, v, table = make_inputs(B, heads, H, W, d, w, bias=bias)
    grad_out = torch.randn_like(q)
    ref, ref_grads = reference_with_grads(q, k, v, w, s, table, grad_out)
    leaves = [t.clone().requires_grad_() for t in (q, k, v)] + ([table.clone().requires_grad_()] if bias else [])
    out = triton_impl.shifted_window_attention_triton(
        *leaves[:3], w, s, leaves[3] if bias else None, cpu_kernel=cpu_kernel
    )
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)
    for got, want in zip(torch.autograd.grad(out, leaves, grad_out), ref_grads):
        torch.testing.assert_close(got, want, atol=1e-11, rtol=1e-9)


@needs_interpreter
@pytest.mark.parametrize("bias", [True, False], ids=["bias", "no_bias"])
def test_eager_route_skips_the_op_and_matches_it_bitwise(monkeypatch, bias):
    """Outside compile and dispatch modes the registry function launches the kernels through its
    own autograd.Function (no custom-op dispatch on the host path); under FlopCounterMode it takes
    the op. Both give the same bits, forward and every gradient."""
    B, heads, H, W, d, w, s = CASES["w7_s3_pad"]
    q, k, v, table = make_inputs(B, heads, H, W, d, w, bias=bias)
    grad_out = torch.randn_like(q)
    eager_calls = count_applies(monkeypatch, triton_impl._EagerTritonShiftedWindow)
    results = {}
    for route in ("eager", "op"):
        leaves = [t.clone().requires_grad_() for t in (q, k, v)] + ([table.clone().requires_grad_()] if bias else [])
        tb = leaves[3] if bias else None
        if route == "eager":
            out = triton_impl.shifted_window_attention_triton(*leaves[:3], w, s, tb, cpu_kernel="triton")
        else:
            out = torch.ops.attnops.shifted_window_attention(*leaves[:3], w, s, tb, "triton", True)
        results[route] = (out, *torch.autograd.grad(out, leaves, grad_out))
    assert eager_calls == [1]
    assert len(results["eager"]) == (5 if bias else 4)
    for got, want in zip(results["eager"], results["op"]):
        assert torch.equal(got, want)
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False):
        triton_impl.shifted_window_attention_triton(q, k, v, w, s, table, cpu_kernel="triton")
    assert eager_calls == [1]  # the op, which the counter sees


def test_gradcheck_fp64(cpu_kernel):
    """torch.autograd.gradcheck of the op in float64, a shifted, padded map with bias."""
    q, k, v, table = make_inputs(1, 2, 3, 4, 2, 2, seed=7)
    inputs = tuple(t.requires_grad_() for t in (q, k, v, table))

    def f(q, k, v, table):
        return torch.ops.attnops.shifted_window_attention(q, k, v, 2, 1, table, cpu_kernel)

    assert torch.autograd.gradcheck(f, inputs, fast_mode=True)


@pytest.mark.parametrize("bias", [True, False], ids=["bias", "no_bias"])
def test_opcheck(cpu_kernel, bias):
    """torch.library.opcheck: schema, fake tensors (shapes and strides), autograd registration,
    AOT dispatch; for the forward and the backward op."""
    q, k, v, table = make_inputs(1, 2, 3, 5, 4, 2, seed=2, bias=bias)
    leaves = (q.requires_grad_(), k.requires_grad_(), v.requires_grad_())
    args = (*leaves, 2, 1, table.requires_grad_() if bias else None, cpu_kernel)
    torch.library.opcheck(torch.ops.attnops.shifted_window_attention.default, args)
    grad_out = torch.randn(1, 2, 3, 5, 4, dtype=F64)
    torch.library.opcheck(
        torch.ops.attnops.shifted_window_attention_backward.default,
        (grad_out, q.detach(), k.detach(), v.detach(), 2, 1, None if table is None else table.detach(), cpu_kernel),
    )


def test_flop_counter_counts_the_formula(cpu_kernel):
    """FlopCounterMode counts the op's formula: forward 4*B*heads*nW*N*N*d over the padded
    windows (what it counts for the sdpa implementation), backward twice that."""
    from torch.utils.flop_counter import FlopCounterMode

    B, heads, H, W, d, w, s = CASES["w4_s2_pad"]
    q, k, v, table = (t.requires_grad_() for t in make_inputs(B, heads, H, W, d, w))
    with FlopCounterMode(display=False) as counter:
        out = triton_impl.shifted_window_attention_triton(q, k, v, w, s, table, cpu_kernel=cpu_kernel)
    forward = shifted_window_attention_flops(B, heads, H, W, d, w)
    assert forward == 4 * B * heads * math.ceil(H / w) * math.ceil(W / w) * (w * w) ** 2 * d
    assert counter.get_total_flops() == forward
    with FlopCounterMode(display=False) as counter:
        attnops.shifted_window_attention(q.detach(), k.detach(), v.detach(), w, s, table.detach(), impl="sdpa")
    assert counter.get_total_flops() == forward
    with FlopCounterMode(display=False) as counter:
        out.backward(torch.ones_like(out))
    assert counter.get_total_flops() == shifted_window_attention_flops(B, heads, H, W, d, w, backward=True)
    assert counter.get_total_flops() == 2 * forward


@not_in_child
def test_torch_compile_fullgraph_cpu(cpu_kernel):
    """The registry function and the module trace with fullgraph=True (no graph break);
    forward and backward match eager."""
    B, heads, H, W, d, w, s = CASES["w3_s1_one_head"]
    q, k, v, table = make_inputs(B, heads, H, W, d, w)

    def f(q, k, v, table):
        out = triton_impl.shifted_window_attention_triton(q, k, v, w, s, table, cpu_kernel=cpu_kernel)
        return out.square().sum()

    compiled = torch.compile(f, fullgraph=True, backend="aot_eager")
    eager_inputs = [t.clone().requires_grad_() for t in (q, k, v, table)]
    compiled_inputs = [t.clone().requires_grad_() for t in (q, k, v, table)]
    eager = f(*eager_inputs)
    got = compiled(*compiled_inputs)
    torch.testing.assert_close(got, eager)
    for a, b in zip(torch.autograd.grad(got, compiled_inputs), torch.autograd.grad(eager, eager_inputs)):
        torch.testing.assert_close(a, b)


@needs_interpreter
def test_torch_compile_fullgraph_public_function_and_module():
    """``shifted_window_attention(..., impl="triton")`` and a SwinBlock using it compile with
    fullgraph=True (validation and dispatch trace), and match eager."""
    torch.manual_seed(0)
    block = attnops.SwinBlock(8, 2, window_size=3, shift_size=1, impl="triton").double()
    x = torch.randn(1, 5, 7, 8, dtype=F64)
    compiled = torch.compile(block, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(x), block(x))
    q, k, v, table = make_inputs(1, 2, 5, 7, 4, 3)

    def f(q, k, v, table):
        return attnops.shifted_window_attention(q, k, v, 3, 1, table, impl="triton")

    torch.testing.assert_close(torch.compile(f, fullgraph=True, backend="aot_eager")(q, k, v, table), f(q, k, v, table))


@not_in_child
def test_op_validates_inputs():
    """A direct call checks its inputs (ValueError naming the argument); unknown CPU kernels
    are refused."""
    q, k, v, table = make_inputs(1, 2, 5, 6, 4, 3)
    with pytest.raises(ValueError, match="^k "):
        torch.ops.attnops.shifted_window_attention(q, k[:, :, :4], v, 3, 1, table)
    with pytest.raises(ValueError, match="^shift_size "):
        torch.ops.attnops.shifted_window_attention(q, k, v, 3, 3, table)
    with pytest.raises(ValueError, match="^rel_pos_bias "):
        torch.ops.attnops.shifted_window_attention(q, k, v, 3, 1, table[:, :5])
    with pytest.raises(ValueError, match="cpu_kernel must be"):
        torch.ops.attnops.shifted_window_attention(q, k, v, 3, 1, table, "cuda")


@not_in_child
def test_cpu_torch_backward_matches_reference():
    """The plain-PyTorch CPU backward equals autograd through the reference, with and
    without bias."""
    B, heads, H, W, d, w, s = CASES["w7_s3_pad"]
    for bias in (True, False):
        q, k, v, table = make_inputs(B, heads, H, W, d, w, bias=bias)
        grad_out = torch.randn_like(q)
        _, ref_grads = reference_with_grads(q, k, v, w, s, table, grad_out)
        grads = triton_impl.shifted_window_attention_backward_torch(grad_out, q, k, v, w, s, table)
        for got, want in zip(grads, ref_grads):
            assert (got is None) == (want is None)
            if want is not None:
                torch.testing.assert_close(got, want, atol=1e-11, rtol=1e-9)


# ----------------------------------------------------------------------------- registry
@not_in_child
def test_registry_entry_and_limits():
    impl = registry.implementation("shifted_window", "triton")
    assert impl.priority == {"cuda": 20}  # above sdpa's 10 on CUDA; never auto-chosen on CPU
    assert set(impl.dtypes) == {torch.float16, torch.bfloat16, torch.float32, F64}
    assert impl.unavailable_reason() is None
    q, k, v, table = make_inputs(1, 2, 5, 6, 4, 3)
    inputs = dict(q=q, k=k, v=v, window_size=3, shift_size=1, rel_pos_bias=table)
    assert attnops.select("shifted_window", "auto", inputs).name == "sdpa"
    # the one-tile limits, and the interpreter's dtypes, as reasons
    assert any("window_size=12" in r for r in impl.not_supported_reasons({**inputs, "window_size": 12}))
    assert not any("window_size" in r for r in impl.not_supported_reasons({**inputs, "window_size": 11}))
    wide = torch.randn(1, 1, 2, 2, 129, dtype=F64)
    assert any("head dim d=129" in r for r in impl.not_supported_reasons(dict(q=wide, window_size=2)))
    half = q.to(torch.bfloat16)
    assert any("interpreter" in r for r in impl.not_supported_reasons(dict(q=half, window_size=3)))
    if triton_support.INTERPRET:
        assert impl.devices == ("cuda", "cpu")
    else:
        assert impl.devices == ("cuda",)
        with pytest.raises(ValueError, match="device 'cpu' not supported"):
            attnops.shifted_window_attention(q, k, v, 3, 1, table, impl="triton")


@not_in_child
def test_unavailable_without_triton(monkeypatch):
    """Without the triton package the op module still imports; the registry says why."""
    monkeypatch.setattr(triton_support, "_TRITON_MISSING", True)  # the state both families read
    assert triton_impl.triton_unavailable_reason() == "triton is not installed"
    q, k, v, table = make_inputs(1, 2, 5, 6, 4, 3)
    with pytest.raises(ValueError, match="triton is not installed"):
        attnops.shifted_window_attention(q, k, v, 3, 1, table, impl="triton")


@pytest.mark.slow
@pytest.mark.skipif(INTERPRETED or CHILD, reason="the interpreter tests ran in this process")
def test_interpreter_tests_in_a_fresh_process():
    """This file's interpreter tests, and the registry-generated ``triton`` cases of
    tests/test_shifted_window.py and tests/test_flops.py, in a child pytest that sets
    TRITON_INTERPRET=1 before anything imports triton (see the module docstring)."""
    here = os.path.dirname(os.path.abspath(__file__))
    files = [__file__] + [os.path.join(here, f) for f in ("test_shifted_window.py", "test_flops.py")]
    # fewer hypothesis examples than the "ci" profile: every example runs interpreted kernels
    run_in_fresh_process(
        files, ["-k", "triton and not fresh_process", "-m", "not gpu"], {"HYPOTHESIS_PROFILE": "interpreter"}
    )
