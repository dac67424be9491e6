"""The Triton deformable-attention kernels on a CUDA GPU (skipped without one).

Run: ``python -m pytest tests/gpu -q``. Checks: fp32/fp16/bf16 forward and gradients
against the fp64 reference (relative norm error), every output element written (outputs
pre-filled with NaN), int64 indexing of a value with more than 2**31 elements, bitwise
reproducible backward under ``torch.use_deterministic_algorithms(True)``, and
``torch.compile(fullgraph=True)`` of small models that use the op.
"""

from __future__ import annotations

import math

import pytest
import torch

pytestmark = pytest.mark.gpu  # skipped without a CUDA device (tests/conftest.py)

if torch.cuda.is_available():
    pytest.importorskip("triton")

import attnops  # noqa: E402
from attnops.deformable import triton as triton_impl  # noqa: E402
from attnops.deformable.reference import ms_deform_attn_reference, near_bilinear_kink  # noqa: E402

F64 = torch.float64
# relative norm error against the fp64 reference evaluated on the same (rounded) inputs
REL_TOL = {torch.float32: 1e-5, torch.float16: 2e-3, torch.bfloat16: 1e-2}


def kernels():
    from attnops.deformable import triton_kernels as k

    return k


def encoder_inputs(shapes, B, M, D, P, dtype, seed=0, Q=None, device="cuda"):
    """Encoder-like inputs: every query a pixel of some level, sampling a few pixels around
    its own position at every level (plus points off the map), softmax weights."""
    gen = torch.Generator(device=device).manual_seed(seed)
    L = len(shapes)
    S = sum(h * w for h, w in shapes)
    refs = []
    for h, w in shapes:
        ys, xs = torch.meshgrid(
            (torch.arange(h, device=device, dtype=F64) + 0.5) / h,
            (torch.arange(w, device=device, dtype=F64) + 0.5) / w,
            indexing="ij",
        )
        refs.append(torch.stack([xs, ys], -1).view(-1, 2))
    ref = torch.cat(refs)  # (S, 2)
    if Q is not None:
        ref = ref[torch.randint(0, S, (Q,), generator=gen, device=device)]
    Q = ref.shape[0]
    size = torch.tensor([[w, h] for h, w in shapes], device=device, dtype=F64)  # (L, 2) as (W, H)
    offsets = torch.randn(B, Q, M, L, P, 2, generator=gen, device=device, dtype=F64) * 2.0
    loc = ref.view(1, Q, 1, 1, 1, 2) + offsets / size.view(1, 1, 1, L, 1, 2)
    value = torch.randn(B, S, M, D, generator=gen, device=device, dtype=F64)
    logits = torch.randn(B, Q, M, L * P, generator=gen, device=device, dtype=F64)
    attn = logits.softmax(-1).view(B, Q, M, L, P)
    return value.to(dtype), loc.to(dtype), attn.to(dtype)


def rel_err(x, ref):
    x, ref = x.to(F64), ref.to(F64)
    return ((x - ref).norm() / ref.norm().clamp_min(1e-300)).item()


def grad_errors(got, want, loc, shapes):
    """Relative errors of (grad value, grad locations, grad weights). The location gradient
    leaves out the samples at a bilinear kink (``near_bilinear_kink``: a pixel coordinate
    within 1e-3 px of an integer, about 1 in 500 of random samples), where float32 and float64
    rounding of ``x * W`` may pick different sides of a jump in the derivative."""
    keep = (~near_bilinear_kink(loc, shapes)).unsqueeze(-1)
    return (rel_err(got[0], want[0]), rel_err(got[1] * keep, want[1] * keep), rel_err(got[2], want[2]))


def reference_with_grads(value, shapes, loc, attn, grad_out):
    """The fp64 reference and its gradients, computed on the CPU, returned on the GPU."""
    v, l, a = (t.detach().to("cpu", F64).requires_grad_() for t in (value, loc, attn))
    shapes = shapes.cpu() if isinstance(shapes, torch.Tensor) else shapes
    out = ms_deform_attn_reference(v, shapes, None, l, a)
    grads = torch.autograd.grad(out, (v, l, a), grad_out.to("cpu", F64))
    return out.detach().to(value.device), tuple(g.to(value.device) for g in grads)


