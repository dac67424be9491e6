"""attnops.integrations.transformers: each family's tiny model, transformers' core against attnops.

For every family a random-init model (tests/hf_cases.py) runs forward + backward with
transformers' own core, routed to attnops, and after the route is removed, in float32, and the
first two in float64. Every core call must reach attnops' dispatch (a spy on ``select``) while
no ``grid_sample`` (transformers' core) runs; the run after ``remove()`` must equal the first bit
for bit. Outputs and every parameter gradient must agree in float64 within the implementation's
declared tolerances, and in float32 be as close to float64 as transformers' own float32 run
(:func:`assert_as_accurate` says why not elementwise). Run::

    python -m pytest -q tests/test_integration_transformers.py   # ~35 s on 2 shared cores
"""

from __future__ import annotations

import dataclasses
import importlib
import pathlib
import subprocess
import sys

import pytest
import torch

transformers = pytest.importorskip("transformers")

from hf_cases import BUILDERS, build, reset_caches  # noqa: E402
from registry_cases import tolerance  # noqa: E402

from attnops.deformable import call_cache, functional  # noqa: E402
from attnops.deformable.inputs import shapes_as_list  # noqa: E402
from attnops.deformable.reference import near_bilinear_kink  # noqa: E402
from attnops.integrations.transformers import (  # noqa: E402
    FAMILIES,
    deformable_modules,
    kernels_mapping,
    restore_transformers,
    use_attnops,
)

REPO = pathlib.Path(__file__).resolve().parents[1]
FAMILY = {family.name: family for family in FAMILIES}


@dataclasses.dataclass
class Spy:
    attnops: list[str] = dataclasses.field(default_factory=list)  # implementation chosen per call
    grid_sample: int = 0  # calls of torch.nn.functional.grid_sample: transformers' core ran
    kinks: int = 0  # samples on the map within KINK[dtype] pixels of a bilinear kink

    def reset(self) -> None:
        self.attnops.clear()
        self.grid_sample = self.kinks = 0


#: Bilinear interpolation's derivative jumps where a sample's pixel coordinate crosses an integer;
#: two correct implementations that round ``x * W`` differently may land on opposite sides
#: (attnops.deformable.reference.near_bilinear_kink). Closer than this, a location gradient may
#: differ by O(|value| * W): the comparisons need inputs without such samples.
KINK = {torch.float32: 1e-5, torch.float64: 1e-10, torch.bfloat16: 1e-2}


def kinks_on_the_map(locations: torch.Tensor, spatial_shapes) -> int:
    """Samples near a kink whose bilinear footprint touches the map (outside, every gradient is 0)."""
    near = near_bilinear_kink(locations, spatial_shapes, eps=KINK.get(locations.dtype, 1e-5))
    size = torch.tensor(shapes_as_list(spatial_shapes), dtype=torch.float64).flip(-1).view(1, 1, 1, -1, 1, 2)
    pixel = locations.detach().to(torch.float64) * size - 0.5
    touches = ((pixel >= -1) & (pixel <= size)).all(-1)
    return int((near & touches).sum())


@pytest.fixture
def spy(monkeypatch) -> Spy:
    record = Spy()
    select, grid_sample = functional.select, torch.nn.functional.grid_sample

    def spied_select(operator, impl, inputs):
        chosen = select(operator, impl, inputs)
        record.attnops.append(chosen.name)
        record.kinks += kinks_on_the_map(inputs["sampling_locations"], inputs["spatial_shapes"])
        return chosen

    def spied_grid_sample(*args, **kwargs):
        record.grid_sample += 1
        return grid_sample(*args, **kwargs)

    monkeypatch.setattr(functional, "select", spied_select)
    monkeypatch.setattr(call_cache._REMEMBER, "enabled", False)  # every call selects: the spy sees each
    monkeypatch.setattr(torch.nn.functional, "grid_sample", spied_grid_sample)
    return record


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models: one thread is faster, and two stall on a loaded 2-core machine (10x here)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def no_route_left():
    yield
    assert restore_transformers() == 0, "the test left a route active"


def _tensors(out) -> list[torch.Tensor]:
    """The floating tensors of a model output, in order (ModelOutput, tuples, lists)."""
    if isinstance(out, torch.Tensor):
        return [out] if out.is_floating_point() else []
    if isinstance(out, transformers.utils.ModelOutput):
        out = out.to_tuple()
    if isinstance(out, (tuple, list)):
        return [t for item in out for t in _tensors(item)]
    return []


