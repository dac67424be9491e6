"""Multi-scale deformable attention: implementations against the reference, gradients and
input validation (the ``MSDeformAttn`` module: ``test_deformable_module.py``)."""

from __future__ import annotations

import pytest
import torch
from deformable_cases import forward_and_grads, make_inputs, problems, supported, tolerances
from hypothesis import given, settings
from registry_cases import implementations
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

import attnops
from attnops.deformable import MSDeformAttn, ms_deform_attn, ms_deform_attn_reference
from attnops.deformable.inputs import check_ms_deform_inputs
from attnops.flops import ms_deform_attn_flops

IMPLS = implementations("deformable")  # every registered implementation, plugins included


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


def test_torch_backward_inf_value_stays_in_its_piece(monkeypatch):
    # The backward reuses one buffer for every piece's corner dots. An inf in value gives inf
    # dots for the points that touch it; the next piece (one query each here) must not see
    # them (sampled_addmm's beta=0 still computes 0 * old value, and 0 * inf is NaN).
    from attnops.deformable import torch as torch_cpu  # the "torch" implementation's module

    value, shapes, starts, locations, weights = make_inputs([(4, 4)], 1, 2, 1, 2, 1, seed=16)
    value[0, 0] = float("inf")  # pixel (0, 0)
    locations[0, 0] = 0.125  # query 0 samples the centre of pixel (0, 0) ...
    locations[0, 1] = 0.875  # ... query 1 that of pixel (3, 3), far from it
    monkeypatch.setattr(torch_cpu, "_CHUNK_ENTRIES", 4)  # one query a piece: 4 corners
    want, want_grads = forward_and_grads("reference", value, shapes, starts, locations, weights)
    got, got_grads = forward_and_grads("torch", value, shapes, starts, locations, weights)
    tol = tolerances("torch", torch.float64)
    torch.testing.assert_close(got[0, 1], want[0, 1], **tol)
    for g, w in zip(got_grads[1:], want_grads[1:]):  # locations, weights: query 1 is finite
        assert torch.isfinite(w[0, 1]).all()
        torch.testing.assert_close(g[0, 1], w[0, 1], **tol)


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


def test_torch_kernels_op_for_accelerators():
    """``attnops::ms_deform_attn_torch``, the op the ``"torch"`` implementation runs on CUDA (the
    main op's CUDA kernels being Triton's), checked on CPU tensors: reference values, gradcheck,
    opcheck (schema, fake kernel, autograd), FlopCounterMode's formula, one graph under compile."""
    shapes = [(3, 4), (2, 2), (1, 3)]
    gen = torch.Generator().manual_seed(3)
    value = torch.randn(2, 19, 2, 4, dtype=torch.float64, generator=gen).requires_grad_()
    loc = (torch.rand(2, 5, 2, 3, 2, 2, dtype=torch.float64, generator=gen) * 1.2 - 0.1).requires_grad_()
    attn = torch.rand(2, 5, 2, 3, 2, dtype=torch.float64, generator=gen).requires_grad_()
    shapes_t = torch.tensor(shapes)

    def op(v, l, a):
        return torch.ops.attnops.ms_deform_attn_torch(v, shapes_t, l, a)

    ref = ms_deform_attn(value, shapes, None, loc, attn, impl="reference")
    torch.testing.assert_close(op(value, loc, attn), ref, atol=1e-12, rtol=1e-10)
    assert torch.autograd.gradcheck(op, (value, loc, attn))
    torch.library.opcheck(torch.ops.attnops.ms_deform_attn_torch.default, (value, shapes_t, loc, attn))
    with FlopCounterMode(display=False) as counter:
        op(value, loc, attn).sum().backward()
    assert counter.get_total_flops() == 3 * ms_deform_attn_flops(2, 5, 2, 3, 2, 4)  # forward + 2x backward
    compiled = torch.compile(op, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(value, loc, attn), ref, atol=1e-12, rtol=1e-10)