CASES = {
    "ycbv_small": dict(shapes=[(30, 40), (15, 20), (8, 10), (4, 5)], B=2, M=8, D=32, P=4),
    "odd": dict(shapes=[(7, 1), (1, 9), (5, 6)], B=3, M=1, D=5, P=3),
    "d48_p8": dict(shapes=[(16, 12), (8, 6)], B=1, M=4, D=48, P=8),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("case", list(CASES))
def test_matches_fp64_reference_and_writes_every_element(case, dtype):
    c = CASES[case]
    k = kernels()
    shapes = c["shapes"]
    value, loc, attn = encoder_inputs(**c, dtype=dtype)
    shapes_t = torch.tensor(shapes, device="cuda")
    grad_out = torch.randn(value.shape[0], loc.shape[1], c["M"] * c["D"], device="cuda").to(dtype)
    ref, ref_grads = reference_with_grads(value, shapes, loc, attn, grad_out)

    out = torch.full(ref.shape, math.nan, device="cuda", dtype=dtype)
    k.ms_deform_attn_forward_triton(value, shapes_t, loc, attn, out=out)
    assert not out.isnan().any()
    assert rel_err(out, ref) <= REL_TOL[dtype], rel_err(out, ref)
    for deterministic in (False, True):
        grads = tuple(torch.full_like(t, math.nan) for t in (value, loc, attn))
        k.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=deterministic, out=grads)
        for name, got in zip(("value", "locations", "weights"), grads):
            assert not got.isnan().any(), name
        for name, err in zip(("value", "locations", "weights"), grad_errors(grads, ref_grads, loc, shapes)):
            assert err <= REL_TOL[dtype], f"grad {name} deterministic={deterministic}: {err:.2e}"


def test_public_function_and_autograd_on_cuda():
    """impl='auto' picks triton on CUDA; list and tensor shapes; autograd through the op."""
    c = CASES["ycbv_small"]
    value, loc, attn = encoder_inputs(**c, dtype=torch.float32)
    assert (
        attnops.select("deformable", "auto", dict(value=value, sampling_locations=loc, attention_weights=attn)).name
        == "triton"
    )
    grad_out = torch.randn(value.shape[0], loc.shape[1], c["M"] * c["D"], device="cuda")
    ref, ref_grads = reference_with_grads(value, c["shapes"], loc, attn, grad_out)
    for shapes in (c["shapes"], torch.tensor(c["shapes"], device="cuda")):
        v, l, a = (t.clone().requires_grad_() for t in (value, loc, attn))
        out = attnops.ms_deform_attn(v, shapes, None, l, a)
        assert rel_err(out, ref) <= 1e-5
        for err in grad_errors(torch.autograd.grad(out, (v, l, a), grad_out), ref_grads, loc, c["shapes"]):
            assert err <= 1e-5


@pytest.mark.parametrize("deterministic", [False, True])
def test_no_host_sync_with_list_shapes(deterministic):
    """Forward and backward with spatial_shapes as a Python list never wait for the GPU
    (torch.cuda.set_sync_debug_mode('error') raises on any synchronising call)."""
    c = CASES["ycbv_small"]
    value, loc, attn = (t.requires_grad_() for t in encoder_inputs(**c, dtype=torch.float32))
    grad_out = torch.randn(value.shape[0], loc.shape[1], c["M"] * c["D"], device="cuda")
    was = torch.are_deterministic_algorithms_enabled()

    def step():
        out = attnops.ms_deform_attn(value, c["shapes"], None, loc, attn, impl="triton")
        return torch.autograd.grad(out, (value, loc, attn), grad_out)

    torch.use_deterministic_algorithms(deterministic)
    try:
        step()  # compile the kernels and cache the shapes tensor first
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            step()
        finally:
            torch.cuda.set_sync_debug_mode(0)
    finally:
        torch.use_deterministic_algorithms(was)


def test_opcheck_cuda():
    c = CASES["odd"]
    value, loc, attn = encoder_inputs(**c, dtype=torch.float32)
    shapes = torch.tensor(c["shapes"], device="cuda")
    torch.library.opcheck(
        torch.ops.attnops.ms_deform_attn.default,
        (value.requires_grad_(), shapes, loc.requires_grad_(), attn.requires_grad_()),
    )
    grad_out = torch.randn(value.shape[0], loc.shape[1], c["M"] * c["D"], device="cuda")
    for deterministic in (False, True):
        torch.library.opcheck(
            torch.ops.attnops.ms_deform_attn_backward.default,
            (grad_out, value.detach(), shapes, loc.detach(), attn.detach(), deterministic),
        )