def run(model, inputs, grad: bool = True):
    """Outputs and parameter gradients of one forward + backward (a fixed random projection of
    every finite output is the loss)."""
    model.zero_grad(set_to_none=True)
    reset_caches(model)
    with torch.set_grad_enabled(grad):
        tensors = _tensors(model(**inputs))
    if grad:
        g = torch.Generator().manual_seed(0)
        loss = sum(
            (t * torch.randn(t.shape, generator=g, dtype=torch.float64).to(t.dtype)).sum()
            for t in tensors
            if t.requires_grad and bool(t.isfinite().all())
        )
        loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return [t.detach().clone() for t in tensors], grads


def _pairs(got, ref):
    """``(what, a, b)`` for every output and gradient of two runs."""
    (outputs, grads), (ref_outputs, ref_grads) = got, ref
    assert len(outputs) == len(ref_outputs) and grads.keys() == ref_grads.keys()
    for i, (a, b) in enumerate(zip(outputs, ref_outputs)):
        yield f"output {i}", a, b
    for name in grads:
        yield f"grad of {name}", grads[name], ref_grads[name]


def assert_close_to_scale(a: torch.Tensor, b: torch.Tensor, what: str, atol: float, rtol: float) -> None:
    """``|a - b| <= atol + rtol * max|b|`` elementwise: ``rtol`` relative to the tensor's scale,
    not to each entry (a model's gradients have entries near zero that no rtol can hold)."""
    finite = b[b.isfinite()]
    scale = float(finite.abs().max()) if finite.numel() else 0.0
    torch.testing.assert_close(a, b, atol=atol + rtol * scale, rtol=rtol, equal_nan=True, msg=lambda m: f"{what}: {m}")


def assert_same(got, ref, atol: float = 0.0, rtol: float = 0.0) -> None:
    """Outputs and gradients equal within the tolerances (bit for bit by default)."""
    for what, a, b in _pairs(got, ref):
        assert_close_to_scale(a, b, what, atol, rtol)


def assert_as_accurate(got32, ref32, ref64, atol: float, rtol: float) -> None:
    """attnops in float32 is as close to float64 as transformers' own float32, per tensor:
    ``|got32 - ref64| <= 2 |ref32 - ref64| + atol sqrt(n) + rtol |ref64|`` (Euclidean norms).

    An elementwise comparison of two float32 runs cannot tell a wrong core from rounding: a
    model's float32 noise lands on the small entries of large gradients (the Swin patch
    embedding's in Grounding DINO: max 148, transformers' float32 off its float64 by 4.7e-3) and
    is all there is of gradients that vanish exactly (a bias before GroupNorm, a GroupNorm of
    one element per group on a 1x1 level, amplified by 1/sqrt(eps)).
    """
    for (what, a, c), (_, b, _) in zip(_pairs(got32, ref64), _pairs(ref32, ref64)):
        finite = c.isfinite()
        assert torch.equal(a.isfinite(), finite) and torch.equal(b.isfinite(), finite), f"{what}: inf/NaN differ"
        a, b, c = (t[finite].to(torch.float64) for t in (a, b, c))
        error, own = float((a - c).norm()), float((b - c).norm())
        allowed = 2 * own + atol * c.numel() ** 0.5 + rtol * float(c.norm())
        assert error <= allowed, (
            f"{what}: float32 error against float64 {error:.3g} > {allowed:.3g} allowed "
            f"(transformers' own float32 error {own:.3g})"
        )


def count_core_calls(model) -> list[int]:
    """A counter that every patch point's forward increments (forward hooks)."""
    calls = [0]
    for _, module, _ in deformable_modules(model):
        module.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


def originals(model) -> dict[str, object]:
    """What a route replaces, as transformers left it: instance attributes and module functions."""
    found = {}
    for name, module, family in deformable_modules(model):
        found[f"{name}.forward"] = vars(module).get("forward")
        if family.attribute is not None:
            found[f"{name}.{family.attribute}"] = vars(module)[family.attribute]
        elif family.function is not None:
            found[family.function] = getattr(importlib.import_module(family.module), family.function)
    return found


def test_every_family_has_a_case():
    assert sorted(BUILDERS) == sorted(FAMILY)


