"""Shifted-window attention: implementations against a per-position definition and each other,
gradients, padding, input errors, and the Swin modules built on it."""

from __future__ import annotations

import math
from unittest import mock

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from registry_cases import implementations, optimised, require
from registry_cases import tolerance as registry_tolerance

from attnops.registry import UnknownImplementationError, select
from attnops.shifted_window import (
    PatchMerging,
    ShiftedWindowAttention,
    SwinBlock,
    SwinStages,
    shifted_window_attention,
)
from attnops.shifted_window.sdpa import _cached_tables

IMPLS = implementations("shifted_window")  # every registered implementation, plugins included


def tolerance(impl: str, dtype: torch.dtype) -> dict[str, float]:
    return registry_tolerance("shifted_window", impl, dtype)


def make_inputs(B, heads, H, W, d, window, bias, seed, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(B, heads, H, W, d, generator=gen, dtype=dtype) for _ in range(3))
    table = torch.randn(heads, (2 * window - 1) ** 2, generator=gen, dtype=dtype) if bias else None
    return q, k, v, table


def per_position_definition(q, k, v, w, s, table):
    """Ground truth, one query at a time: (i, j) attends to the real keys (a, b) of its shifted
    window — (a-s)//w == (i-s)//w and (b-s)//w == (j-s)//w — with bias table[:, offset]."""
    B, heads, H, W, d = q.shape
    out = torch.empty_like(q)
    for i in range(H):
        for j in range(W):
            keys = [
                (a, b)
                for a in range(H)
                for b in range(W)
                if (a - s) // w == (i - s) // w and (b - s) // w == (j - s) // w
            ]
            rows = torch.tensor([a for a, _ in keys])
            cols = torch.tensor([b for _, b in keys])
            scores = torch.einsum("bhd,bhnd->bhn", q[:, :, i, j], k[:, :, rows, cols]) / math.sqrt(d)
            if table is not None:
                offsets = (i - rows + w - 1) * (2 * w - 1) + (j - cols + w - 1)  # (n,)
                scores = scores + table[:, offsets]
            weights = scores.softmax(dim=-1)  # (B, heads, n)
            out[:, :, i, j] = torch.einsum("bhn,bhnd->bhd", weights, v[:, :, rows, cols])
    return out