def test_deterministic_backward_is_bitwise_reproducible():
    """Many samples hit the same rows (coarse levels, 8 heads, batch 4): float atomics would
    differ between runs; the fixed-point scatter must not."""
    c = dict(shapes=[(30, 40), (15, 20), (8, 10), (4, 5)], B=4, M=8, D=32, P=4)
    value, loc, attn = (t.requires_grad_() for t in encoder_inputs(**c, dtype=torch.float32))
    grad_out = torch.randn(value.shape[0], loc.shape[1], c["M"] * c["D"], device="cuda")
    was = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        runs = []
        for _ in range(3):
            out = attnops.ms_deform_attn(value, c["shapes"], None, loc, attn, impl="triton")
            runs.append(torch.autograd.grad(out, (value, loc, attn), grad_out))
    finally:
        torch.use_deterministic_algorithms(was)
    for later in runs[1:]:
        for a, b in zip(runs[0], later):
            assert torch.equal(a, b)
    # and the deterministic result is as accurate as the atomic one
    _, ref_grads = reference_with_grads(value, c["shapes"], loc, attn, grad_out)
    assert rel_err(runs[0][0], ref_grads[0]) <= 1e-5


def test_value_with_more_than_2_31_elements():
    """int64 indexing: a bf16 value of 2**31 + 1M elements (one 2049 x 4096 level, 8 heads of
    32), queries sampling its last rows (float32 locations, so they stay there); checked
    against the reference on that region, and grad_value zero everywhere else."""
    free, _ = torch.cuda.mem_get_info()
    if free < 36 * 2**30:
        pytest.skip(f"needs ~36 GiB free GPU memory, {free / 2**30:.0f} GiB free")
    k = kernels()
    H, W, M, D, P, Q, rows = 2049, 4096, 8, 32, 4, 96, 4
    S = H * W
    assert S * M * D > 2**31
    gen = torch.Generator(device="cuda").manual_seed(0)
    value = torch.randn(1, S, M, D, device="cuda", dtype=torch.bfloat16, generator=gen)
    # pixel y in [H - rows + 1, H - 0.5): all corners in the last `rows` rows or below the map
    py = H - rows + 1 + torch.rand(1, Q, M, 1, P, generator=gen, device="cuda") * (rows - 1.5)
    px = torch.rand(1, Q, M, 1, P, generator=gen, device="cuda") * (W + 4) - 2.5  # some off the sides
    loc = torch.stack([(px + 0.5) / W, (py + 0.5) / H], -1)  # float32
    attn = torch.rand(1, Q, M, 1, P, generator=gen, device="cuda")
    shapes = torch.tensor([[H, W]], device="cuda")
    out = k.ms_deform_attn_forward_triton(value, shapes, loc, attn)
    assert out.dtype == torch.bfloat16

    first = (H - rows) * W  # the region the queries read: the last `rows` rows
    sub_loc = loc.to(F64).clone()
    sub_loc[..., 1] = (sub_loc[..., 1] * H - (H - rows)) / rows  # same pixel, sub-map coordinates
    grad_out = torch.randn(1, Q, M * D, device="cuda", generator=gen).to(torch.bfloat16)
    ref, ref_grads = reference_with_grads(value[:, first:], [(rows, W)], sub_loc, attn, grad_out)
    assert rel_err(out, ref) <= 1e-2
    ref_gl = ref_grads[1].clone()
    ref_gl[..., 1] *= H / rows  # d sub_loc_y / d loc_y
    for deterministic in (True, False):
        gv, gl, ga = k.ms_deform_attn_backward_triton(grad_out, value, shapes, loc, attn, deterministic=deterministic)
        assert rel_err(gv[:, first:], ref_grads[0]) <= 1e-2
        assert gv[:, :first].abs().amax().item() == 0.0
        assert rel_err(gl, ref_gl) <= 1e-4  # float32 gradients
        assert rel_err(ga, ref_grads[2]) <= 1e-4
        del gv, gl, ga
        torch.cuda.empty_cache()


