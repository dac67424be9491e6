"""The Triton deformable-attention kernels and their ``torch.library`` ops, on CPU.

The kernels run on CPU tensors under the Triton interpreter, which must be chosen before
triton is first imported: run on its own, this file does so and runs every test in-process;
collected after something imported triton, ``test_interpreter_tests_in_a_fresh_process`` runs
the interpreter tests in a child pytest (tests/interpreter_cases.py says how).

The registry lists ``triton`` on CPU only if the variable was set before ``attnops`` was
imported (read once); the registry test checks whichever behaviour applies.

Shapes are tiny (the interpreter runs every program in Python) and cover odd head dims,
one head, three levels, three points, levels of height or width one, several query blocks
and sample chunks, and points outside the maps.
"""

from __future__ import annotations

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

import attnops  # noqa: E402,F401
from attnops import triton_support  # noqa: E402
from attnops.deformable import call_cache, triton_common  # noqa: E402
from attnops.deformable import triton as triton_impl  # noqa: E402  (registers "triton")
from attnops.deformable import triton_kernels as kernels  # noqa: E402
from attnops.deformable.reference import ms_deform_attn_reference  # noqa: E402
from attnops.deformable.triton_backward import fixed_point_scale  # noqa: E402
from attnops.flops import ms_deform_attn_flops  # noqa: E402
from attnops.registry import registry  # noqa: E402

INTERPRETED = triton_impl.kernels_interpreted()
needs_interpreter, not_in_child = interpreter_marks(INTERPRETED)

F64 = torch.float64


# ----------------------------------------------------------------------------- inputs
def make_inputs(shapes, B, M, D, Q, P, dtype=F64, seed=0, spread=0.3):
    """Random value, locations (a margin ``spread`` outside [0, 1] on each side) and weights."""
    gen = torch.Generator().manual_seed(seed)
    L = len(shapes)
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=gen, dtype=F64).to(dtype)
    loc = (torch.rand(B, Q, M, L, P, 2, generator=gen, dtype=F64) * (1 + 2 * spread) - spread).to(dtype)
    attn = (torch.rand(B, Q, M, L, P, generator=gen, dtype=F64) + 0.1).to(dtype)
    return value, loc, attn


def reference_with_grads(value, shapes, loc, attn, grad_out):
    """fp64 reference output and its gradients w.r.t. value, locations and weights."""
    v, l, a = (t.detach().to(F64).requires_grad_() for t in (value, loc, attn))
    out = ms_deform_attn_reference(v, shapes, None, l, a)
    grads = torch.autograd.grad(out, (v, l, a), grad_out.to(F64))
    return out.detach(), grads


def rel_err(x, ref):
    x, ref = x.to(F64), ref.to(F64)
    return ((x - ref).norm() / ref.norm().clamp_min(1e-300)).item()


def poisoned_like(t):
    return torch.full_like(t, float("nan"))


# Odd shapes: D not a power of two, one head, L=3 with a 1-wide and a 1-high level, P=3.
CASES = {
    "odd_d5_L3_P3": dict(shapes=[(3, 4), (1, 5), (4, 1)], B=2, M=2, D=5, Q=7, P=3),
    "one_head_d8": dict(shapes=[(2, 3), (1, 1)], B=1, M=1, D=8, Q=5, P=2),
    "one_level_d3": dict(shapes=[(5, 3)], B=3, M=3, D=3, Q=4, P=4),
}
# Small blocks so a launch has several query blocks and several sample chunks (tails masked).
SMALL_BLOCKS = kernels.KernelConfig(block_q=2, block_p=2, num_warps=4)


# ----------------------------------------------------------------------------- kernels
@needs_interpreter
@pytest.mark.parametrize("config", [None, SMALL_BLOCKS], ids=["default_blocks", "small_blocks"])
@pytest.mark.parametrize("case", list(CASES))
def test_kernels_match_reference_fp64_every_output_written(case, config):
    """Forward and all three gradients equal the fp64 reference; outputs start as NaN, so
    every element must be written; both grad_value schemes agree."""
    c = CASES[case]
    shapes = c["shapes"]
    value, loc, attn = make_inputs(**c)
    shapes_t = torch.tensor(shapes)
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"], dtype=F64, generator=torch.Generator().manual_seed(1))
    ref, ref_grads = reference_with_grads(value, shapes, loc, attn, grad_out)

    out = poisoned_like(ref)
    kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn, out=out, config=config)
    assert not out.isnan().any()
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)

    for deterministic in (False, True):
        grads = tuple(poisoned_like(t) for t in (value, loc, attn))
        kernels.ms_deform_attn_backward_triton(
            grad_out, value, shapes_t, loc, attn, deterministic=deterministic, out=grads, config=config
        )
        for name, got, want in zip(("value", "locations", "weights"), grads, ref_grads):
            assert not got.isnan().any(), name
            torch.testing.assert_close(got, want, atol=1e-11, rtol=1e-9, msg=f"grad {name}")


