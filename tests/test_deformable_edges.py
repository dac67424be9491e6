"""Deformable attention at the edges, for every registered implementation: every declared
dtype at batch 1 and > 1, empty and degenerate sizes, ±inf / NaN sampling locations and the
``level_start_index`` check (the edge-case property test of every family: ``test_edge_cases.py``)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from deformable_cases import forward_and_grads, make_inputs, supported, tolerances
from registry_cases import implementations

import attnops
from attnops.deformable import ms_deform_attn, ms_deform_attn_reference
from attnops.deformable.inputs import MSDeformInputs, level_start_index_from_shapes

IMPLS = implementations("deformable")


def declared_dtypes():
    """(impl, dtype) for every dtype each implementation declares."""
    return [
        pytest.param(name, dtype, id=f"{name}-{str(dtype).replace('torch.', '')}")
        for name in attnops.list_implementations("deformable")
        for dtype in attnops.registry.implementation("deformable", name).dtypes
    ]


@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("impl, dtype", declared_dtypes())
def test_every_declared_dtype_at_batch_one_and_more(impl, dtype, B):
    # A map wide enough for the CPU grid_sample's vectorised path (where, at B = 1, the
    # reference's strided half-precision view read garbage: NaN and values up to 3e38).
    value, shapes, starts, locations, weights = make_inputs([(16, 16), (8, 8)], B, 20, 8, 32, 2, seed=21)
    low = [t.to(dtype) for t in (value, locations, weights)]
    supported(impl, low[0], shapes, starts, low[1], low[2], grad=False)
    want = ms_deform_attn_reference(*(t.double() for t in low[:1]), shapes, starts, *(t.double() for t in low[1:]))
    got = ms_deform_attn(low[0], shapes, starts, low[1], low[2], impl=impl)
    assert got.dtype == dtype and got.shape == want.shape
    torch.testing.assert_close(got.double(), want, **tolerances(impl, dtype))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("B, Q, P", [pytest.param(0, 4, 2, id="no-batch"), pytest.param(2, 4, 0, id="no-points")])
def test_empty_batch_and_zero_points_give_zeros_and_zero_gradients(impl, B, Q, P):
    value, shapes, starts, locations, weights = make_inputs([(3, 4), (2, 2)], B, Q, 2, 3, P, seed=22)
    supported(impl, value, shapes, starts, locations, weights)
    out, grads = forward_and_grads(impl, value, shapes, starts, locations, weights)
    assert out.shape == (B, Q, 6) and out.dtype == value.dtype
    assert torch.count_nonzero(out) == 0
    assert [g.shape for g in grads] == [value.shape, locations.shape, weights.shape]
    assert all(torch.count_nonzero(g) == 0 for g in grads)


@pytest.mark.parametrize("impl", IMPLS)
def test_infinite_locations_are_outside_the_map(impl):
    value, shapes, starts, locations, weights = make_inputs([(4, 5), (2, 3)], 2, 4, 2, 3, 2, seed=23)
    supported(impl, value, shapes, starts, locations, weights)
    for b, q, m, level, p, xy, bad in [
        (0, 0, 0, 0, 0, 0, float("inf")),
        (0, 1, 1, 1, 1, 1, float("-inf")),
        (1, 2, 0, 0, 1, 0, float("inf")),
        (1, 2, 0, 0, 1, 1, float("-inf")),
    ]:
        locations[b, q, m, level, p, xy] = bad
    # the rule: a point at ±inf is a point far outside the map (zero contribution)
    far = torch.where(locations.isinf(), torch.full_like(locations, 50.0).copysign(locations), locations)
    want, want_grads = forward_and_grads("reference", value, shapes, starts, far, weights)
    got, grads = forward_and_grads(impl, value, shapes, starts, locations, weights)
    torch.testing.assert_close(got, want, **tolerances(impl, torch.float64))
    for g, w in zip(grads, want_grads):
        assert torch.isfinite(g).all()
        torch.testing.assert_close(g, w, **tolerances(impl, torch.float64))
    assert grads[1][locations.isinf()].eq(0).all()


@pytest.mark.parametrize("impl", IMPLS)
def test_nan_location_gives_nan_for_its_row_only(impl):
    value, shapes, starts, locations, weights = make_inputs([(4, 5)], 2, 3, 2, 4, 2, seed=24)
    supported(impl, value, shapes, starts, locations, weights, grad=False)
    locations[1, 2, 1, 0, 0, 1] = float("nan")
    out = ms_deform_attn(value, shapes, starts, locations, weights, impl=impl).view(2, 3, 2, 4)
    nan = torch.zeros(2, 3, 2, dtype=torch.bool)
    nan[1, 2, 1] = True
    assert out.isnan().all(-1).eq(nan).all() and not out[~nan].isnan().any()


@pytest.mark.parametrize(
    "starts",
    [
        pytest.param(torch.tensor([0, 7]), id="cpu-tensor"),
        pytest.param([0, 21], id="list"),
        pytest.param([0], id="list-too-short"),
        pytest.param(torch.tensor([1, 20]), id="cpu-tensor-offset"),
    ],
)
@pytest.mark.parametrize("shapes_as", ["list", "tensor"])
def test_inconsistent_level_start_index_is_rejected(starts, shapes_as):
    value, shapes, _, locations, weights = make_inputs([(4, 5), (2, 3)], 1, 3, 2, 4, 2, seed=25)
    shapes = shapes.tolist() if shapes_as == "list" else shapes
    with pytest.raises(ValueError, match=r"level_start_index must .*got \[?"):
        ms_deform_attn(value, shapes, starts, locations, weights)


@pytest.mark.parametrize("starts", [torch.tensor([0, 20]), [0, 20], (0, 20), None])
def test_consistent_level_start_index_in_every_form_is_accepted(starts):
    value, shapes, _, locations, weights = make_inputs([(4, 5), (2, 3)], 1, 3, 2, 4, 2, seed=25)
    want = ms_deform_attn_reference(value, shapes, None, locations, weights)
    torch.testing.assert_close(ms_deform_attn(value, shapes.tolist(), starts, locations, weights), want)


@pytest.mark.slow
@pytest.mark.skipif(
    "cpu" in attnops.registry.implementation("deformable", "triton").devices
    or attnops.registry.implementation("deformable", "triton").unavailable_reason() is not None,
    reason="the Triton kernels run on the CPU in this process (or triton is missing)",
)
def test_triton_edges_under_the_interpreter_in_a_fresh_process():
    """The "triton" cases above, in a child pytest with TRITON_INTERPRET=1 set before import."""
    env = dict(os.environ, TRITON_INTERPRET="1")
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "triton", os.path.abspath(__file__)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0 and " passed" in proc.stdout and "failed" not in proc.stdout, tail


def test_computed_level_start_index_is_made_once_per_shapes():
    """A call with list shapes and no level_start_index creates no host tensor per call: the
    offsets computed for the same shapes and device are the same (cached) tensor, and right;
    the public helper still returns a fresh tensor each time (a caller may write to it)."""
    shapes = [(3, 4), (2, 2), (1, 3)]
    value = torch.randn(2, 19, 2, 4)
    loc = torch.rand(2, 5, 2, 3, 2, 2)
    attn = torch.rand(2, 5, 2, 3, 2)
    first = MSDeformInputs.validate(value, shapes, None, loc, attn).level_start_index
    again = MSDeformInputs.validate(value, [list(p) for p in shapes], None, loc, attn).level_start_index
    assert first is again and first.tolist() == [0, 12, 16]
    other = MSDeformInputs.validate(
        torch.randn(2, 17, 2, 4), [(3, 4), (1, 5)], None, loc[:, :, :, :2], attn[:, :, :, :2]
    )
    assert other.level_start_index.tolist() == [0, 12]
    a, b = (
        level_start_index_from_shapes(shapes, torch.device("cpu")),
        level_start_index_from_shapes(shapes, torch.device("cpu")),
    )
    assert a is not b and a.tolist() == b.tolist() == [0, 12, 16]