class _TinyDeformableEncoder(torch.nn.Module):
    """value projection -> ms_deform_attn (tensor shapes and start index) -> output projection."""

    def __init__(self, C=64, M=4, L=2, P=2, impl="triton"):
        super().__init__()
        self.M, self.L, self.P, self.impl = M, L, P, impl
        self.value_proj = torch.nn.Linear(C, C)
        self.offsets = torch.nn.Linear(C, M * L * P * 2)
        self.weights = torch.nn.Linear(C, M * L * P)
        self.out_proj = torch.nn.Linear(C, C)

    def forward(self, x, reference_points, spatial_shapes, level_start_index):
        B, S, C = x.shape
        M, L, P = self.M, self.L, self.P
        value = self.value_proj(x).view(B, S, M, C // M)
        offsets = self.offsets(x).view(B, S, M, L, P, 2).tanh() * 0.1
        loc = reference_points[:, :, None, None, None, :] + offsets
        attn = self.weights(x).view(B, S, M, L * P).softmax(-1).view(B, S, M, L, P)
        out = attnops.ms_deform_attn(value, spatial_shapes, level_start_index, loc, attn, impl=self.impl)
        return self.out_proj(out)


def _compile_and_compare(model, args):
    torch._dynamo.reset()
    compiled = torch.compile(model, fullgraph=True)  # raises on any graph break
    eager_out = model(*args)
    out = compiled(*args)
    torch.testing.assert_close(out, eager_out, atol=1e-4, rtol=1e-4)
    params = [p for p in model.parameters()]
    g_eager = torch.autograd.grad(eager_out.square().sum(), params)
    g_comp = torch.autograd.grad(out.square().sum(), params)
    for a, b in zip(g_comp, g_eager):
        torch.testing.assert_close(a, b, atol=1e-3, rtol=1e-3)


def test_torch_compile_fullgraph_tensor_shapes():
    torch.manual_seed(0)
    shapes = [(12, 16), (6, 8)]
    S = sum(h * w for h, w in shapes)
    model = _TinyDeformableEncoder().cuda()
    x = torch.randn(2, S, 64, device="cuda")
    ref_points = torch.rand(2, S, 2, device="cuda")
    shapes_t = torch.tensor(shapes, device="cuda")
    starts = torch.tensor([0, shapes[0][0] * shapes[0][1]], device="cuda")
    _compile_and_compare(model, (x, ref_points, shapes_t, starts))


def test_torch_compile_fullgraph_list_shapes():
    torch.manual_seed(0)
    shapes = [(12, 16), (6, 8)]
    S = sum(h * w for h, w in shapes)
    model = _TinyDeformableEncoder().cuda()
    x = torch.randn(2, S, 64, device="cuda")
    ref_points = torch.rand(2, S, 2, device="cuda")
    starts = torch.tensor([0, shapes[0][0] * shapes[0][1]], device="cuda")
    _compile_and_compare(model, (x, ref_points, shapes, starts))


def test_torch_compile_fullgraph_msdeformattn_module():
    """attnops.MSDeformAttn (the Deformable DETR module), impl='triton', list shapes."""
    torch.manual_seed(0)
    shapes = [(12, 16), (6, 8)]
    S = sum(h * w for h, w in shapes)
    module = attnops.MSDeformAttn(d_model=64, n_levels=2, n_heads=4, n_points=2, impl="triton").cuda()
    query = torch.randn(2, 10, 64, device="cuda")
    ref_points = torch.rand(2, 10, 2, 2, device="cuda")
    value = torch.randn(2, S, 64, device="cuda")
    starts = torch.tensor([0, shapes[0][0] * shapes[0][1]], device="cuda")
    _compile_and_compare(module, (query, ref_points, value, shapes, starts))


def test_flop_counter_cuda():
    from torch.utils.flop_counter import FlopCounterMode

    from attnops.flops import ms_deform_attn_flops

    c = CASES["ycbv_small"]
    value, loc, attn = (t.requires_grad_() for t in encoder_inputs(**c, dtype=torch.float32))
    B, Q = value.shape[0], loc.shape[1]
    with FlopCounterMode(display=False) as counter:
        out = triton_impl.ms_deform_attn_triton(value, c["shapes"], None, loc, attn)
        out.sum().backward()
    fwd = ms_deform_attn_flops(B, Q, c["M"], len(c["shapes"]), c["P"], c["D"])
    assert counter.get_total_flops() == 3 * fwd


def test_forward_backward_capture_in_a_cuda_graph_and_replay():
    """ms_deform_attn forward + autograd.grad captured once with torch.cuda.graph, replayed on
    new inputs copied into the captured buffers: the replay equals an eager call (no host
    tensor creation or sync inside the call; list shapes are a cached device tensor)."""
    shapes = [(12, 16), (6, 8), (3, 4)]
    B, Q, M, D, P = 2, 30, 4, 16, 4
    S, L = sum(h * w for h, w in shapes), len(shapes)

    def inputs(seed):
        g = torch.Generator(device="cuda").manual_seed(seed)
        value = torch.randn(B, S, M, D, device="cuda", generator=g)
        loc = torch.rand(B, Q, M, L, P, 2, device="cuda", generator=g)
        attn = torch.rand(B, Q, M, L, P, device="cuda", generator=g).softmax(-1)
        return value, loc, attn

    value, loc, attn = (t.requires_grad_() for t in inputs(0))
    grad = torch.randn(B, Q, M * D, device="cuda")

    def step():
        out = attnops.ms_deform_attn(value, shapes, None, loc, attn, impl="triton")
        return (out, *torch.autograd.grad(out, (value, loc, attn), grad))

    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):  # warm-up: compile the kernels, fill the shape caches
            step()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = step()
    with torch.no_grad():
        for t, new in zip((value, loc, attn), inputs(1)):
            t.copy_(new)
    graph.replay()
    torch.cuda.synchronize()
    for got, want in zip(captured, step()):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
