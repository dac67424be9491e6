"""FLOP counts of every operator family × implementation against hand-derived counts.

Convention (``torch.utils.flop_counter``): 2 FLOPs per multiply-add of a matrix product;
softmax, masks, biases and elementwise work are not counted.

Two counters are checked:

* ``attnops.bench.count_flops`` — what ``attnops bench`` and ``posehead report`` use:
  ``FlopCounterMode`` plus the SDPA formula for the CPU flash kernel, which PyTorch lacks;
* plain ``torch.utils.flop_counter.FlopCounterMode`` — what a user gets. Where it counts 0
  because an implementation uses ops it has no formula for, the case is marked
  ``xfail(strict=True)`` with the reason (:data:`NOT_COUNTED_BY_FLOPCOUNTERMODE`): when the
  owner registers a formula the test passes, strict xfail fails it, and the mark goes.

Deformable attention is counted by the formula of ``attnops.flops`` on every CPU implementation:
the ``torch.library`` op has it registered (``"torch"``, ``"triton"``), and the reference's
``grid_sample`` has the formula ``attnops.flops`` registers, with its weighted sum a counted
matrix product; the two add up to the op's formula, forward and backward.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

import attnops
from attnops.bench import SHAPES, ShapeSpec, count_flops, deformable_flops, flop_counter, make_case

FAMILIES = ["global", "shifted_window", "early_fusion", "deformable"]

# Fixed small shapes, chosen so every term of the formulas differs (Nq != Nk, a map that is
# not a multiple of the window, ...).
CASES = {
    "global": ShapeSpec("global", "test", dict(heads=3, Nq=7, Nk=11, d=8), {"default": 2}),
    "shifted_window": ShapeSpec(
        "shifted_window", "test", dict(heads=2, H=10, W=12, d=8, window=4, shift=2), {"default": 2}
    ),
    "early_fusion": ShapeSpec("early_fusion", "test", dict(heads=2, Np=13, No=5, d=8), {"default": 2}),
    "deformable": ShapeSpec(
        "deformable", "test", dict(levels=((6, 5), (3, 3)), Q=7, heads=2, d=8, points=3), {"default": 2}
    ),
}
BATCH = 2


def hand_forward_flops(family: str, p: dict, B: int = BATCH) -> int:
    """Forward FLOPs derived by hand from each family's definition."""
    if family == "global":
        # scores = q kᵀ: (Nq x d) @ (d x Nk) per (b, h); out = P v: (Nq x Nk) @ (Nk x d)
        return 2 * B * p["heads"] * p["Nq"] * p["Nk"] * p["d"] * 2
    if family == "shifted_window":
        # the map is padded to whole windows: ceil(H/w) * ceil(W/w) windows of N = w² tokens,
        # each a dense attention of N queries over N keys
        w = p["window"]
        windows = math.ceil(p["H"] / w) * math.ceil(p["W"] / w)
        N = w * w
        return 2 * B * windows * p["heads"] * N * N * p["d"] * 2
    if family == "early_fusion":
        # No object queries over Np patch keys + No object keys, one softmax: QKᵀ and AV
        return 2 * B * p["heads"] * p["No"] * (p["Np"] + p["No"]) * p["d"] * 2
    if family == "deformable":
        # per (b, q, head, level, point) and channel: bilinear interpolation of 4 corners
        # (4 MACs) + the attention weight (1 MAC) = 5 MACs
        levels = len(p["levels"])
        return 2 * 5 * B * p["Q"] * p["heads"] * levels * p["points"] * p["d"]
    raise AssertionError(family)


def hand_forward_backward_flops(family: str, p: dict, fused: bool, B: int = BATCH) -> int:
    """Forward + backward. Each matmul C = A B has two backward matmuls (dA = dC Bᵀ, dB = Aᵀ dC),
    so explicit matmuls (the references, and SDPA when it falls back to its math path) cost 3x
    the forward. A fused SDPA backward recomputes the scores first (one more matmul):
    2 + 5 = 7 matmuls, 3.5x the forward."""
    fwd = hand_forward_flops(family, p, B)
    if family == "deformable":
        return 3 * fwd  # attnops.flops: the backward is twice the forward
    return fwd * 7 // 2 if fused else 3 * fwd


#: (family, impl, device) → why plain FlopCounterMode counts 0 there, and whose fix it is
#: (device "*": every device).
NOT_COUNTED_BY_FLOPCOUNTERMODE: dict[tuple[str, str, str], str] = {}

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def runnable_cases():
    """(family, impl, device) for every registered implementation of the built-in families on
    every device here; those that cannot run small float32 inputs are skipped with their reasons."""
    out = []
    for device in DEVICES:
        for family in FAMILIES:
            for impl in attnops.list_implementations(family):
                reason = NOT_COUNTED_BY_FLOPCOUNTERMODE.get(
                    (family, impl, device)
                ) or NOT_COUNTED_BY_FLOPCOUNTERMODE.get((family, impl, "*"))
                out.append(pytest.param(family, impl, device, reason, id=f"{family}-{impl}-{device}"))
    return out


def _case(family: str, impl: str, device: str, requires_grad: bool = False):
    case = make_case(family, CASES[family], BATCH, device, torch.float32, requires_grad=requires_grad)
    with torch.set_grad_enabled(requires_grad):
        reasons = attnops.registry.implementation(family, impl).not_supported_reasons(case.kwargs)
    if reasons:
        pytest.skip(f"{family}:{impl} cannot run float32 {device} inputs here: {'; '.join(reasons)}")
    return case


