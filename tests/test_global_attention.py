"""Global attention: implementations against a per-query definition and each other, masks,
gradients, input errors, and the GlobalAttention module."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from registry_cases import implementations, optimised, require
from registry_cases import tolerance as registry_tolerance

from attnops.global_attention import GlobalAttention, global_attention
from attnops.registry import UnknownImplementationError, select

IMPLS = implementations("global")  # every registered implementation, plugins included


def tolerance(impl: str, dtype: torch.dtype) -> dict[str, float]:
    return registry_tolerance("global", impl, dtype)


def supported(impl, q, k, v, mask=None):
    """Skip unless ``impl`` runs these inputs (its own reasons); returns them as a dict."""
    inputs = dict(q=q, k=k, v=v, key_padding_mask=mask)
    require("global", impl, inputs)
    return inputs


@st.composite
def problems(draw):
    return dict(
        B=draw(st.integers(1, 3)),
        heads=draw(st.integers(1, 3)),
        Nq=draw(st.integers(1, 9)),
        Nk=draw(st.integers(1, 9)),
        d=draw(st.integers(1, 8)),
        mask=draw(st.sampled_from(["none", "some", "some and one image all padding"])),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def make_inputs(p, dtype=torch.float64):
    gen = torch.Generator().manual_seed(p["seed"])
    q = torch.randn(p["B"], p["heads"], p["Nq"], p["d"], generator=gen, dtype=dtype)
    k, v = (torch.randn(p["B"], p["heads"], p["Nk"], p["d"], generator=gen, dtype=dtype) for _ in range(2))
    mask = None
    if p["mask"] != "none":
        mask = torch.rand(p["B"], p["Nk"], generator=gen) < 0.4
        if p["mask"] == "some and one image all padding":
            mask[0] = True
    return q, k, v, mask


def per_query_definition(q, k, v, mask):
    """Ground truth, one query at a time: exp(q·k/√d) over the unmasked keys, normalised;
    an image with no unmasked key gets zeros (the documented convention)."""
    B, heads, Nq, d = q.shape
    out = torch.zeros_like(q)
    for b in range(B):
        keys = [j for j in range(k.shape[2]) if mask is None or not mask[b, j]]
        if not keys:
            continue
        for i in range(Nq):
            scores = torch.einsum("hd,hnd->hn", q[b, :, i], k[b][:, keys]) / math.sqrt(d)
            weights = torch.exp(scores - scores.max(dim=-1, keepdim=True).values)
            weights = weights / weights.sum(dim=-1, keepdim=True)
            out[b, :, i] = torch.einsum("hn,hnd->hd", weights, v[b][:, keys])
    return out


@pytest.mark.parametrize("impl", IMPLS)
@given(p=problems())
def test_matches_per_query_definition(impl, p):
    q, k, v, mask = make_inputs(p)
    supported(impl, q, k, v, mask)
    out = global_attention(q, k, v, mask, impl=impl)
    torch.testing.assert_close(out, per_query_definition(q, k, v, mask), **tolerance(impl, torch.float64))


@pytest.mark.parametrize("impl", optimised("global"))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@given(p=problems())
def test_matches_reference(impl, dtype, p):
    q, k, v, mask = make_inputs(p, dtype)
    supported(impl, q, k, v, mask)
    out = global_attention(q, k, v, mask, impl=impl)
    expected = global_attention(q, k, v, mask, impl="reference")
    torch.testing.assert_close(out, expected, **tolerance(impl, dtype))


@pytest.mark.parametrize("impl", IMPLS)
def test_all_padding_image_gives_zeros_and_zero_gradients(impl):
    p = dict(B=3, heads=2, Nq=4, Nk=6, d=5, mask="some", seed=3)
    q, k, v, mask = make_inputs(p)
    mask[1] = True
    mask[2] = False
    q, k, v = (t.requires_grad_() for t in (q, k, v))
    supported(impl, q, k, v, mask)
    out = global_attention(q, k, v, mask, impl=impl)
    assert torch.equal(out[1], torch.zeros_like(out[1]))
    assert out.isfinite().all()
    out.square().sum().backward()
    for t in (q, k, v):
        assert t.grad.isfinite().all()
        assert torch.equal(t.grad[1], torch.zeros_like(t.grad[1]))
        assert t.grad[2].abs().sum() > 0


@pytest.mark.parametrize("impl", IMPLS)
@given(p=problems())
def test_masked_keys_do_not_matter(impl, p):
    q, k, v, mask = make_inputs(p)
    if mask is None:
        mask = torch.zeros(p["B"], p["Nk"], dtype=torch.bool)
    mask[:, 0] = True  # at least one masked key per image
    supported(impl, q, k, v, mask)
    expected = global_attention(q, k, v, mask, impl=impl)
    scale = 1e3 * torch.rand(mask.shape, dtype=q.dtype)[:, None, :, None] + 1.0
    hidden = mask[:, None, :, None]
    k2, v2 = torch.where(hidden, k * scale, k), torch.where(hidden, v * scale, v)
    torch.testing.assert_close(global_attention(q, k2, v2, mask, impl=impl), expected, **tolerance(impl, torch.float64))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mask", ["none", "some", "some and one image all padding"])
def test_gradcheck(impl, mask):
    p = dict(B=2, heads=2, Nq=2, Nk=4, d=2, mask=mask, seed=11)
    q, k, v, key_padding_mask = make_inputs(p)
    args = [t.requires_grad_() for t in (q, k, v)]
    supported(impl, *args, key_padding_mask)
    assert torch.autograd.gradcheck(lambda q, k, v: global_attention(q, k, v, key_padding_mask, impl=impl), args)


def good_args():
    p = dict(B=2, heads=2, Nq=3, Nk=5, d=4, mask="some", seed=0)
    q, k, v, mask = make_inputs(p)
    return dict(q=q, k=k, v=v, key_padding_mask=mask)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize(
    "name, bad",
    [
        ("q", torch.randn(2, 3, 4, dtype=torch.float64)),  # rank 3
        ("k", torch.randn(2, 2, 5, 4, 1, dtype=torch.float64)),  # rank 5
        ("k", torch.randn(2, 2, 5, 3, dtype=torch.float64)),  # d differs from q
        ("k", torch.randn(1, 2, 5, 4, dtype=torch.float64)),  # batch differs
        ("v", torch.randn(2, 2, 6, 4, dtype=torch.float64)),  # Nk differs from k
        ("v", torch.randint(0, 3, (2, 2, 5, 4))),  # integer
        ("k", torch.randn(2, 2, 5, 4, dtype=torch.float32)),  # dtype differs from q
        ("k", torch.randn(2, 2, 0, 4, dtype=torch.float64)),  # no keys
        ("v", torch.randn(2, 2, 5, 4, dtype=torch.float64, device="meta")),  # other device
        ("key_padding_mask", torch.zeros(2, 5)),  # float, not bool
        ("key_padding_mask", torch.zeros(2, 4, dtype=torch.bool)),  # wrong Nk
        ("key_padding_mask", torch.zeros(2, 1, 5, dtype=torch.bool)),  # rank
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(impl, name, bad):
    args = good_args()
    args[name] = bad
    # the message starts with the argument's name (a device mix names every tensor's device)
    pattern = rf"{name} on meta" if getattr(bad, "is_meta", False) else rf"^{name} "
    with pytest.raises(ValueError, match=pattern) as info:
        global_attention(**args, impl=impl)
    assert "got" in str(info.value)  # says what was given


def test_auto_picks_sdpa_and_names_are_checked():
    args = good_args()
    assert select("global", "auto", args).name == "sdpa"
    with pytest.raises(UnknownImplementationError, match="no_such_impl"):
        global_attention(**args, impl="no_such_impl")
    with pytest.raises(UnknownImplementationError):
        GlobalAttention(8, 2, impl="no_such_impl")
    with pytest.raises(ValueError, match="n_heads"):
        GlobalAttention(8, 3)


# ----------------------------------------------------------------------------- module
def make_module(d_model=12, n_heads=3, seed=0):
    torch.manual_seed(seed)
    module = GlobalAttention(d_model, n_heads).double()
    for proj in (module.q_proj, module.k_proj, module.v_proj, module.out_proj):
        torch.nn.init.normal_(proj.bias)  # non-zero biases, so the test sees them
    return module


@pytest.mark.parametrize("impl", optimised("global"))
def test_module_reference_and_optimised_agree(impl):
    module = make_module()
    query, memory = torch.randn(2, 5, 12, dtype=torch.float64), torch.randn(2, 7, 12, dtype=torch.float64)
    mask = torch.rand(2, 7) < 0.5
    mask[:, 0] = False
    supported(impl, *(torch.empty(2, 3, 5, 4, dtype=torch.float64, requires_grad=True) for _ in range(3)), mask)
    module.impl = "reference"
    expected = module(query, memory, key_padding_mask=mask), module(query)
    module.impl = impl
    out = module(query, memory, key_padding_mask=mask), module(query)
    for a, b in zip(out, expected):
        torch.testing.assert_close(a, b, **tolerance(impl, torch.float64))


@pytest.mark.parametrize("impl", IMPLS)
def test_module_matches_nn_multihead_attention(impl):
    """Same weights in torch's nn.MultiheadAttention: same outputs, same mask convention."""
    module = make_module()
    module.impl = impl
    supported(impl, *(torch.empty(2, 3, 5, 4, dtype=torch.float64, requires_grad=True) for _ in range(3)))
    mha = torch.nn.MultiheadAttention(12, 3, batch_first=True).double()
    with torch.no_grad():
        mha.in_proj_weight.copy_(torch.cat([module.q_proj.weight, module.k_proj.weight, module.v_proj.weight]))
        mha.in_proj_bias.copy_(torch.cat([module.q_proj.bias, module.k_proj.bias, module.v_proj.bias]))
        mha.out_proj.weight.copy_(module.out_proj.weight)
        mha.out_proj.bias.copy_(module.out_proj.bias)
    query = torch.randn(2, 5, 12, dtype=torch.float64)
    key, value = torch.randn(2, 7, 12, dtype=torch.float64), torch.randn(2, 7, 12, dtype=torch.float64)
    mask = torch.rand(2, 7) < 0.5
    mask[:, 3] = False  # nn.MultiheadAttention gives NaN for all-padding images
    expected = mha(query, key, value, key_padding_mask=mask, need_weights=False)[0]
    torch.testing.assert_close(module(query, key, value, mask), expected)
    # defaults: key = query (self-attention), value = key
    torch.testing.assert_close(module(query), mha(query, query, query, need_weights=False)[0])
    torch.testing.assert_close(module(query, key), mha(query, key, key, need_weights=False)[0])


