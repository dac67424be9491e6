"""The ``MSDeformAttn`` module: Deformable DETR's initialisation and formula, implementation
swaps, and its argument errors."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from deformable_cases import make_inputs, supported, tolerances
from registry_cases import optimised

from attnops.deformable import MSDeformAttn, ms_deform_attn_reference
from attnops.deformable.inputs import level_start_index_from_shapes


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


def test_module_exports_with_a_cpu_level_start_index():
    """torch.export (and so the ONNX exporter) traces the module as the pose model calls it: list
    shapes and a CPU level_start_index. A trace cannot read that tensor's values (they are
    symbolic), so the eager-only value check is skipped while tracing; the offsets come from the
    shapes either way, and eager calls still check the values."""
    shapes = [(5, 6), (3, 3)]
    m = _randomise(MSDeformAttn(d_model=12, n_levels=2, n_heads=3, n_points=2, impl="reference"))

    class Call(torch.nn.Module):
        def forward(self, query, ref, x, starts):
            return m(query, ref, x, shapes, starts)

    query, ref, x, _, starts = _module_inputs(2, dtype=torch.float32)
    program = torch.export.export(Call(), (query, ref, x, starts))
    torch.testing.assert_close(program.module()(query, ref, x, starts), m(query, ref, x, shapes, starts))
    with pytest.raises(ValueError, match="level_start_index must be each level's first token"):
        m(query, ref, x, shapes, starts + 1)


def test_module_rejects_spatial_shapes_that_are_not_a_list_of_levels():
    # a 1-D tensor (the (H, W) of one level) raised IndexError while the offsets were normalised,
    # an int TypeError "object of type 'int' has no len()"
    query, ref, x, shapes, starts = _module_inputs(2)
    m = MSDeformAttn(d_model=12, n_levels=2, n_heads=3, n_points=2).double()
    for bad in (torch.tensor([5, 6]), torch.tensor([[5, 6, 1], [3, 3, 1]])):
        with pytest.raises(ValueError, match=r"input_spatial_shapes must be an \(L, 2\) integer tensor"):
            m(query, ref, x, bad, None)
    for bad in (30, "56"):
        with pytest.raises(ValueError, match=r"input_spatial_shapes must be an \(L, 2\) integer tensor or a list"):
            m(query, ref, x, bad, None)