@needs_interpreter
def test_kernels_fp32_and_mixed_dtypes():
    """fp32 inputs: fp32 accumulation within 1e-5 relative error of fp64. fp32 value with
    fp64 locations and weights: computed in fp64, output in value's dtype, each gradient in
    its input's dtype."""
    c = CASES["odd_d5_L3_P3"]
    value, loc, attn = make_inputs(**c)
    shapes_t = torch.tensor(c["shapes"])
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"], dtype=F64)
    ref, ref_grads = reference_with_grads(value, c["shapes"], loc, attn, grad_out)

    v32, l32, a32, g32 = (t.float() for t in (value, loc, attn, grad_out))
    out = kernels.ms_deform_attn_forward_triton(v32, shapes_t, l32, a32)
    assert out.dtype == torch.float32 and rel_err(out, ref) <= 1e-5
    grads = kernels.ms_deform_attn_backward_triton(g32, v32, shapes_t, l32, a32, deterministic=True)
    for got, want in zip(grads, ref_grads):
        assert got.dtype == torch.float32 and rel_err(got, want) <= 1e-5

    out = kernels.ms_deform_attn_forward_triton(v32, shapes_t, loc, attn)
    assert out.dtype == torch.float32 and rel_err(out, ref) <= 1e-7  # one fp32 rounding
    gv, gl, ga = kernels.ms_deform_attn_backward_triton(grad_out, v32, shapes_t, loc, attn, deterministic=True)
    assert (gv.dtype, gl.dtype, ga.dtype) == (torch.float32, F64, F64)
    torch.testing.assert_close(gl, ref_grads[1], atol=1e-5, rtol=1e-5)  # value was rounded to fp32


@needs_interpreter
def test_points_outside_the_maps_are_zero_padded():
    """Points far outside, on the borders and at corners: corners outside a level read 0 and
    get no gradient, exactly as grid_sample's zero padding; NaN locations give NaN, as in the
    reference."""
    shapes = [(3, 4), (2, 2)]
    B, M, D, Q, P = 1, 2, 3, 4, 4
    value, loc, attn = make_inputs(shapes, B, M, D, Q, P, seed=3)
    special = torch.tensor([-5.0, -1e30, 1e30, 7.0, 0.0, 1.0, -0.125, 1.125, -0.25 + 1e-9, 1.0 - 1e-12], dtype=F64)
    flat = loc.view(-1)
    flat[: special.numel()] = special
    flat[special.numel() : 2 * special.numel()] = special.flip(0)
    shapes_t = torch.tensor(shapes)
    grad_out = torch.randn(B, Q, M * D, dtype=F64)
    ref, ref_grads = reference_with_grads(value, shapes, loc, attn, grad_out)
    out = kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)
    grads = kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=True)
    for got, want in zip(grads, ref_grads):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-9)

    loc[0, 1, 0, 0, 0, 0] = float("nan")
    out = kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn)
    ref = ms_deform_attn_reference(value, shapes, None, loc, attn)
    assert out[0, 1, :D].isnan().all() and ref[0, 1, :D].isnan().all()
    finite = ~ref.isnan()
    torch.testing.assert_close(out[finite], ref[finite], atol=1e-12, rtol=1e-10)


@needs_interpreter
def test_int64_index_path_matches(monkeypatch):
    """The int64 element-offset variant (used above 2**30 elements) computes the same."""
    c = CASES["odd_d5_L3_P3"]
    value, loc, attn = make_inputs(**c)
    shapes_t = torch.tensor(c["shapes"])
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"], dtype=F64)
    out32 = kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn)
    grads32 = kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=True)
    monkeypatch.setattr(triton_common, "_INT32_SAFE_NUMEL", 0)
    assert triton_common._use_int64(value)
    out64 = kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn)
    grads64 = kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=True)
    assert torch.equal(out32, out64)
    for a, b in zip(grads32, grads64):
        assert torch.equal(a, b)


@needs_interpreter
def test_deterministic_backward_is_bitwise_reproducible():
    """Two deterministic backward passes give identical bits (on the GPU this is the
    property that matters; tests/gpu repeats it there), and the fixed-point grad_value equals
    the float-atomic one to rounding."""
    c = CASES["one_level_d3"]
    value, loc, attn = (t.float() for t in make_inputs(**c))
    shapes_t = torch.tensor(c["shapes"])
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"])
    first = kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=True)
    second = kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=True)
    atomic = kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=False)
    for a, b, f in zip(first, second, atomic):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, f, atol=1e-6, rtol=1e-5)


