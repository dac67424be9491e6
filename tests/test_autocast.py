"""What every operator returns under ``torch.autocast``: one output dtype per family, the same
for all its implementations (the rule is in each family's ``functional.py`` docstring):

=================  ==========================================  ==================================
family             under autocast(dtype), inputs float32       inputs already in dtype
=================  ==========================================  ==================================
global             dtype (the matmuls / SDPA run in dtype)     dtype
shifted_window     dtype                                       dtype
early_fusion       dtype                                       dtype
deformable         float32: value's dtype, autocast or not     dtype (value's dtype)
=================  ==========================================  ==================================

Deformable attention is computed in float32 (float64 for float64 inputs) whatever autocast says
and returned in ``value``'s dtype, so inside a model, where ``value`` comes from a projection
that autocast runs in ``dtype``, it returns ``dtype`` like the dense families. (Hugging Face's
``multi_scale_deformable_attention`` returns float32 there, because autocast runs
``grid_sample`` in float32; the ``reference`` here turns autocast off inside and casts back.)

Numbers are checked too: each result is within a few units of the last place of its dtype
(the implementation's declared tolerance for that dtype, at least :data:`ROUNDED`) of the
float64 reference on the same inputs. CUDA float16/bfloat16 runs are marked
``gpu`` (skipped without a CUDA device).
"""

from __future__ import annotations

import pytest
import torch
from registry_cases import implementations, require, tolerance

import attnops
from attnops.bench import SHAPES, make_case

FAMILIES = ["global", "shifted_window", "early_fusion", "deformable"]

#: the output dtype under autocast(dtype) of float32 inputs
RULE = {"global": "autocast", "shifted_window": "autocast", "early_fusion": "autocast", "deformable": "value"}


#: (atol, rtol) of a result that autocast computed in a low-precision dtype (every intermediate
#: rounded, as SDPA's tolerances against the reference allow); a looser declared one is kept
ROUNDED = {torch.bfloat16: (3e-2, 5e-2), torch.float16: (5e-3, 1e-2), torch.float32: (0.0, 0.0)}


def close_enough(family: str, impl: str, dtype: torch.dtype) -> dict[str, float]:
    declared = tolerance(family, impl, dtype)
    atol, rtol = ROUNDED[dtype]
    return {"atol": max(declared["atol"], atol), "rtol": max(declared["rtol"], rtol)}


def cases(device: str, dtypes):
    return [
        pytest.param(family, p.values[0], device, dtype, id=f"{family}-{p.values[0]}-{device}-{str(dtype)[6:]}")
        for family in FAMILIES
        for p in implementations(family)
        for dtype in dtypes
    ]


def _gpu(params):
    return [pytest.param(*p.values, id=p.id, marks=pytest.mark.gpu) for p in params]


def _to(kwargs, dtype):
    return {k: v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in kwargs.items()}


def run_under_autocast(family, impl, device, dtype, input_dtype):
    case = make_case(family, SHAPES[family]["small"], 2, device, torch.float32)
    kwargs = _to(case.kwargs, input_dtype)
    require(family, impl, kwargs)
    function = attnops.get(family).function
    leaves = {
        k: v.detach().clone().requires_grad_()
        for k, v in kwargs.items()
        if isinstance(v, torch.Tensor) and v.is_floating_point()
    }
    with torch.autocast(device, dtype=dtype):
        out = function(**{**kwargs, **leaves}, impl=impl)
    # the float64 reference on the inputs as given
    want = function(**_to(kwargs, torch.float64), impl="reference")
    return out, want, leaves


@pytest.mark.parametrize(
    "family, impl, device, dtype",
    cases("cpu", [torch.bfloat16]) + _gpu(cases("cuda", [torch.bfloat16, torch.float16])),
)
def test_float32_inputs_under_autocast(family, impl, device, dtype):
    out, want, leaves = run_under_autocast(family, impl, device, dtype, torch.float32)
    expected = dtype if RULE[family] == "autocast" else torch.float32
    assert out.dtype == expected, f"{family}:{impl} returned {out.dtype} under autocast({dtype})"
    torch.testing.assert_close(out.double(), want, **close_enough(family, impl, expected))
    out.float().square().sum().backward()
    for name, leaf in leaves.items():  # gradients in each input's own dtype
        assert leaf.grad is not None and leaf.grad.dtype == leaf.dtype, name


@pytest.mark.parametrize(
    "family, impl, device, dtype",
    cases("cpu", [torch.bfloat16]) + _gpu(cases("cuda", [torch.bfloat16, torch.float16])),
)
def test_low_precision_inputs_under_autocast(family, impl, device, dtype):
    out, want, leaves = run_under_autocast(family, impl, device, dtype, dtype)
    assert out.dtype == dtype, f"{family}:{impl} returned {out.dtype} for {dtype} inputs under autocast"
    torch.testing.assert_close(out.double(), want, **close_enough(family, impl, dtype))


@pytest.mark.parametrize("impl", [p.values[0] for p in implementations("deformable")])
@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.gpu)])
def test_msdeformattn_under_autocast_returns_autocast_dtype(impl, device):
    """In the module, value comes from value_proj (run in bfloat16 by autocast), and the locations
    are float32 (reference points plus offsets): every implementation returns bfloat16 from the
    core, and the module's output projection bfloat16 too."""
    torch.manual_seed(0)
    module = attnops.MSDeformAttn(d_model=16, n_levels=2, n_heads=2, n_points=2, impl=impl).to(device)
    shapes = [(6, 5), (3, 3)]
    query = torch.randn(2, 7, 16, device=device)
    flatten = torch.randn(2, 39, 16, device=device)
    ref = torch.rand(2, 7, 2, 2, device=device)
    core_dtypes = []  # what the core returned: the input of the output projection
    module.output_proj.register_forward_hook(lambda mod, args, out: core_dtypes.append(args[0].dtype))
    value = torch.randn(2, 39, 2, 8, device=device, dtype=torch.bfloat16)
    require("deformable", impl, dict(value=value, sampling_locations=torch.rand(2, 7, 2, 2, 2, 2, device=device)))
    with torch.autocast(device, dtype=torch.bfloat16):
        out = module(query, ref, flatten, shapes, None)
    assert core_dtypes == [torch.bfloat16] and out.dtype == torch.bfloat16
    with torch.no_grad():
        want = module.float()(query, ref, flatten, shapes, None)
    torch.testing.assert_close(out.float(), want, atol=5e-2, rtol=5e-2)
