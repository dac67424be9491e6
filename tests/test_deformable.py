"""Multi-scale deformable attention: implementations against the reference, gradients,
input validation, and the ``MSDeformAttn`` module."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from registry_cases import implementations, optimised, require, tolerance
from torch.utils._python_dispatch import TorchDispatchMode

import attnops
from attnops.deformable import MSDeformAttn, ms_deform_attn, ms_deform_attn_reference
from attnops.deformable.inputs import check_ms_deform_inputs, level_start_index_from_shapes

IMPLS = implementations("deformable")  # every registered implementation, plugins included


def tolerances(impl: str, dtype: torch.dtype) -> dict:
    return tolerance("deformable", impl, dtype)


def supported(impl, value, shapes, starts, locations, weights, grad=True):
    """Skip unless ``impl`` runs these inputs (with its own reasons)."""
    inputs = dict(
        value=value,
        spatial_shapes=shapes,
        level_start_index=starts,
        sampling_locations=locations,
        attention_weights=weights,
    )
    with torch.set_grad_enabled(grad):
        if grad:
            inputs = {
                k: v.detach().requires_grad_() if isinstance(v, torch.Tensor) and v.is_floating_point() else v
                for k, v in inputs.items()
            }
        require("deformable", impl, inputs)


# --------------------------------------------------------------------------- inputs
@st.composite
def problems(draw, max_side: int = 7):
    """Sizes of a small random problem: odd sides, 1 head, several levels, D not 2**k."""
    levels = draw(st.integers(1, 3))
    shapes = [(draw(st.integers(1, max_side)), draw(st.integers(1, max_side))) for _ in range(levels)]
    return {
        "shapes": shapes,
        "B": draw(st.integers(1, 2)),
        "Q": draw(st.integers(1, 6)),
        "M": draw(st.integers(1, 3)),
        "D": draw(st.integers(1, 6)),
        "P": draw(st.integers(1, 3)),
        "seed": draw(st.integers(0, 2**31 - 1)),
    }


def make_inputs(shapes, B, Q, M, D, P, seed, dtype=torch.float64, device="cpu", grid_aligned=False):
    """Random value, locations in [-0.2, 1.2] (some outside the image) and positive weights.

    ``grid_aligned`` keeps every location's fractional pixel position in [0.1, 0.9], away
    from the pixel boundaries where bilinear sampling is not differentiable (gradcheck).
    """
    g = torch.Generator().manual_seed(seed)
    L, S = len(shapes), sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g, dtype=dtype)
    if grid_aligned:
        size = torch.tensor([[w, h] for h, w in shapes], dtype=dtype).view(L, 1, 2)
        low, high = -0.2 * size - 0.5, 1.2 * size - 0.5  # pixel coordinates of [-0.2, 1.2]
        cell = torch.floor(low + torch.rand(B, Q, M, L, P, 2, generator=g, dtype=dtype) * (high - low))
        pixel = cell + 0.1 + 0.8 * torch.rand(B, Q, M, L, P, 2, generator=g, dtype=dtype)
        locations = (pixel + 0.5) / size
    else:
        locations = torch.rand(B, Q, M, L, P, 2, generator=g, dtype=dtype) * 1.4 - 0.2
    weights = torch.rand(B, Q, M, L, P, generator=g, dtype=dtype) + 0.05  # never zero
    starts = level_start_index_from_shapes(shapes, torch.device("cpu"))
    to = dict(device=device)
    return (
        value.to(**to),
        torch.tensor(shapes, **to),
        starts.to(**to),
        locations.to(**to),
        weights.to(**to),
    )


def forward_and_grads(impl, value, shapes, starts, locations, weights, seed=0):
    """Output and d(<out, G>)/d(value, locations, weights) for a fixed random G."""
    inputs = [t.detach().clone().requires_grad_() for t in (value, locations, weights)]
    out = ms_deform_attn(inputs[0], shapes, starts, inputs[1], inputs[2], impl=impl)
    # drawn in float64 whatever out's dtype, so every dtype sees the same G
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    grads = torch.autograd.grad(out, inputs, g.to(out.device, out.dtype))
    return out.detach(), grads


# --------------------------------------------------------------------------- correctness
@given(problems())
def test_torch_matches_reference_float64(p):
    inputs = make_inputs(**p)
    want, want_grads = forward_and_grads("reference", *inputs)
    got, got_grads = forward_and_grads("torch", *inputs)
    tol = tolerances("torch", torch.float64)
    torch.testing.assert_close(got, want, **tol)
    for name, g, w in zip(("value", "sampling_locations", "attention_weights"), got_grads, want_grads):
        torch.testing.assert_close(g, w, **tol, msg=lambda m, name=name: f"grad {name}: {m}")


@pytest.mark.parametrize("impl", IMPLS)
@given(problems())
def test_float32_matches_float64_reference(impl, p):
    inputs64 = make_inputs(**p)
    want, want_grads = forward_and_grads("reference", *inputs64)
    inputs32 = [t.float() if t.is_floating_point() else t for t in inputs64]
    supported(impl, *inputs32)
    got, got_grads = forward_and_grads(impl, *inputs32)
    assert got.dtype == torch.float32
    tol = tolerances(impl, torch.float32)
    torch.testing.assert_close(got.double(), want, **tol)
    # location gradients scale with the level size (d pix / d loc = W): relative tolerance
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g.double(), w, atol=tol["atol"] * 10, rtol=tol["rtol"] * 10)


@pytest.mark.parametrize("impl", IMPLS)
@settings(max_examples=6)
@given(problems(max_side=4))
def test_gradcheck_float64(impl, p):
    p = {**p, "Q": min(p["Q"], 3), "D": min(p["D"], 3)}
    value, shapes, starts, locations, weights = make_inputs(**p, grid_aligned=True)
    supported(impl, value, shapes, starts, locations, weights)
    args = [t.clone().requires_grad_() for t in (value, locations, weights)]
    assert torch.autograd.gradcheck(lambda v, l, w: ms_deform_attn(v, shapes, starts, l, w, impl=impl), args), impl


def test_gradcheck_torch_out_of_range_points():
    # Points entirely outside every level: output and all gradients are exactly zero.
    value, shapes, starts, locations, weights = make_inputs([(3, 4), (2, 3)], 1, 4, 2, 3, 2, seed=1)
    locations = torch.where(torch.rand_like(locations) < 0.5, locations - 3.0, locations + 3.0)
    out, grads = forward_and_grads("torch", value, shapes, starts, locations, weights)
    assert torch.count_nonzero(out) == 0
    assert all(torch.count_nonzero(g) == 0 for g in grads)


@pytest.mark.parametrize("impl", IMPLS)
@given(problems())
def test_spatial_shapes_list_tensor_and_missing_start_index_agree(impl, p):
    value, shapes, starts, locations, weights = make_inputs(**p)
    as_list = [tuple(s) for s in shapes.tolist()]
    supported(impl, value, shapes, starts, locations, weights, grad=False)
    want = ms_deform_attn(value, shapes, starts, locations, weights, impl=impl)
    for shapes_form, starts_form in ((as_list, starts), (as_list, None), (tuple(as_list), None), (shapes, None)):
        got = ms_deform_attn(value, shapes_form, starts_form, locations, weights, impl=impl)
        torch.testing.assert_close(got, want, atol=0, rtol=0)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_value_with_float32_locations(impl, dtype):
    # As autocast produces: bf16/fp16 value, fp32 locations and weights -> value's dtype.
    value, shapes, starts, locations, weights = make_inputs([(5, 7), (3, 3)], 2, 9, 2, 8, 3, seed=2)
    want = ms_deform_attn_reference(value, shapes, starts, locations, weights)
    inputs = [value.to(dtype).requires_grad_(), locations.float().requires_grad_(), weights.float().requires_grad_()]
    supported(impl, inputs[0], shapes, starts, inputs[1], inputs[2])
    got = ms_deform_attn(inputs[0], shapes, starts, inputs[1], inputs[2], impl=impl)
    assert got.dtype == dtype
    torch.testing.assert_close(got.double(), want, **tolerances(impl, dtype))
    got.float().square().sum().backward()
    assert [t.grad.dtype for t in inputs] == [dtype, torch.float32, torch.float32]


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_torch_low_precision_matches_float64_reference(dtype):
    value, shapes, starts, locations, weights = make_inputs([(6, 5), (3, 2), (1, 1)], 1, 11, 3, 5, 2, seed=3)
    low = [t.to(dtype) for t in (value, locations, weights)]
    want = ms_deform_attn_reference(*(t.double() for t in low[:1]), shapes, starts, *(t.double() for t in low[1:]))
    got = ms_deform_attn(low[0], shapes, starts, low[1], low[2], impl="torch")
    assert got.dtype == dtype
    torch.testing.assert_close(got.double(), want, **tolerances("torch", dtype))


def test_torch_int64_index_path(monkeypatch):
    # Tables or corner counts past 2**31 switch to int64 indices; force it on a small problem.
    from attnops.deformable import torch as torch_cpu  # the "torch" implementation's module

    monkeypatch.setattr(torch_cpu, "_INT32_LIMIT", 10)
    torch_cpu._geometry.cache_clear()
    try:
        inputs = make_inputs([(5, 6), (2, 3)], 2, 4, 2, 3, 2, seed=13)
        want, want_grads = forward_and_grads("reference", *inputs)
        got, got_grads = forward_and_grads("torch", *inputs)
    finally:
        torch_cpu._geometry.cache_clear()
    torch.testing.assert_close(got, want, **tolerances("torch", torch.float64))
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g, w, **tolerances("torch", torch.float64))


@pytest.mark.parametrize("queries_per_piece", [1, 2, 5])
def test_torch_pieces_agree_with_reference(monkeypatch, queries_per_piece):
    # The index arithmetic runs in pieces of whole queries (several batch elements per piece
    # when Q is small); force small pieces so every split is exercised, with and without grad.
    from attnops.deformable import torch as torch_cpu  # the "torch" implementation's module

    shapes, B, Q, M, D, P = [(4, 5), (2, 3)], 3, 2 if queries_per_piece == 5 else 5, 2, 3, 2
    monkeypatch.setattr(torch_cpu, "_CHUNK_ENTRIES", queries_per_piece * M * 4 * len(shapes) * P)
    inputs = make_inputs(shapes, B, Q, M, D, P, seed=14)
    want, want_grads = forward_and_grads("reference", *inputs)
    got, got_grads = forward_and_grads("torch", *inputs)
    with torch.no_grad():
        inference = ms_deform_attn(*inputs, impl="torch")
    tol = tolerances("torch", torch.float64)
    torch.testing.assert_close(got, want, **tol)
    torch.testing.assert_close(inference, want, **tol)
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g, w, **tol)


def test_torch_backward_is_deterministic():
    inputs = make_inputs([(9, 11), (4, 6)], 2, 40, 2, 5, 4, seed=4, dtype=torch.float32)
    (_, first), (_, second) = (forward_and_grads("torch", *inputs) for _ in range(2))
    assert all(torch.equal(a, b) for a, b in zip(first, second))


@pytest.mark.parametrize("impl", IMPLS)
def test_no_queries(impl):
    value, shapes, starts, locations, weights = make_inputs([(3, 4)], 2, 0, 2, 3, 2, seed=15)
    supported(impl, value, shapes, starts, locations, weights)
    out, grads = forward_and_grads(impl, value, shapes, starts, locations, weights)
    assert out.shape == (2, 0, 6) and torch.count_nonzero(grads[0]) == 0


def test_nan_location_gives_nan_like_grid_sample():
    value, shapes, starts, locations, weights = make_inputs([(4, 5)], 1, 3, 1, 2, 2, seed=5)
    locations[0, 1, 0, 0, 0, 0] = float("nan")
    want = ms_deform_attn(value, shapes, starts, locations, weights, impl="reference")
    got = ms_deform_attn(value, shapes, starts, locations, weights, impl="torch")
    assert want[0, 1].isnan().all() and not want[0, 0].isnan().any()
    torch.testing.assert_close(got, want, equal_nan=True, **tolerances("torch", torch.float64))


# --------------------------------------------------------------------------- memory
class LargestTensor(TorchDispatchMode):
    """Records the largest numel any aten op returns while active (forward and backward)."""

    def __init__(self):
        super().__init__()
        self.largest = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor):
                # a sparse tensor holds its nonzeros, not its dense size
                held = t.numel() if t.layout == torch.strided else t.values().numel()
                self.largest = max(self.largest, held)
        return out


def test_torch_never_materialises_gathered_samples():
    # Q*M*L*P*D (one gathered row per point, let alone the 4 corners) dwarfs every tensor
    # "torch" needs: the padded table, the 4*Q*M*L*P corner indices and weights.
    shapes, B, Q, M, D, P = [(6, 7), (3, 4)], 1, 200, 2, 16, 4
    L = len(shapes)
    gathered = B * Q * M * L * P * D
    inputs = make_inputs(shapes, B, Q, M, D, P, seed=6, dtype=torch.float32)
    for impl, should_fit in (("reference", False), ("torch", True)):
        with LargestTensor() as probe:
            forward_and_grads(impl, *inputs)
        # the probe is honest: the reference stacks all samples, (B*M, D, Q, L, P)
        assert (probe.largest < gathered) == should_fit, (impl, probe.largest, gathered)


# --------------------------------------------------------------------------- dispatch
def test_auto_dispatch_and_unknown_impl():
    inputs = make_inputs([(3, 3)], 1, 2, 1, 2, 1, seed=7)
    assert attnops.select("deformable", "auto", {"value": inputs[0]}).name == "torch"
    with pytest.raises(attnops.UnknownImplementationError, match="known: 'auto'"):
        ms_deform_attn(*inputs, impl="nope")
    assert "deformable" in attnops.list_operators()
    assert attnops.get("deformable").module is MSDeformAttn


# --------------------------------------------------------------------------- validation
def _good():
    return list(make_inputs([(3, 4), (2, 2)], 2, 5, 2, 3, 2, seed=8))


def _replace(i, make):
    def mutate(args):
        args[i] = make(args)
        return args

    return mutate


BAD_INPUTS = {
    "value rank": (_replace(0, lambda a: a[0][0]), "value"),
    "value not float": (_replace(0, lambda a: a[0].long()), "value"),
    "value heads": (_replace(0, lambda a: a[0][:, :, :1]), "sampling_locations"),
    "value batch": (_replace(0, lambda a: a[0][:1]), "sampling_locations"),
    "value tokens": (_replace(0, lambda a: a[0][:, 1:]), "spatial_shapes"),
    "shapes float": (_replace(1, lambda a: a[1].double()), "spatial_shapes"),
    "shapes rank": (_replace(1, lambda a: a[1].view(-1)), "spatial_shapes"),
    "shapes columns": (_replace(1, lambda a: torch.cat([a[1], a[1][:, :1]], 1)), "spatial_shapes"),
    "shapes list of floats": (_replace(1, lambda a: [(3.0, 4.0), (2.0, 2.0)]), "spatial_shapes[0]"),
    "shapes list wrong sum": (_replace(1, lambda a: [(3, 4), (2, 3)]), "spatial_shapes"),
    "shapes list not pairs": (_replace(1, lambda a: [(3, 4, 1), (2, 2)]), "spatial_shapes[0]"),
    "shapes list empty": (_replace(1, lambda a: []), "spatial_shapes"),
    "shapes not positive": (_replace(1, lambda a: [(3, 4), (0, 2), (1, 4)]), "spatial_shapes[1]"),
    "shapes a string": (_replace(1, lambda a: "3x4"), "spatial_shapes"),
    "start index float": (_replace(2, lambda a: a[2].float()), "level_start_index"),
    "start index length": (_replace(2, lambda a: a[2][:1]), "level_start_index"),
    "start index rank": (_replace(2, lambda a: a[2].view(1, -1)), "level_start_index"),
    "locations rank": (_replace(3, lambda a: a[3][..., 0]), "sampling_locations"),
    "locations last dim": (_replace(3, lambda a: a[3][..., :1]), "sampling_locations"),
    "locations levels": (_replace(3, lambda a: a[3][:, :, :, :1]), "sampling_locations"),
    "locations int": (_replace(3, lambda a: a[3].long()), "sampling_locations"),
    "weights rank": (_replace(4, lambda a: a[4][..., 0]), "attention_weights"),
    "weights points": (_replace(4, lambda a: a[4][..., :1]), "attention_weights"),
    "weights queries": (_replace(4, lambda a: a[4][:, :1]), "attention_weights"),
    "weights int": (_replace(4, lambda a: a[4].long()), "attention_weights"),
    "weights meta device": (_replace(4, lambda a: a[4].to("meta")), "attention_weights on meta"),
    "shapes meta device": (_replace(1, lambda a: a[1].to("meta")), "spatial_shapes must be on"),
}


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_inputs_raise_value_error_naming_the_argument(case, impl):
    mutate, name = BAD_INPUTS[case]
    args = mutate(_good())
    with pytest.raises(ValueError, match=r"(?i)" + name.replace("[", r"\[").replace("]", r"\]")) as err:
        check_ms_deform_inputs(*args)
    assert "got" in str(err.value)  # says what was given
    with pytest.raises(ValueError):
        ms_deform_attn(*args, impl=impl)


# --------------------------------------------------------------------------- module
def test_module_init_matches_deformable_detr():
    m = MSDeformAttn(d_model=32, n_levels=3, n_heads=8, n_points=4)
    M, L, P = 8, 3, 4
    assert torch.count_nonzero(m.sampling_offsets.weight) == 0
    bias = m.sampling_offsets.bias.view(M, L, P, 2)
    for h in range(M):
        theta = 2 * math.pi * h / M
        direction = torch.tensor([math.cos(theta), math.sin(theta)])
        direction = direction / direction.abs().max()  # on the unit square
        for i in range(P):
            for lvl in range(L):
                torch.testing.assert_close(bias[h, lvl, i], direction * (i + 1))
    # uniform attention at the start, for any query
    q = torch.randn(2, 5, 32)
    attn = F.softmax(m.attention_weights(q).view(2, 5, M, L * P), -1)
    torch.testing.assert_close(attn, torch.full_like(attn, 1 / (L * P)))
    for proj in (m.value_proj, m.output_proj):
        assert torch.count_nonzero(proj.bias) == 0 and proj.weight.std() > 0


def _module_inputs(ref_dim, seed=9, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    shapes = [(5, 6), (3, 3)]
    S = sum(h * w for h, w in shapes)
    N, Lq, C = 2, 7, 12
    ref = torch.rand(N, Lq, len(shapes), 2, generator=g, dtype=dtype)
    if ref_dim == 4:
        ref = torch.cat([ref, 0.1 + 0.5 * torch.rand(N, Lq, len(shapes), 2, generator=g, dtype=dtype)], -1)
    return (
        torch.randn(N, Lq, C, generator=g, dtype=dtype),
        ref,
        torch.randn(N, S, C, generator=g, dtype=dtype),
        torch.tensor(shapes),
        level_start_index_from_shapes(shapes, torch.device("cpu")),
    )


def _randomise(m, seed=10):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return m


@pytest.mark.parametrize("ref_dim", [2, 4])
def test_module_matches_deformable_detr_formula(ref_dim):
    query, ref, x, shapes, starts = _module_inputs(ref_dim)
    m = _randomise(MSDeformAttn(d_model=12, n_levels=2, n_heads=3, n_points=2).double())
    mask = torch.rand(x.shape[:2], generator=torch.Generator().manual_seed(1)) < 0.2
    out = m(query, ref, x, shapes, starts, mask)
    assert out.shape == query.shape
    # Deformable DETR's MSDeformAttn.forward, written out
    N, Lq, _ = query.shape
    value = m.value_proj(x).masked_fill(mask[..., None], 0).view(N, -1, 3, 4)
    offsets = m.sampling_offsets(query).view(N, Lq, 3, 2, 2, 2)
    attn = F.softmax(m.attention_weights(query).view(N, Lq, 3, 4), -1).view(N, Lq, 3, 2, 2)
    if ref_dim == 2:
        wh = shapes.flip(-1).double()
        loc = ref[:, :, None, :, None, :] + offsets / wh[None, None, None, :, None, :]
    else:
        loc = ref[:, :, None, :, None, :2] + offsets / 2 * ref[:, :, None, :, None, 2:] * 0.5
    want = m.output_proj(ms_deform_attn_reference(value, shapes, starts, loc, attn))
    torch.testing.assert_close(out, want)


@pytest.mark.parametrize("impl", optimised("deformable"))
@pytest.mark.parametrize("ref_dim", [2, 4])
def test_module_impl_swap_gives_same_output_and_grads(ref_dim, impl):
    inputs = _module_inputs(ref_dim)
    probe = make_inputs([(5, 6), (3, 3)], 2, 7, 3, 4, 2, seed=9)
    supported(impl, *probe)
    results = []
    for impl_name in ("reference", impl):
        m = MSDeformAttn(d_model=12, n_levels=2, n_heads=3, n_points=2, impl=impl_name).double()
        _randomise(m)
        out = m(*inputs)
        grads = torch.autograd.grad(out.square().sum(), list(m.parameters()))
        results.append((out, grads))
    (out_a, grads_a), (out_b, grads_b) = results
    torch.testing.assert_close(out_a, out_b, **tolerances(impl, torch.float64))
    for a, b in zip(grads_a, grads_b):
        torch.testing.assert_close(a, b, **tolerances(impl, torch.float64))


def test_module_accepts_list_shapes_and_no_start_index():
    query, ref, x, shapes, starts = _module_inputs(2)
    m = MSDeformAttn(d_model=12, n_levels=2, n_heads=3, n_points=2).double()
    torch.testing.assert_close(m(query, ref, x, [(5, 6), (3, 3)], None), m(query, ref, x, shapes, starts))


def test_module_errors():
    with pytest.raises(ValueError, match="divisible by n_heads"):
        MSDeformAttn(d_model=10, n_heads=3)
    with pytest.raises(ValueError, match="unknown implementation 'nope'"):
        MSDeformAttn(impl="nope")
    with pytest.raises(ValueError, match="n_points"):
        MSDeformAttn(n_points=0)
    query, ref, x, shapes, starts = _module_inputs(2)
    m = MSDeformAttn(d_model=12, n_levels=2, n_heads=3, n_points=2).double()
    with pytest.raises(ValueError, match="reference_points"):
        m(query, torch.cat([ref, ref[..., :1]], -1), x, shapes, starts)
    with pytest.raises(ValueError, match="n_levels=2"):
        m(query, ref, x, shapes[:1], starts[:1])
    with pytest.raises(ValueError, match="input_padding_mask"):
        m(query, ref, x, shapes, starts, torch.zeros(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="d_model"):
        m(query[..., :6], ref, x, shapes, starts)


def test_module_impl_is_read_once():
    m = MSDeformAttn(d_model=12, n_levels=2, n_heads=3, n_points=2, impl="reference")
    assert m.impl == "reference" and "impl='reference'" in repr(m)


# --------------------------------------------------------------------------- CUDA
@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_torch_on_cuda_matches_reference(dtype):
    inputs = make_inputs([(9, 11), (5, 6), (2, 3)], 2, 33, 4, 8, 4, seed=11, device="cuda")
    low = [t.to(dtype) if t.is_floating_point() else t for t in inputs]
    # the reference sees the same (rounded) inputs, in float64
    want, want_grads = forward_and_grads("reference", *(t.double() if t.is_floating_point() else t for t in low))
    got, got_grads = forward_and_grads("torch", *low)
    tol = tolerances("torch", dtype)
    torch.testing.assert_close(got.double(), want, **tol)
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g.double(), w, atol=tol["atol"] * 10, rtol=tol["rtol"] * 10)


@pytest.mark.gpu
def test_no_host_sync_on_cuda_with_list_shapes():
    value, shapes, starts, locations, weights = make_inputs([(9, 11), (5, 6)], 1, 8, 2, 4, 2, seed=12, device="cuda")
    as_list = [tuple(s) for s in shapes.tolist()]
    ms_deform_attn(value, as_list, None, locations, weights, impl="torch")  # warm the caches
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        check_ms_deform_inputs(value, shapes, starts, locations, weights)  # CUDA tensor shapes
        args = [t.clone().requires_grad_() for t in (value, locations, weights)]
        out = ms_deform_attn(args[0], as_list, None, args[1], args[2], impl="torch")
        out.sum().backward()
    finally:
        torch.cuda.set_sync_debug_mode(0)


def test_near_bilinear_kink_marks_samples_at_integer_pixel_coordinates():
    from attnops.deformable.reference import near_bilinear_kink

    shapes = [(4, 8), (2, 3)]
    # 0.3 everywhere: pixel coordinates (1.9, 0.7) at level 0 and (0.4, 0.1) at level 1, no kink
    loc = torch.full((1, 3, 1, 2, 1, 2), 0.3, dtype=torch.float64)
    loc[0, 0, 0, 0, 0] = torch.tensor([(5 + 0.5) / 8, 0.3])  # x on the centre of pixel 5 of level 0
    loc[0, 1, 0, 1, 0] = torch.tensor([0.3, (1 + 0.5 + 5e-4) / 2])  # y 5e-4 px from a centre of level 1
    loc[0, 2, 0, 1, 0] = torch.tensor([0.3, (1 + 0.5 + 4e-3) / 2])  # y 4e-3 px away: outside eps
    got = near_bilinear_kink(loc, shapes)
    assert got.shape == (1, 3, 1, 2, 1)
    assert got.flatten().tolist() == [True, False, False, True, False, False]
    with pytest.raises(ValueError, match=r"\(B, Q, M, L, P, 2\) with L = 2 levels, got shape \(1, 3, 1, 1, 1, 2\)"):
        near_bilinear_kink(loc[:, :, :, :1], shapes)