@not_in_child
def test_fixed_point_scale_bounds_grad_value():
    """The scale maps the bound T = max|g| * max_(b,m) sum|a| to at most 2**61 (no int64
    overflow) and keeps it above 2**60 (precision); non-finite inputs give a NaN scale."""
    gen = torch.Generator().manual_seed(5)
    for magnitude in (1e-30, 1e-3, 1.0, 1e20):
        g = torch.randn(2, 5, 12, generator=gen) * magnitude
        a = torch.rand(2, 5, 3, 2, 2, generator=gen)
        for dtype in (torch.float32, F64):
            scale, inv = fixed_point_scale(g, a, dtype)
            assert scale.dtype == dtype and inv.dtype == F64
            bound = g.abs().max().double() * a.abs().sum(dim=(1, 3, 4), dtype=F64).max()
            assert bound * scale.double() <= 2.0**61
            if magnitude >= 1e-3:
                assert bound * scale.double() > 2.0**59
            assert (scale.double() * inv).item() == 1.0
    g[0, 0, 0] = float("inf")
    assert fixed_point_scale(g, a, torch.float32)[0].isnan().all()


# ----------------------------------------------------------------------------- the ops
@pytest.fixture(params=["torch", pytest.param("triton", marks=pytest.mark.slow)])
def cpu_kernel(request):
    """The ops' CPU kernels, the op's ``cpu_kernel`` argument (no global switch): plain
    PyTorch, or the Triton kernels under the interpreter (what ``impl="triton"`` runs)."""
    skip_cpu_kernel_not_run_here(request.param, INTERPRETED)
    return request.param


def test_op_autograd_matches_reference(cpu_kernel):
    """Through ``attnops::ms_deform_attn`` and its registered autograd, with shapes as a list
    (cached device tensor) and as a tensor."""
    c = CASES["odd_d5_L3_P3"]
    value, loc, attn = make_inputs(**c)
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"], dtype=F64)
    ref, ref_grads = reference_with_grads(value, c["shapes"], loc, attn, grad_out)
    for shapes in (c["shapes"], torch.tensor(c["shapes"])):
        v, l, a = (t.clone().requires_grad_() for t in (value, loc, attn))
        out = triton_impl.ms_deform_attn_triton(v, shapes, None, l, a, cpu_kernel=cpu_kernel)
        torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-10)
        for got, want in zip(torch.autograd.grad(out, (v, l, a), grad_out), ref_grads):
            torch.testing.assert_close(got, want, atol=1e-11, rtol=1e-9)


@needs_interpreter
def test_eager_route_skips_the_op_and_matches_it_bitwise(monkeypatch):
    """Outside compile and dispatch modes the registry function calls the launchers through its
    own autograd.Function (no custom-op dispatch on the host path); under FlopCounterMode it takes
    the op. Both give the same bits, forward and backward."""
    c = CASES["odd_d5_L3_P3"]
    value, loc, attn = make_inputs(**c)
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"], dtype=F64)
    eager_calls = count_applies(monkeypatch, triton_impl._EagerTritonMSDeformAttn)
    results = {}
    for route in ("eager", "op"):
        v, l, a = (t.clone().requires_grad_() for t in (value, loc, attn))
        if route == "eager":
            out = triton_impl.ms_deform_attn_triton(v, c["shapes"], None, l, a, cpu_kernel="triton")
        else:
            out = torch.ops.attnops.ms_deform_attn(v, torch.tensor(c["shapes"]), l, a, "triton", True)
        results[route] = (out, *torch.autograd.grad(out, (v, l, a), grad_out))
    assert eager_calls == [1]
    for got, want in zip(results["eager"], results["op"]):
        assert torch.equal(got, want)
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False):
        triton_impl.ms_deform_attn_triton(value, c["shapes"], None, loc, attn, cpu_kernel="triton")
    assert eager_calls == [1]  # the op, which the counter sees