@st.composite
def window_problems(draw, max_side=9, max_window=5):
    window = draw(st.integers(1, max_window))
    return dict(
        B=draw(st.integers(1, 2)),
        heads=draw(st.integers(1, 3)),
        H=draw(st.integers(1, max_side)),
        W=draw(st.integers(1, max_side)),
        d=draw(st.integers(1, 4)),
        window=window,
        shift=draw(st.integers(0, window - 1)),
        bias=draw(st.booleans()),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def run(impl, p, dtype=torch.float64):
    q, k, v, table = make_inputs(p["B"], p["heads"], p["H"], p["W"], p["d"], p["window"], p["bias"], p["seed"], dtype)
    require("shifted_window", impl, dict(q=q, k=k, v=v, rel_pos_bias=table))
    return shifted_window_attention(q, k, v, p["window"], p["shift"], table, impl=impl), (q, k, v, table)


@pytest.mark.parametrize("impl", IMPLS)
@given(p=window_problems())
def test_matches_per_position_definition(impl, p):
    out, (q, k, v, table) = run(impl, p)
    expected = per_position_definition(q, k, v, p["window"], p["shift"], table)
    torch.testing.assert_close(out, expected, **tolerance(impl, torch.float64))


@pytest.mark.parametrize("impl", optimised("shifted_window"))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@given(p=window_problems(max_side=16, max_window=7))
def test_matches_reference(impl, dtype, p):
    out, _ = run(impl, p, dtype)
    expected, _ = run("reference", p, dtype)
    torch.testing.assert_close(out, expected, **tolerance(impl, dtype))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize(
    "H, W, window, shift",
    [(3, 4, 5, 2), (2, 2, 7, 3), (1, 1, 3, 1), (4, 6, 4, 0), (5, 5, 5, 4)],
)
def test_window_as_large_as_the_map_is_taken_literally(impl, H, W, window, shift):
    q, k, v, table = make_inputs(2, 2, H, W, 3, window, True, seed=H * 100 + W * 10 + window)
    require("shifted_window", impl, dict(q=q, k=k, v=v, rel_pos_bias=table))
    out = shifted_window_attention(q, k, v, window, shift, table, impl=impl)
    expected = per_position_definition(q, k, v, window, shift, table)
    torch.testing.assert_close(out, expected, **tolerance(impl, torch.float64))


_zero_pad = torch.nn.functional.pad


def _pad_with_large_values(x, pad, *args, **kwargs):
    return _zero_pad(x, pad, value=1e3)


@pytest.mark.parametrize("impl", IMPLS)
@given(p=window_problems())
def test_real_outputs_do_not_depend_on_the_padding(impl, p):
    """Pad with a large value instead of zeros (xformers' NaN-in-padding idea; NaN itself would
    survive 0 * NaN in any matmul-based kernel): outputs at real positions are unchanged."""
    expected, (q, k, v, table) = run(impl, p)
    with mock.patch.object(torch.nn.functional, "pad", _pad_with_large_values):
        out = shifted_window_attention(q, k, v, p["window"], p["shift"], table, impl=impl)
    torch.testing.assert_close(out, expected, **tolerance(impl, torch.float64))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize(
    "H, W, window, shift, fast_mode",
    # fast mode checks random projections of the Jacobian (far fewer forward passes);
    # one tiny case checks it entry by entry
    [(2, 3, 2, 1, False), (3, 4, 2, 1, True), (4, 4, 2, 0, True), (2, 3, 3, 1, True), (3, 3, 3, 2, True)],
)
def test_gradcheck(impl, H, W, window, shift, fast_mode):
    q, k, v, table = make_inputs(1, 2, H, W, 2, window, True, seed=7 * H + W)
    args = [t.requires_grad_() for t in (q, k, v, table)]
    require("shifted_window", impl, dict(zip(("q", "k", "v", "rel_pos_bias"), args)))

    def fn(q, k, v, table):
        return shifted_window_attention(q, k, v, window, shift, table, impl=impl)

    assert torch.autograd.gradcheck(fn, args, fast_mode=fast_mode)


def test_sdpa_tables_first_built_under_inference_mode_serve_training():
    """The sdpa path caches its index/mask tables per shape; a cache filled during
    inference_mode must still work in a training step (tensors saved for backward)."""
    _cached_tables.cache_clear()
    q, k, v, table = make_inputs(1, 2, 11, 13, 4, 3, True, seed=1)
    with torch.inference_mode():
        first = shifted_window_attention(q, k, v, 3, 1, table, impl="sdpa")
    args = [t.clone().requires_grad_() for t in (q, k, v, table)]
    out = shifted_window_attention(*args[:3], 3, 1, args[3], impl="sdpa")
    out.square().sum().backward()
    assert all(t.grad is not None for t in args)
    torch.testing.assert_close(out, first, **tolerance("sdpa", torch.float64))
    assert _cached_tables.cache_info().hits >= 1


def good_args():
    q, k, v, table = make_inputs(1, 2, 5, 6, 4, 3, True, seed=0)
    return dict(q=q, k=k, v=v, window_size=3, shift_size=1, rel_pos_bias=table)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize(
    "name, bad",
    [
        ("q", torch.randn(1, 2, 5, 6)),  # rank 4
        ("k", torch.randn(1, 2, 5, 7, 4, dtype=torch.float64)),  # W differs
        ("v", torch.randn(1, 3, 5, 6, 4, dtype=torch.float64)),  # heads differ
        ("q", torch.randint(0, 5, (1, 2, 5, 6, 4))),  # integer
        ("k", torch.randn(1, 2, 5, 6, 4, dtype=torch.float32)),  # dtype differs from q
        ("v", torch.randn(1, 2, 5, 6, 4, dtype=torch.float64, device="meta")),  # other device
        ("window_size", 0),
        ("window_size", -2),
        ("window_size", 2.5),
        ("window_size", True),
        ("shift_size", -1),
        ("shift_size", 3),  # == window_size
        ("shift_size", 1.0),
        ("rel_pos_bias", torch.randn(2, 24, dtype=torch.float64)),  # wrong table size
        ("rel_pos_bias", torch.randn(3, 25, dtype=torch.float64)),  # wrong heads
        ("rel_pos_bias", torch.randn(2, 5, 5, dtype=torch.float64)),  # rank
        ("rel_pos_bias", torch.ones(2, 25, dtype=torch.long)),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(impl, name, bad):
    args = good_args()
    args[name] = bad
    # the message starts with the argument's name (a device mix names every tensor's device)
    pattern = rf"{name} on meta" if getattr(bad, "is_meta", False) else rf"^{name} "
    with pytest.raises(ValueError, match=pattern) as info:
        shifted_window_attention(**args, impl=impl)
    assert "got" in str(info.value)  # says what was given


def test_auto_picks_sdpa_and_names_are_checked():
    args = good_args()
    assert select("shifted_window", "auto", args).name == "sdpa"
    with pytest.raises(UnknownImplementationError, match="no_such_impl"):
        shifted_window_attention(**args, impl="no_such_impl")
    with pytest.raises(ValueError, match="shift_size"):
        ShiftedWindowAttention(8, 2, window_size=4, shift_size=4)
    with pytest.raises(ValueError, match="n_heads"):
        ShiftedWindowAttention(8, 3)
    with pytest.raises(UnknownImplementationError):
        ShiftedWindowAttention(8, 2, impl="no_such_impl")


# ----------------------------------------------------------------------------- modules
def set_impl(model: torch.nn.Module, impl: str) -> None:
    """Flip every attention layer's implementation (timm's fused_attn test pattern)."""
    for m in model.modules():
        if isinstance(m, ShiftedWindowAttention):
            m.impl = impl


@pytest.mark.parametrize(
    "make, shape",
    [
        (lambda: ShiftedWindowAttention(12, 3, window_size=4, shift_size=2), (2, 9, 7, 12)),
        (lambda: SwinBlock(8, 2, window_size=3, shift_size=1, mlp_ratio=2.0), (2, 5, 8, 8)),
        (lambda: SwinStages(6, dims=(8, 16), depths=(2, 2), heads=(2, 4), window_size=3), (1, 7, 10, 6)),
    ],
)
@pytest.mark.parametrize("impl", optimised("shifted_window"))
def test_module_reference_and_optimised_agree(impl, make, shape):
    torch.manual_seed(0)
    model = make().double()
    x = torch.randn(shape, dtype=torch.float64)
    probe = torch.empty(1, 1, 2, 2, 1, dtype=torch.float64, requires_grad=True)
    require("shifted_window", impl, dict(q=probe, k=probe, v=probe))
    set_impl(model, "reference")
    expected = model(x)
    set_impl(model, impl)
    out = model(x)
    for a, b in zip(out if isinstance(out, list) else [out], expected if isinstance(expected, list) else [expected]):
        torch.testing.assert_close(a, b, **tolerance(impl, torch.float64))


def test_attention_layer_shapes_and_bias_table_learns():
    layer = ShiftedWindowAttention(12, 3, window_size=5, shift_size=2)
    assert layer.relative_position_bias_table.shape == (3, 81)
    x = torch.randn(2, 6, 11, 12)
    y = layer(x)
    assert y.shape == x.shape
    y.square().sum().backward()
    assert layer.relative_position_bias_table.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="x"):
        layer(torch.randn(2, 6, 11, 8))


def test_patch_merging_concatenates_2x2_neighbourhoods_and_pads_odd_sizes():
    torch.manual_seed(0)
    merge = PatchMerging(3, 5).double()
    x = torch.randn(2, 5, 7, 3, dtype=torch.float64)
    y = merge(x)
    assert y.shape == (2, 3, 4, 5)
    # Swin's order: (0,0), (1,0), (0,1), (1,1) of each 2×2 block
    block = torch.cat([x[:, 2, 4], x[:, 3, 4], x[:, 2, 5], x[:, 3, 5]], dim=-1)
    torch.testing.assert_close(y[:, 1, 2], merge.reduction(merge.norm(block)))
    # the bottom-right block of an odd map holds one real token and three zeros
    corner = torch.cat([x[:, 4, 6], torch.zeros(2, 9, dtype=torch.float64)], dim=-1)
    torch.testing.assert_close(y[:, 2, 3], merge.reduction(merge.norm(corner)))


@pytest.mark.parametrize("H, W", [(14, 20), (9, 13), (1, 1)])
def test_swin_stages_output_shapes(H, W):
    dims, depths, heads = (8, 16, 24), (2, 1, 2), (2, 4, 3)
    stages = SwinStages(5, dims=dims, depths=depths, heads=heads, window_size=3)
    outs = stages(torch.randn(2, H, W, 5))
    expected_sizes = [(H, W)]
    for _ in dims[1:]:
        expected_sizes.append((math.ceil(expected_sizes[-1][0] / 2), math.ceil(expected_sizes[-1][1] / 2)))
    assert [tuple(o.shape) for o in outs] == [(2, h, w, c) for (h, w), c in zip(expected_sizes, dims)]
    shifts = [blk.attn.shift_size for blk in stages.stages[0][1:]]
    assert shifts == [0, 1]  # alternating 0, window // 2
    assert isinstance(stages.stages[1][0], PatchMerging)


def test_swin_stages_rejects_inconsistent_config():
    with pytest.raises(ValueError, match="dims, depths and heads"):
        SwinStages(8, dims=(8, 16), depths=(2,), heads=(2, 4))
    with pytest.raises(ValueError, match="n_heads"):
        SwinStages(8, dims=(8, 16), depths=(1, 1), heads=(3, 4))
    with pytest.raises(ValueError, match=r"depths\[1\]"):
        SwinStages(8, dims=(8, 16), depths=(1, 0), heads=(2, 4))


# ----------------------------------------------------------------------------- CUDA
@pytest.mark.gpu
@pytest.mark.parametrize("impl", optimised("shifted_window"))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize(
    "p",
    [
        dict(B=2, heads=3, H=9, W=7, d=5, window=4, shift=2, bias=True, seed=1),
        dict(B=2, heads=8, H=60, W=80, d=32, window=7, shift=3, bias=True, seed=2),  # YCB-V-like
        dict(B=1, heads=4, H=28, W=28, d=32, window=7, shift=0, bias=False, seed=3),  # no mask
    ],
)
def test_cuda_matches_reference_forward_and_backward(impl, dtype, p):
    q, k, v, table = (
        t.cuda() for t in make_inputs(p["B"], p["heads"], p["H"], p["W"], p["d"], p["window"], True, p["seed"], dtype)
    )
    table = table * 0.1 if p["bias"] else None
    w, s = p["window"], p["shift"]
    require("shifted_window", impl, dict(q=q, k=k, v=v, rel_pos_bias=table))
    out = shifted_window_attention(q, k, v, w, s, table, impl=impl)
    expected = shifted_window_attention(q, k, v, w, s, table, impl="reference")
    torch.testing.assert_close(out, expected, **tolerance(impl, dtype))
    if dtype == torch.float32:
        inputs = [t.requires_grad_() for t in (q, k, v) + ((table,) if table is not None else ())]
        grad_out = torch.randn_like(out)

        def grads(impl):
            out = shifted_window_attention(*inputs[:3], w, s, inputs[3] if table is not None else None, impl=impl)
            return torch.autograd.grad(out, inputs, grad_out)

        for a, b in zip(grads(impl), grads("reference")):
            # the bias gradient sums over every window and image: compare it relative to its size
            torch.testing.assert_close(a, b, atol=1e-4 * b.abs().max().item() + 1e-5, rtol=1e-4)
