"""``ms_deform_attn`` remembers validated calls per signature (``attnops.deformable.call_cache``):
a remembered call computes what a validated one does, and nothing that validation or selection
would refuse or choose differently ever takes a remembered entry."""

from __future__ import annotations

import pytest
import torch

import attnops
from attnops.deformable import call_cache, ms_deform_attn
from attnops.registry import Implementation

LEVELS = [(3, 4), (2, 2)]
S = sum(h * w for h, w in LEVELS)


def inputs(B=2, Q=5, M=2, D=3, P=2, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    value = torch.randn(B, S, M, D, generator=g, dtype=dtype)
    loc = torch.rand(B, Q, M, len(LEVELS), P, 2, generator=g, dtype=dtype) * 1.2 - 0.1
    attn = torch.rand(B, Q, M, len(LEVELS), P, generator=g, dtype=dtype)
    return value, loc, attn


@pytest.fixture(autouse=True)
def fresh_cache():
    call_cache.clear()
    yield
    call_cache.clear()


@pytest.mark.parametrize("impl", ["auto", "torch", "reference"])
def test_a_remembered_call_equals_a_validated_one_for_new_data(impl):
    value, loc, attn = inputs()
    ms_deform_attn(value, LEVELS, None, loc, attn, impl=impl)  # remembered
    assert len(call_cache._CALLS) == 1
    value, loc, attn = inputs(seed=1)  # same signature, new values
    got = ms_deform_attn(value, LEVELS, None, loc, attn, impl=impl)
    with call_cache.call_cache(False):
        want = ms_deform_attn(value, LEVELS, None, loc, attn, impl=impl)
    assert torch.equal(got, want)
    assert len(call_cache._CALLS) == 1  # a hit stores nothing new


def test_gradients_through_a_remembered_call_equal_a_validated_one():
    value, loc, attn = inputs()
    ms_deform_attn(value, LEVELS, None, loc, attn)
    grads = []
    for enabled in (True, False):
        leaves = [t.clone().requires_grad_() for t in (value, loc, attn)]
        with call_cache.call_cache(enabled):
            out = ms_deform_attn(leaves[0], LEVELS, None, leaves[1], leaves[2])
        grads.append(torch.autograd.grad(out.square().sum(), leaves))
    for a, b in zip(*grads):
        assert torch.equal(a, b)


def test_a_changed_shape_is_validated_again():
    value, loc, attn = inputs()
    ms_deform_attn(value, LEVELS, None, loc, attn)
    with pytest.raises(ValueError, match="sum\\(H\\*W\\) == S"):
        ms_deform_attn(value[:, :-1], LEVELS, None, loc, attn)
    with pytest.raises(ValueError, match="attention_weights"):
        ms_deform_attn(value, LEVELS, None, loc, attn[..., :1])


@pytest.mark.parametrize("bad", [[(3.0, 4.0), (2, 2)], [(True, 4), (2, 2)]], ids=["float", "bool"])
def test_pairs_equal_to_int_pairs_but_not_ints_still_raise(bad):
    value, loc, attn = inputs()
    ms_deform_attn(value, LEVELS, None, loc, attn)  # (3, 4) == (3.0, 4.0) and hash alike
    with pytest.raises(ValueError, match="spatial_shapes\\[0\\]"):
        ms_deform_attn(value, bad, None, loc, attn)


def test_list_pairs_hit_the_tuple_entry():
    value, loc, attn = inputs()
    ms_deform_attn(value, [list(p) for p in LEVELS], None, loc, attn)
    ms_deform_attn(value, tuple(LEVELS), None, loc, attn)
    assert len(call_cache._CALLS) == 1


def test_cpu_tensor_shapes_are_validated_every_call():
    value, loc, attn = inputs()
    shapes = torch.tensor(LEVELS)
    ms_deform_attn(value, shapes, None, loc, attn)
    assert len(call_cache._CALLS) == 0  # its values are read by the checks: never remembered
    shapes[0, 0] = 4  # in place: same tensor, same metadata, now wrong
    with pytest.raises(ValueError, match="sum\\(H\\*W\\)"):
        ms_deform_attn(value, shapes, None, loc, attn)


def test_a_given_level_start_index_list_or_cpu_tensor_is_checked_every_call():
    value, loc, attn = inputs()
    ms_deform_attn(value, LEVELS, [0, 12], loc, attn)
    ms_deform_attn(value, LEVELS, torch.tensor([0, 12]), loc, attn)
    assert len(call_cache._CALLS) == 0
    with pytest.raises(ValueError, match="level_start_index"):
        ms_deform_attn(value, LEVELS, [0, 11], loc, attn)


def test_grad_mode_and_requires_grad_are_part_of_the_signature():
    value, loc, attn = inputs()
    ms_deform_attn(value, LEVELS, None, loc, attn)
    ms_deform_attn(value.requires_grad_(), LEVELS, None, loc, attn)
    with torch.no_grad():
        ms_deform_attn(value, LEVELS, None, loc, attn)
    assert len(call_cache._CALLS) == 3


def test_a_new_implementation_is_seen_by_the_next_call(monkeypatch):
    op = attnops.registry.get("deformable")
    monkeypatch.setattr(op, "implementations", dict(op.implementations))  # restored after the test
    value, loc, attn = inputs()
    ms_deform_attn(value, LEVELS, None, loc, attn)  # remembered: auto chose a built-in
    calls = []

    def spy(value, spatial_shapes, level_start_index, sampling_locations, attention_weights):
        calls.append(spatial_shapes)
        return torch.zeros(value.shape[0], sampling_locations.shape[1], value.shape[2] * value.shape[3])

    attnops.register_implementation(Implementation("deformable", "test_spy", fn=spy, priority={"cpu": 10**6}))
    ms_deform_attn(value, LEVELS, None, loc, attn)
    assert calls == [tuple(LEVELS)]


def test_selection_errors_are_raised_every_time(monkeypatch):
    op = attnops.registry.get("deformable")
    monkeypatch.setattr(op, "implementations", dict(op.implementations))
    attnops.register_implementation(
        Implementation("deformable", "test_f64_only", fn=lambda **kw: None, dtypes=(torch.float64,))
    )
    value, loc, attn = inputs(dtype=torch.float32)
    for _ in range(2):
        with pytest.raises(ValueError, match="cannot run these inputs: dtype float32 not supported"):
            ms_deform_attn(value, LEVELS, None, loc, attn, impl="test_f64_only")
    assert len(call_cache._CALLS) == 0


def test_the_cache_is_bounded(monkeypatch):
    monkeypatch.setattr(call_cache, "MAX_ENTRIES", 3)
    for q in range(1, 6):
        value, loc, attn = inputs(Q=q)
        ms_deform_attn(value, LEVELS, None, loc, attn)
    assert len(call_cache._CALLS) == 3


def test_nothing_is_remembered_while_compiling(monkeypatch):
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    value, loc, attn = inputs()
    assert call_cache.signature(value, LEVELS, None, loc, attn, "auto") is None