@needs_interpreter
def test_forward_without_grad_skips_the_function_and_matches_it_bitwise(monkeypatch):
    """Nothing requires grad, or grad mode is off: the forward launcher alone, no
    autograd.Function around it; same bits as through the Function."""
    c = CASES["odd_d5_L3_P3"]
    value, loc, attn = make_inputs(**c)
    applies = count_applies(monkeypatch, triton_impl._EagerTritonMSDeformAttn)
    leaves = [t.clone().requires_grad_() for t in (value, loc, attn)]
    through = triton_impl.ms_deform_attn_triton(*leaves[:1], c["shapes"], None, *leaves[1:], cpu_kernel="triton")
    assert applies == [1] and through.requires_grad
    plain = triton_impl.ms_deform_attn_triton(value, c["shapes"], None, loc, attn, cpu_kernel="triton")
    with torch.no_grad():
        no_grad = triton_impl.ms_deform_attn_triton(*leaves[:1], c["shapes"], None, *leaves[1:], cpu_kernel="triton")
    assert applies == [1]
    for got in (plain, no_grad):
        assert not got.requires_grad and torch.equal(got, through.detach())


def test_gradcheck_fp64(cpu_kernel):
    """torch.autograd.gradcheck of the op in float64, float-atomic and fixed-point grad_value."""
    shapes = torch.tensor([[2, 2], [1, 3]])
    value, loc, attn = make_inputs([(2, 2), (1, 3)], B=1, M=2, D=2, Q=2, P=1, seed=7, spread=0.1)
    inputs = tuple(t.requires_grad_() for t in (value, loc, attn))

    def f(v, l, a):
        return torch.ops.attnops.ms_deform_attn(v, shapes, l, a, cpu_kernel)

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)
    was = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:  # fast mode: one random projection, enough to catch a wrong fixed-point scatter
        assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, fast_mode=True)
    finally:
        torch.use_deterministic_algorithms(was)


def test_opcheck(cpu_kernel):
    """torch.library.opcheck: schema, fake tensors, autograd registration, AOT dispatch."""
    c = CASES["one_head_d8"]
    value, loc, attn = make_inputs(**c)
    shapes = torch.tensor(c["shapes"])
    args = (value.requires_grad_(), shapes, loc.requires_grad_(), attn.requires_grad_(), cpu_kernel)
    torch.library.opcheck(torch.ops.attnops.ms_deform_attn.default, args)
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"], dtype=F64)
    for deterministic in (False, True):
        torch.library.opcheck(
            torch.ops.attnops.ms_deform_attn_backward.default,
            (grad_out, value.detach(), shapes, loc.detach(), attn.detach(), deterministic, cpu_kernel),
        )


@not_in_child
def test_cpu_torch_backward_op_chunked_matches_reference(monkeypatch):
    """The op's CPU backward kernel (the "torch" implementation's), forced into many pieces,
    equals the reference."""
    from attnops.deformable import torch as torch_impl

    c = CASES["one_level_d3"]
    value, loc, attn = make_inputs(**c)
    grad_out = torch.randn(c["B"], c["Q"], c["M"] * c["D"], dtype=F64)
    _, ref_grads = reference_with_grads(value, c["shapes"], loc, attn, grad_out)
    monkeypatch.setattr(torch_impl, "_CHUNK_ENTRIES", 64)
    grads = torch.ops.attnops.ms_deform_attn_backward(
        grad_out, value, torch.tensor(c["shapes"]), loc, attn, False, "torch"
    )
    for got, want in zip(grads, ref_grads):
        torch.testing.assert_close(got, want, atol=1e-11, rtol=1e-9)


def test_flop_counter_counts_the_formula(cpu_kernel):
    c = CASES["odd_d5_L3_P3"]
    value, loc, attn = (t.requires_grad_() for t in make_inputs(**c))
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        out = triton_impl.ms_deform_attn_triton(value, c["shapes"], None, loc, attn, cpu_kernel=cpu_kernel)
    sizes = dict(B=c["B"], Q=c["Q"], M=c["M"], L=len(c["shapes"]), P=c["P"], D=c["D"])
    forward = ms_deform_attn_flops(**sizes)
    assert forward == 10 * c["B"] * c["Q"] * c["M"] * len(c["shapes"]) * c["P"] * c["D"]
    assert counter.get_total_flops() == forward
    with FlopCounterMode(display=False) as counter:
        out.backward(torch.ones_like(out))
    assert counter.get_total_flops() == ms_deform_attn_flops(**sizes, backward=True) == 2 * forward


@not_in_child
def test_torch_compile_fullgraph_cpu(cpu_kernel):
    """The op and the registry function trace with fullgraph=True (no graph break), list
    shapes becoming a graph constant; forward and backward match eager."""
    c = CASES["one_head_d8"]
    value, loc, attn = make_inputs(**c)

    def f(v, l, a):
        return triton_impl.ms_deform_attn_triton(v, c["shapes"], None, l, a, cpu_kernel=cpu_kernel).square().sum()

    compiled = torch.compile(f, fullgraph=True, backend="aot_eager")
    eager_inputs = [t.clone().requires_grad_() for t in (value, loc, attn)]
    compiled_inputs = [t.clone().requires_grad_() for t in (value, loc, attn)]
    eager = f(*eager_inputs)
    got = compiled(*compiled_inputs)
    torch.testing.assert_close(got, eager)
    for a, b in zip(torch.autograd.grad(got, compiled_inputs), torch.autograd.grad(eager, eager_inputs)):
        torch.testing.assert_close(a, b)


