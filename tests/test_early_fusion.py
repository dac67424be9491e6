"""Early fusion (ViDT RAM): one softmax over patch + query keys, against global attention over
the concatenated keys; implementations against each other; gradients; input errors; modules."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from registry_cases import implementations, optimised, require
from registry_cases import tolerance as registry_tolerance

from attnops.early_fusion import EarlyFusionAttention, EarlyFusionBlock, early_fusion_attention
from attnops.global_attention import GlobalAttention, global_attention
from attnops.registry import UnknownImplementationError, select
from attnops.shifted_window import ShiftedWindowAttention

IMPLS = implementations("early_fusion")  # every registered implementation, plugins included


def tolerance(impl: str, dtype: torch.dtype) -> dict[str, float]:
    return registry_tolerance("early_fusion", impl, dtype)


@st.composite
def problems(draw):
    return dict(
        B=draw(st.integers(1, 3)),
        heads=draw(st.integers(1, 3)),
        No=draw(st.integers(1, 6)),
        Np=draw(st.integers(1, 12)),
        d=draw(st.integers(1, 6)),
        mask=draw(st.sampled_from(["none", "some", "some and one image all padding"])),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def make_inputs(p, dtype=torch.float64):
    gen = torch.Generator().manual_seed(p["seed"])
    B, h, No, Np, d = p["B"], p["heads"], p["No"], p["Np"], p["d"]
    q_obj, k_obj, v_obj = (torch.randn(B, h, No, d, generator=gen, dtype=dtype) for _ in range(3))
    k_patch, v_patch = (torch.randn(B, h, Np, d, generator=gen, dtype=dtype) for _ in range(2))
    mask = None
    if p["mask"] != "none":
        mask = torch.rand(B, Np, generator=gen) < 0.4
        if p["mask"] == "some and one image all padding":
            mask[0] = True  # the queries still see each other
    return dict(q_obj=q_obj, k_patch=k_patch, v_patch=v_patch, k_obj=k_obj, v_obj=v_obj, patch_padding_mask=mask)


def global_attention_over_concatenated_keys(q_obj, k_patch, v_patch, k_obj, v_obj, patch_padding_mask):
    """Ground truth: one softmax over concat(patch keys, query keys) is global attention."""
    mask = None
    if patch_padding_mask is not None:
        objects = torch.zeros(q_obj.shape[0], k_obj.shape[2], dtype=torch.bool)
        mask = torch.cat([patch_padding_mask, objects], dim=1)
    k, v = torch.cat([k_patch, k_obj], dim=2), torch.cat([v_patch, v_obj], dim=2)
    return global_attention(q_obj, k, v, mask, impl="reference")


@pytest.mark.parametrize("impl", IMPLS)
@given(p=problems())
def test_equals_global_attention_over_concatenated_keys(impl, p):
    args = make_inputs(p)
    require("early_fusion", impl, args)
    out = early_fusion_attention(**args, impl=impl)
    expected = global_attention_over_concatenated_keys(**args)
    torch.testing.assert_close(out, expected, **tolerance(impl, torch.float64))


@pytest.mark.parametrize("impl", optimised("early_fusion"))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@given(p=problems())
def test_matches_reference(impl, dtype, p):
    args = make_inputs(p, dtype)
    require("early_fusion", impl, args)
    out = early_fusion_attention(**args, impl=impl)
    expected = early_fusion_attention(**args, impl="reference")
    torch.testing.assert_close(out, expected, **tolerance(impl, dtype))


@pytest.mark.parametrize("impl", IMPLS)
@given(p=problems())
def test_masked_patches_do_not_matter(impl, p):
    args = make_inputs(p)
    mask = args["patch_padding_mask"]
    if mask is None:
        mask = args["patch_padding_mask"] = torch.zeros(p["B"], p["Np"], dtype=torch.bool)
    mask[:, 0] = True
    require("early_fusion", impl, args)
    expected = early_fusion_attention(**args, impl=impl)
    hidden = mask[:, None, :, None]
    scale = 1e3 * torch.rand(mask.shape, dtype=torch.float64)[:, None, :, None] + 1.0
    for name in ("k_patch", "v_patch"):
        args[name] = torch.where(hidden, args[name] * scale, args[name])
    torch.testing.assert_close(early_fusion_attention(**args, impl=impl), expected, **tolerance(impl, torch.float64))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mask", ["none", "some", "some and one image all padding"])
def test_gradcheck(impl, mask):
    args = make_inputs(dict(B=2, heads=2, No=2, Np=3, d=2, mask=mask, seed=5))
    mask_tensor = args.pop("patch_padding_mask")
    names = list(args)
    tensors = [args[n].requires_grad_() for n in names]
    require("early_fusion", impl, dict(zip(names, tensors)))

    def fn(*tensors):
        return early_fusion_attention(**dict(zip(names, tensors)), patch_padding_mask=mask_tensor, impl=impl)

    assert torch.autograd.gradcheck(fn, tensors)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize(
    "name, bad",
    [
        ("q_obj", torch.randn(2, 2, 3, dtype=torch.float64)),  # rank 3
        ("k_patch", torch.randn(2, 2, 5, 3, dtype=torch.float64)),  # d differs
        ("k_patch", torch.randn(2, 1, 5, 4, dtype=torch.float64)),  # heads differ
        ("v_patch", torch.randn(2, 2, 6, 4, dtype=torch.float64)),  # Np differs from k_patch
        ("k_obj", torch.randn(2, 2, 4, 4, dtype=torch.float64)),  # No differs from q_obj
        ("v_obj", torch.randn(1, 2, 3, 4, dtype=torch.float64)),  # batch differs
        ("v_obj", torch.randint(0, 3, (2, 2, 3, 4))),  # integer
        ("k_patch", torch.randn(2, 2, 5, 4, dtype=torch.float32)),  # dtype differs from q_obj
        ("v_patch", torch.randn(2, 2, 5, 4, dtype=torch.float64, device="meta")),  # other device
        ("patch_padding_mask", torch.zeros(2, 5, dtype=torch.long)),  # not bool
        ("patch_padding_mask", torch.zeros(2, 6, dtype=torch.bool)),  # wrong Np
        ("patch_padding_mask", torch.zeros(5, dtype=torch.bool)),  # rank
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(impl, name, bad):
    args = make_inputs(dict(B=2, heads=2, No=3, Np=5, d=4, mask="some", seed=0))
    args[name] = bad
    # the message starts with the argument's name (a device mix names every tensor's device)
    pattern = rf"{name} on meta" if getattr(bad, "is_meta", False) else rf"^{name} "
    with pytest.raises(ValueError, match=pattern) as info:
        early_fusion_attention(**args, impl=impl)
    assert "got" in str(info.value)


def test_auto_picks_sdpa_and_names_are_checked():
    args = make_inputs(dict(B=1, heads=2, No=3, Np=5, d=4, mask="some", seed=0))
    assert select("early_fusion", "auto", args).name == "sdpa"
    with pytest.raises(UnknownImplementationError, match="no_such_impl"):
        early_fusion_attention(**args, impl="no_such_impl")
    with pytest.raises(UnknownImplementationError):
        EarlyFusionAttention(8, 2, impl="no_such_impl")


# ----------------------------------------------------------------------------- modules
WINDOWS = [(None, 0), (3, 0), (3, 1), (4, 2)]


def set_impl(model: torch.nn.Module, impl: str) -> None:
    for m in model.modules():
        if isinstance(m, EarlyFusionAttention):
            m.impl = impl


def tokens(B=2, H=5, W=7, No=4, C=12, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return (
        torch.randn(B, H, W, C, generator=gen, dtype=torch.float64),
        torch.randn(B, No, C, generator=gen, dtype=torch.float64),
    )


@pytest.mark.parametrize("impl", optimised("early_fusion"))
@pytest.mark.parametrize("window_size, shift_size", WINDOWS)
@pytest.mark.parametrize("make", [EarlyFusionAttention, EarlyFusionBlock])
def test_module_reference_and_optimised_agree(impl, make, window_size, shift_size):
    torch.manual_seed(0)
    model = make(12, 3, window_size=window_size, shift_size=shift_size).double()
    patches, queries = tokens()
    require("early_fusion", impl, make_inputs(dict(B=1, heads=1, No=1, Np=1, d=1, mask="none", seed=0)))
    set_impl(model, "reference")
    expected = model(patches, queries)
    set_impl(model, impl)
    out = model(patches, queries)
    assert out[0].shape == patches.shape and out[1].shape == queries.shape
    for a, b in zip(out, expected):
        torch.testing.assert_close(a, b, **tolerance(impl, torch.float64))


@pytest.mark.parametrize("window_size, shift_size", WINDOWS)
def test_patch_side_is_plain_patch_self_attention(window_size, shift_size):
    """patches_out is what the global / shifted-window layer with the same weights gives,
    and the object queries do not change it."""
    torch.manual_seed(0)
    ram = EarlyFusionAttention(12, 3, window_size=window_size, shift_size=shift_size).double()
    patches, queries = tokens()
    if window_size is None:
        plain = GlobalAttention(12, 3).double()
        with torch.no_grad():
            for proj, w, b in zip(
                (plain.q_proj, plain.k_proj, plain.v_proj), ram.qkv.weight.chunk(3), ram.qkv.bias.chunk(3)
            ):
                proj.weight.copy_(w)
                proj.bias.copy_(b)
            plain.out_proj.load_state_dict(ram.proj.state_dict())
        expected = plain(patches.flatten(1, 2)).unflatten(1, patches.shape[1:3])
    else:
        plain = ShiftedWindowAttention(12, 3, window_size, shift_size).double()
        plain.load_state_dict(ram.state_dict())
        expected = plain(patches)
    out, _ = ram(patches, queries)
    torch.testing.assert_close(out, expected)
    out_other_queries, _ = ram(patches, torch.randn_like(queries))
    torch.testing.assert_close(out_other_queries, out)


@pytest.mark.parametrize("window_size, shift_size", WINDOWS)
def test_query_side_uses_the_shared_projection_and_one_softmax(window_size, shift_size):
    torch.manual_seed(0)
    ram = EarlyFusionAttention(12, 3, window_size=window_size, shift_size=shift_size).double()
    patches, queries = tokens()
    B, No, C = queries.shape
    everything = torch.cat([patches.flatten(1, 2), queries], dim=1)  # (B, Np + No, C)
    q, k, v = ram.qkv(everything).view(B, -1, 3, 3, C // 3).permute(2, 0, 3, 1, 4)  # (B, h, N, hd)
    attended = global_attention(q[:, :, -No:], k, v, impl="reference")  # (B, h, No, hd)
    expected = ram.proj(attended.transpose(1, 2).reshape(B, No, C))
    _, out = ram(patches, queries)
    torch.testing.assert_close(out, expected)


def test_block_trains_every_parameter():
    block = EarlyFusionBlock(8, 2, window_size=3, shift_size=1, mlp_ratio=2.0)
    patches, queries = torch.randn(2, 4, 5, 8), torch.randn(2, 3, 8)
    p, q = block(patches, queries)
    (p.square().sum() + q.square().sum()).backward()
    for name, param in block.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_module_rejects_bad_configuration_and_input():
    with pytest.raises(ValueError, match="shift_size"):
        EarlyFusionAttention(8, 2, window_size=None, shift_size=1)
    with pytest.raises(ValueError, match="shift_size"):
        EarlyFusionAttention(8, 2, window_size=3, shift_size=3)
    with pytest.raises(ValueError, match="window_size"):
        EarlyFusionBlock(8, 2, window_size=0)
    with pytest.raises(ValueError, match="n_heads"):
        EarlyFusionAttention(8, 3)
    ram = EarlyFusionAttention(8, 2, window_size=3)
    with pytest.raises(ValueError, match="^patches "):
        ram(torch.randn(2, 20, 8), torch.randn(2, 3, 8))
    with pytest.raises(ValueError, match="^queries "):
        ram(torch.randn(2, 4, 5, 8), torch.randn(2, 3, 6))
    with pytest.raises(ValueError, match="^queries "):
        ram(torch.randn(2, 4, 5, 8), torch.randn(3, 3, 8))


# ----------------------------------------------------------------------------- CUDA
@pytest.mark.gpu
@pytest.mark.parametrize("impl", optimised("early_fusion"))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize(
    "p",
    [
        dict(B=2, heads=3, No=5, Np=11, d=5, mask="some and one image all padding", seed=1),
        dict(B=2, heads=8, No=60, Np=1200, d=32, mask="some", seed=2),  # YCB-V-like
    ],
)
def test_cuda_matches_reference_forward_and_backward(impl, dtype, p):
    args = {n: (t.cuda() if t is not None else None) for n, t in make_inputs(p, dtype).items()}
    require("early_fusion", impl, args)
    out = early_fusion_attention(**args, impl=impl)
    torch.testing.assert_close(out, early_fusion_attention(**args, impl="reference"), **tolerance(impl, dtype))
    if dtype == torch.float32:
        mask = args.pop("patch_padding_mask")
        names = list(args)
        inputs = [args[n].requires_grad_() for n in names]
        grad_out = torch.randn_like(out)
        grads = [
            torch.autograd.grad(
                early_fusion_attention(**dict(zip(names, inputs)), patch_padding_mask=mask, impl=i), inputs, grad_out
            )
            for i in ("reference", impl)
        ]
        for a, b in zip(*grads):
            torch.testing.assert_close(a, b, **tolerance(impl, dtype))