@pytest.mark.parametrize("name", list(BUILDERS))
def test_family_matches_transformers_and_undo_restores_it(name, spy):
    model, inputs = build(name)
    cores = list(deformable_modules(model))
    assert cores and {family.name for _, _, family in cores} == {name}
    before = originals(model)
    calls = count_core_calls(model)

    ref = run(model, inputs)
    assert spy.attnops == [] and spy.grid_sample > 0  # transformers' own core ran
    n_calls, calls[0] = calls[0], 0
    assert n_calls >= len(cores)

    spy.reset()
    with use_attnops(model) as route:
        got = run(model, inputs)
    assert route.families == (FAMILY[name].title,) and route.modules == tuple(n for n, _, _ in cores)
    assert len(spy.attnops) == calls[0] == n_calls, "every core call must reach attnops, once"
    assert spy.grid_sample == 0, "transformers' grid_sample core still ran"
    assert set(spy.attnops) == {"torch"}  # impl="auto" on the CPU
    assert spy.kinks == 0, f"{spy.kinks} samples sit on a bilinear kink: pick another seed in hf_cases.SEEDS"

    spy.reset()
    again = run(model, inputs)
    assert spy.attnops == [] and spy.grid_sample > 0
    assert_same(again, ref)  # transformers' core again, bit for bit
    assert originals(model) == before

    # float64: within the implementation's declared tolerances of transformers
    model64, inputs64 = build(name, torch.float64)
    ref64 = run(model64, inputs64)
    with use_attnops(model64):
        got64 = run(model64, inputs64)
    assert spy.kinks == 0, f"{spy.kinks} samples sit on a bilinear kink: pick another seed in hf_cases.SEEDS"
    assert_same(got64, ref64, **tolerance("deformable", "torch", torch.float64))
    # float32: as close to float64 as transformers' own float32
    assert_as_accurate(got, ref, ref64, **tolerance("deformable", "torch", torch.float32))


def test_named_implementation_is_the_one_that_runs(spy):
    # float64: an elementwise comparison of two float32 models is rounding (see assert_as_accurate)
    model, inputs = build("deformable_detr", torch.float64)
    ref = run(model, inputs)
    with use_attnops(model, impl="reference"):
        got = run(model, inputs)
    assert spy.attnops and set(spy.attnops) == {"reference"}
    assert_same(got, ref, **tolerance("deformable", "reference", torch.float64))


@pytest.mark.parametrize("name", ["deformable_detr", "mask2former", "d_fine"])
def test_bf16_autocast_core_returns_float32_like_transformers(name, spy):
    """Under bf16 autocast transformers' core runs grid_sample in float32 and returns float32;
    the routed core returns the same dtype and values that agree to bf16 precision."""
    model, inputs = build(name)
    dtypes: list[torch.dtype] = []
    for _, module, _ in deformable_modules(model):
        module.register_forward_hook(
            lambda _m, _i, out: dtypes.append((out[0] if isinstance(out, tuple) else out).dtype)
        )
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref = run(model, inputs, grad=False)
        hf_dtypes, dtypes[:] = list(dtypes), []
        with use_attnops(model):
            got = run(model, inputs, grad=False)
    assert spy.attnops
    assert dtypes == hf_dtypes
    if FAMILY[name].convention == "layer":  # the core module's own output
        assert set(dtypes) == {torch.float32}
    assert [t.dtype for t in got[0]] == [t.dtype for t in ref[0]]
    assert_same(got, ref, **tolerance("deformable", "torch", torch.bfloat16))


def test_discrete_method_stays_transformers(spy):
    """RT-DETR v2's method="discrete" rounds to pixels: not this operator, transformers' code runs."""
    model, inputs = build("rt_detr_v2")
    for _, module, _ in deformable_modules(model):
        module.method = "discrete"
    ref = run(model, inputs, grad=False)
    with use_attnops(model):
        got = run(model, inputs, grad=False)
    assert spy.attnops == []
    assert_same(got, ref)


def test_global_route_covers_models_built_before_and_after(spy):
    before = {name: build(name) for name in ("deformable_detr", "mask2former", "d_fine")}
    modules = {f.name: importlib.import_module(f.module) for f in FAMILIES if f.name in before}
    layer_forward = vars(modules["deformable_detr"].MultiScaleDeformableAttention)["forward"]
    mask2former_core = modules["mask2former"].multi_scale_deformable_attention
    d_fine_class = modules["d_fine"].DFineMultiscaleDeformableAttention
    refs = {name: run(*case, grad=False) for name, case in before.items()}

    spy.reset()
    route = use_attnops()
    assert "Deformable DETR" in route.families and "D-FINE" in route.families and not route.skipped
    after = build("d_fine")  # built while routed: its __init__ stores the function through the route
    for name, (model, inputs) in before.items():
        calls = count_core_calls(model)
        spy.reset()
        got = run(model, inputs, grad=False)
        assert len(spy.attnops) == calls[0] > 0 and spy.grid_sample == 0, name
        assert_same(got, refs[name], **tolerance("deformable", "torch", torch.float32))
    spy.reset()
    run(*after, grad=False)
    assert spy.attnops and spy.grid_sample == 0

    route.remove()
    assert vars(modules["deformable_detr"].MultiScaleDeformableAttention)["forward"] is layer_forward
    assert modules["mask2former"].multi_scale_deformable_attention is mask2former_core
    assert "ms_deformable_attn_core" not in vars(d_fine_class)
    spy.reset()
    for model, inputs in [*before.values(), after]:
        run(model, inputs, grad=False)
    assert spy.attnops == [] and spy.grid_sample > 0