@pytest.mark.parametrize("family, impl, device, uncounted", runnable_cases())
def test_bench_counter_matches_hand_count(family, impl, device, uncounted):
    """What the bench reports for one forward call equals the hand count."""
    case = _case(family, impl, device)
    expected = hand_forward_flops(family, CASES[family].params)
    if family == "deformable":
        assert deformable_flops(CASES[family], BATCH) == expected
    counted = count_flops(lambda: case.call(impl))
    # where FlopCounterMode has no formula it sees nothing, never a wrong count
    assert counted in ((0, expected) if uncounted else (expected,))


@pytest.mark.parametrize("family, impl, device, uncounted", runnable_cases())
def test_plain_flopcountermode_matches_hand_count(request, family, impl, device, uncounted):
    """What a user's own ``FlopCounterMode`` reports for one forward call."""
    case = _case(family, impl, device)
    if uncounted:
        request.applymarker(pytest.mark.xfail(strict=True, reason=uncounted))
    with FlopCounterMode(display=False) as counter:
        case.call(impl)
    assert counter.get_total_flops() == hand_forward_flops(family, CASES[family].params)


@pytest.mark.parametrize("family, impl, device, uncounted", runnable_cases())
def test_forward_backward_count(family, impl, device, uncounted):
    """Forward + backward (gradients of every input), as ``attnops bench --backward`` counts."""
    case = _case(family, impl, device, requires_grad=True)
    impl_record = attnops.registry.implementation(family, impl)
    if not impl_record.differentiable:
        pytest.skip(f"{family}:{impl} has no backward")
    out = case.call(impl)
    grad = torch.ones_like(out)

    def forward_backward():
        return torch.autograd.grad(case.call(impl), case.grad_inputs, grad, allow_unused=True)

    with flop_counter() as counter:
        forward_backward()
    ops = {str(op) for op in counter.get_flop_counts().get("Global", {})}
    # which SDPA kernel ran depends on the inputs (a float mask or grads may select the math path)
    fused = any("_scaled_dot_product" in op and op.endswith("_backward") for op in ops)
    expected = hand_forward_backward_flops(family, CASES[family].params, fused)
    if family == "deformable":
        assert deformable_flops(CASES[family], BATCH, backward=True) == expected
    assert counter.get_total_flops() in ((0, expected) if uncounted else (expected,))


def test_named_shapes_cover_every_family():
    """Every built-in family has the ``small`` and ``ycbv`` shapes; deformable also the
    encoder and decoder shapes of issue 3, with their batch sizes."""
    for family in FAMILIES:
        assert {"small", "ycbv"} <= set(SHAPES[family])
    d = SHAPES["deformable"]
    assert {"ycbv-enc", "coco-enc", "dec"} <= set(d)
    enc = d["ycbv-enc"]
    assert sum(h * w for h, w in enc.params["levels"]) == 6380
    assert (enc.params["heads"], enc.params["d"], len(enc.params["levels"]), enc.params["points"]) == (8, 32, 4, 4)
    assert (enc.batch_for("cpu"), enc.batch_for("cuda")) == (1, 8)
    assert d["coco-enc"].batch_for("cpu") == 2 and d["coco-enc"].params["levels"][0] == (100, 167)
    assert d["dec"].params["Q"] == 60 and d["dec"].batch_for("cuda") == 8
    # ycbv-enc: 10 * B*Q*M*L*P*D at batch 1
    assert deformable_flops(enc, 1) == 10 * 6380 * 8 * 4 * 4 * 32


def test_model_flops_count_deformable_once():
    """posehead.report counts deformable sampling once, whichever implementation runs: every
    CPU implementation is counted by FlopCounterMode itself (nothing added), and one it cannot
    see gets the formula added, for the same total."""
    import posehead
    from posehead.measure import count_model_flops

    tiny = dict(
        d_model=16,
        n_heads=2,
        ffn_dim=16,
        encoder_layers=1,
        decoder_layers=1,
        num_objects=2,
        num_classes=3,
        stem_channels=8,
    )
    images, K = torch.rand(1, 3, 64, 64), torch.eye(3)[None]
    counts = {}
    for impl in ("reference", "auto", "uncounted"):  # auto: the "torch" op on the CPU
        model = posehead.build_model("model_b", impl="reference" if impl == "uncounted" else impl, **tiny)
        if impl == "uncounted":  # as an implementation FlopCounterMode cannot see: no ops counted in the core
            from attnops.deformable import module as deformable_module

            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(deformable_module, "ms_deform_attn", _uncounted_ms_deform_attn)
                counts[impl] = count_model_flops(model, images, K)
        else:
            counts[impl] = count_model_flops(model, images, K)
    assert counts["reference"]["total"] == counts["auto"]["total"] == counts["uncounted"]["total"] > 0
    cfg = model.config
    S = sum((64 // s) * (64 // s) for s in cfg.strides)  # tokens of all levels
    L, P, M, D = len(cfg.strides), cfg.n_points, cfg.n_heads, cfg.d_model // cfg.n_heads
    expected = 10 * M * L * P * D * (S * cfg.encoder_layers + cfg.num_queries * cfg.decoder_layers)
    for impl, c in counts.items():
        assert c["deformable"] == expected, impl
    assert counts["auto"]["deformable_formula"] == counts["reference"]["deformable_formula"] == 0
    assert "attnops.ms_deform_attn" in counts["auto"]["by_op"] and "grid_sampler_2d" in counts["reference"]["by_op"]
    assert counts["uncounted"]["deformable_formula"] == expected


def _uncounted_ms_deform_attn(value, spatial_shapes, level_start_index, sampling_locations, attention_weights, impl):
    """The reference's result, with every op hidden from FlopCounterMode (as a plugin's may be)."""
    from torch.utils._python_dispatch import _disable_current_modes

    with _disable_current_modes():
        return attnops.ms_deform_attn(
            value, spatial_shapes, level_start_index, sampling_locations, attention_weights, impl="reference"
        )