@not_in_child
def test_op_validates_inputs():
    """Inputs that don't fit raise ValueError naming the argument (the shared validation)."""
    c = CASES["one_head_d8"]
    value, loc, attn = make_inputs(**c)
    shapes = torch.tensor(c["shapes"])
    with pytest.raises(ValueError, match="sampling_locations"):
        torch.ops.attnops.ms_deform_attn(value, shapes, loc[:, :, :, :1], attn)
    with pytest.raises(ValueError, match="attention_weights"):
        torch.ops.attnops.ms_deform_attn(value, shapes, loc, attn[..., :1])
    with pytest.raises(ValueError, match="spatial_shapes"):
        torch.ops.attnops.ms_deform_attn(value, shapes.float(), loc, attn)
    with pytest.raises(ValueError, match="spatial_shapes"):
        triton_impl.ms_deform_attn_triton(value, 3, None, loc, attn)


@not_in_child
def test_spatial_shapes_list_is_cached_on_device():
    from attnops.deformable.inputs import shapes_on_device

    first = shapes_on_device([(2, 3), (1, 1)], torch.device("cpu"))
    assert first.dtype == torch.int64 and first.tolist() == [[2, 3], [1, 1]]
    assert shapes_on_device(((2, 3), (1, 1)), torch.device("cpu")) is first
    t = torch.tensor([[4, 4]])
    assert shapes_on_device(t, torch.device("cpu")) is t


# ----------------------------------------------------------------------------- registry
@not_in_child
def test_registry_entry():
    impl = registry.implementation("deformable", "triton")
    assert impl.priority == {"cuda": 20}  # never auto-chosen on CPU
    assert set(impl.dtypes) == {torch.float16, torch.bfloat16, torch.float32, F64}
    assert impl.unavailable_reason() is None
    c = CASES["one_head_d8"]
    value, loc, attn = make_inputs(**c)
    inputs = dict(value=value, sampling_locations=loc, attention_weights=attn)
    assert attnops.select("deformable", "auto", inputs).name != "triton"
    if triton_support.INTERPRET:
        assert impl.devices == ("cuda", "cpu")
        out = attnops.ms_deform_attn(value, c["shapes"], None, loc, attn, impl="triton")
        torch.testing.assert_close(out, ms_deform_attn_reference(value, c["shapes"], None, loc, attn))
    else:
        assert impl.devices == ("cuda",)
        with pytest.raises(ValueError, match="device 'cpu' not supported"):
            attnops.ms_deform_attn(value, c["shapes"], None, loc, attn, impl="triton")


@not_in_child
def test_unavailable_without_triton(monkeypatch):
    """Without the triton package the op module still imports; the registry says why."""
    monkeypatch.setattr(triton_support, "_TRITON_MISSING", True)  # the state both families read
    call_cache.clear()  # what a process remembers assumes its packages stay installed
    assert triton_impl.triton_unavailable_reason() == "triton is not installed"
    c = CASES["one_head_d8"]
    value, loc, attn = make_inputs(**c)
    with pytest.raises(ValueError, match="triton is not installed"):
        attnops.ms_deform_attn(value, c["shapes"], None, loc, attn, impl="triton")
    assert attnops.ms_deform_attn(value, c["shapes"], None, loc, attn).shape == (c["B"], c["Q"], c["M"] * c["D"])


@pytest.mark.slow
@pytest.mark.skipif(INTERPRETED or CHILD, reason="the interpreter tests ran in this process")
def test_interpreter_tests_in_a_fresh_process():
    """Runs this file's interpreter tests in a child pytest that sets TRITON_INTERPRET=1
    before anything imports triton (see the module docstring)."""
    run_in_fresh_process([__file__])


@pytest.mark.parametrize("field, bad", [("block_q", 3), ("block_p", 0), ("num_warps", -4), ("block_q", 2.0)])
def test_kernel_config_rejects_blocks_that_are_not_powers_of_two(field, bad):
    kwargs = {**dict(block_q=16, block_p=2, num_warps=4), field: bad}
    with pytest.raises(ValueError, match=rf"KernelConfig\.{field} must be a positive power of two, got {bad!r}"):
        kernels.KernelConfig(**kwargs)