@pytest.mark.parametrize("name", ["deformable_detr", "mask2former", "d_fine"])
def test_model_route_wins_over_the_global_one(name, spy):
    model, inputs = build(name)
    with use_attnops(impl="torch"), use_attnops(model, impl="reference"):
        run(model, inputs, grad=False)
    assert spy.attnops and set(spy.attnops) == {"reference"}


def test_restore_transformers_removes_every_route():
    (model, _), (other, _) = build("deformable_detr"), build("mask2former")
    routes = [use_attnops(model), use_attnops(other), use_attnops()]
    assert all(r.active for r in routes)
    assert restore_transformers() == 3
    assert not any(r.active for r in routes)
    assert all("forward" not in vars(m) for _, m, _ in deformable_modules(model))


def test_routing_twice_raises_and_changes_nothing():
    model, _ = build("deformable_detr")
    decoder_core = [m for n, m, _ in deformable_modules(model) if ".decoder." in n]
    with use_attnops(model.model.decoder):
        with pytest.raises(ValueError, match="already routed to attnops"):
            use_attnops(model)  # the encoder's cores come first: they must be put back
        assert all("forward" not in vars(m) for n, m, _ in deformable_modules(model) if ".encoder." in n)
        assert all("forward" in vars(m) for m in decoder_core)
    with use_attnops():
        with pytest.raises(ValueError, match="already routed to attnops"):
            use_attnops()


def test_a_model_without_deformable_attention_raises():
    with pytest.raises(ValueError, match="Sequential has no deformable attention core.*Deformable DETR"):
        use_attnops(torch.nn.Sequential(torch.nn.Linear(2, 2)))
    with pytest.raises(TypeError, match="must be a torch.nn.Module"):
        use_attnops("DeformableDetrForObjectDetection")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown implementation 'fast'"):
        use_attnops(build("deformable_detr")[0], impl="fast")


def test_remove_leaves_a_later_replacement_alone():
    model, _ = build("deformable_detr")
    core = next(m for _, m, _ in deformable_modules(model))
    route = use_attnops(model)
    later = object()
    core.forward = later
    with pytest.warns(RuntimeWarning, match="was replaced after use_attnops"):
        route.remove()
    assert vars(core)["forward"] is later


def test_kernels_layer_mapping_routes_the_layer(spy):
    kernels = pytest.importorskip("kernels")
    model, inputs = build("deformable_detr")
    ref = run(model, inputs, grad=False)
    with kernels.use_kernel_mapping(kernels_mapping("torch"), inherit_mapping=False):
        kernels.kernelize(model, mode=kernels.Mode.INFERENCE, device="cpu")
    spy.reset()
    got = run(model, inputs, grad=False)
    assert len(spy.attnops) == len(list(deformable_modules(model))) and spy.grid_sample == 0
    assert_same(got, ref, **tolerance("deformable", "torch", torch.float32))


_ISOLATION = """
import sys
import attnops, attnops.integrations
print("transformers" in sys.modules)
sys.modules["transformers"] = None  # as if it were not installed
try:
    import attnops.integrations.transformers
except ImportError as exc:
    print(exc)
"""


@pytest.fixture(scope="module")
def fresh_interpreter() -> list[str]:
    """What a fresh interpreter prints for _ISOLATION, run from the repository root (so this
    checkout's attnops is imported, not an installed one)."""
    done = subprocess.run([sys.executable, "-c", _ISOLATION], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


def test_import_attnops_never_imports_transformers(fresh_interpreter):
    assert fresh_interpreter[0] == "False"


def test_missing_transformers_says_how_to_install_it(fresh_interpreter):
    assert "needs the transformers package: pip install 'attnops-posehead[transformers]'" in fresh_interpreter[1]