def test_module_rejects_bad_input():
    module = make_module()
    with pytest.raises(ValueError, match="query"):
        module(torch.randn(2, 5, 8, dtype=torch.float64))
    with pytest.raises(ValueError, match="key"):
        module(torch.randn(2, 5, 12, dtype=torch.float64), torch.randn(2, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match="value"):
        module(
            torch.randn(2, 5, 12, dtype=torch.float64),
            torch.randn(2, 7, 12, dtype=torch.float64),
            torch.randn(2, 6, 12, dtype=torch.float64),
        )


# ----------------------------------------------------------------------------- CUDA
@pytest.mark.gpu
@pytest.mark.parametrize("impl", optimised("global"))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize(
    "p",
    [
        dict(B=2, heads=3, Nq=7, Nk=9, d=5, mask="some and one image all padding", seed=1),
        dict(B=2, heads=8, Nq=1200, Nk=1200, d=32, mask="some", seed=2),  # YCB-V-like
        dict(B=1, heads=8, Nq=60, Nk=1200, d=32, mask="none", seed=3),  # decoder cross-attention
    ],
)
def test_cuda_matches_reference_forward_and_backward(impl, dtype, p):
    q, k, v, mask = (t.cuda() if t is not None else None for t in make_inputs(p, dtype))
    supported(impl, q, k, v, mask)
    out = global_attention(q, k, v, mask, impl=impl)
    torch.testing.assert_close(out, global_attention(q, k, v, mask, impl="reference"), **tolerance(impl, dtype))
    if dtype == torch.float32:
        inputs = [t.requires_grad_() for t in (q, k, v)]
        grad_out = torch.randn_like(out)
        grads = [
            torch.autograd.grad(global_attention(*inputs, mask, impl=i), inputs, grad_out) for i in ("reference", impl)
        ]
        for a, b in zip(*grads):
            torch.testing.assert_close(a, b, **tolerance(impl, dtype))
