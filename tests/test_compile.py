"""``torch.compile(fullgraph=True)`` on the CPU: every implementation of every family, the
``MSDeformAttn`` module with spatial shapes as a list and as a tensor (as Deformable DETR and
Hugging Face pass them), and every posehead preset at the training tests' tiny size.

``fullgraph=True`` raises on any graph break; a counting backend (``aot_eager`` underneath,
which traces the backward too) also checks that each function compiles to one graph and that a
second call with new values of the same shapes reuses it (no recompilation, so no guard on
tensor values). Compiled outputs and gradients must equal eager ones.
"""

from __future__ import annotations

import pytest
import torch
from registry_cases import implementations, require
from train_cases import TINY_MODEL

import attnops
import posehead
from attnops.bench import SHAPES, make_case
from attnops.deformable import level_start_index_from_shapes

FAMILIES = ["global", "shifted_window", "early_fusion", "deformable"]


class CountingBackend:
    """A ``torch.compile`` backend that counts the graphs it is given and runs them with
    ``aot_eager`` (forward and backward traced, run by the eager kernels)."""

    def __init__(self, backend: str = "aot_eager") -> None:
        self.graphs = 0
        self._backend = torch._dynamo.lookup_backend(backend)

    def __call__(self, gm, example_inputs):
        self.graphs += 1
        return self._backend(gm, example_inputs)


def compile_once(fn, backend: str = "aot_eager"):
    torch._dynamo.reset()
    counter = CountingBackend(backend)
    return torch.compile(fn, fullgraph=True, backend=counter), counter


def assert_same(compiled_out, eager_out, compiled_leaves, eager_leaves, **tol):
    torch.testing.assert_close(compiled_out, eager_out, **tol)
    grad = torch.randn(eager_out.shape, generator=torch.Generator().manual_seed(3), dtype=eager_out.dtype)
    got = torch.autograd.grad(compiled_out, compiled_leaves, grad, allow_unused=True)
    want = torch.autograd.grad(eager_out, eager_leaves, grad, allow_unused=True)
    for g, w in zip(got, want):
        assert (g is None) == (w is None)
        if w is not None:
            torch.testing.assert_close(g, w, **tol)


def every_implementation():
    return [
        pytest.param(family, impl.values[0], id=f"{family}-{impl.values[0]}")
        for family in FAMILIES
        for impl in implementations(family)
    ]


@pytest.mark.parametrize("family, impl", every_implementation())
def test_every_implementation_compiles_fullgraph(family, impl):
    """Forward and backward of each family's functional core, one graph, no recompilation."""
    cases = [
        make_case(family, SHAPES[family]["small"], 2, "cpu", torch.float32, requires_grad=True, seed=s) for s in (0, 1)
    ]
    require(family, impl, cases[0].kwargs)
    function = attnops.get(family).function

    def call(kwargs):
        return function(**kwargs, impl=impl)

    compiled, counter = compile_once(call)
    for case in cases:  # the second: new values, same shapes
        eager_leaves = [t.detach().clone().requires_grad_() for t in case.grad_inputs]
        swap = dict(zip(map(id, case.grad_inputs), eager_leaves))
        eager_kwargs = {k: swap.get(id(v), v) for k, v in case.kwargs.items()}
        assert_same(compiled(case.kwargs), call(eager_kwargs), case.grad_inputs, eager_leaves)
    assert counter.graphs == 1


def _module_inputs(seed: int, shapes_as: str):
    g = torch.Generator().manual_seed(seed)
    shapes = [(6, 5), (3, 4), (2, 1)]
    S = sum(h * w for h, w in shapes)
    query = torch.randn(2, 7, 16, generator=g)
    reference_points = torch.rand(2, 7, len(shapes), 2, generator=g)
    flatten = torch.randn(2, S, 16, generator=g)
    spatial = shapes if shapes_as == "list" else torch.tensor(shapes)
    starts = None if shapes_as == "list" else level_start_index_from_shapes(spatial, flatten.device)
    return query, reference_points, flatten, spatial, starts


FRESH_PROCESS = """
import torch, attnops
graphs = []
def backend(gm, example_inputs):
    graphs.append(gm)
    return gm.forward
f = torch.compile(attnops.shifted_window_attention, fullgraph=True, backend=backend)
calls = []
for seed in (0, 1):  # compiled calls only: the first eager call loads the plugins, a recompile
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(1, 2, 5, 6, 4, generator=g) for _ in range(3))
    calls.append((f(q, k, v, 3, 1, None, impl="sdpa"), q, k, v))
print(len(graphs))
for out, q, k, v in calls:
    torch.testing.assert_close(out, attnops.shifted_window_attention(q, k, v, 3, 1, None, impl="reference"))
"""


def test_compiles_in_a_fresh_process_before_any_eager_call():
    """The first call of a process compiled (no eager call before it to fill a cache): one graph,
    reused. A lazily filled cache of the Inputs field names once made this fail, and only when
    no earlier test in the process had filled it."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", FRESH_PROCESS], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split() == ["1"]


@pytest.mark.parametrize("shapes_as", ["list", "tensor"])
@pytest.mark.parametrize("impl", [p.values[0] for p in implementations("deformable")])
def test_msdeformattn_compiles_fullgraph(impl, shapes_as):
    """``attnops.MSDeformAttn`` as Deformable DETR calls it: (L, 2) shapes tensor and level start
    index, or HF's list of (H, W) pairs. With a tensor the validation reads no values while
    tracing (a data-dependent guard would fail fullgraph), and the op's kernel checks them."""
    torch.manual_seed(0)
    module = attnops.MSDeformAttn(d_model=16, n_levels=3, n_heads=2, n_points=2, impl=impl)
    query, ref, flatten, spatial, starts = _module_inputs(0, shapes_as)
    value = flatten.view(2, -1, 2, 8)
    require("deformable", impl, dict(value=value, sampling_locations=torch.rand(2, 7, 2, 3, 2, 2)))
    compiled, counter = compile_once(module)
    for seed in (0, 1):
        query, ref, flatten, spatial, starts = _module_inputs(seed, shapes_as)
        eager_out = module(query, ref, flatten, spatial, starts)
        out = compiled(query, ref, flatten, spatial, starts)
        params = list(module.parameters())
        torch.testing.assert_close(out, eager_out)
        grads = torch.autograd.grad(out.square().sum(), params)
        for got, want in zip(grads, torch.autograd.grad(eager_out.square().sum(), params)):
            torch.testing.assert_close(got, want)
    assert counter.graphs == 1


def test_compiled_op_still_checks_tensor_shapes():
    """Under compile the validation cannot read a shapes tensor; the op's CPU kernel does."""
    module = attnops.MSDeformAttn(d_model=16, n_levels=3, n_heads=2, n_points=2, impl="torch")
    query, ref, flatten, _, _ = _module_inputs(0, "tensor")
    compiled, _ = compile_once(module)
    wrong = torch.tensor([(6, 5), (3, 4), (2, 2)])  # sum(H*W) = 46, value has 44 tokens
    with pytest.raises(Exception, match=r"sum\(H\*W\) == S = 44"):
        compiled(query, ref, flatten, wrong, None)


@pytest.mark.parametrize("preset", posehead.list_presets())
def test_posehead_preset_compiles_fullgraph(preset):
    """Each preset at the tiny training size (dropout off, so eager and compiled agree),
    forward and backward, one graph; the CPU default implementations. Backend ``eager``
    (Dynamo's trace, which is what fullgraph checks; aot_eager's backward trace of the
    operators is tested above) keeps the four presets within a minute on two cores."""
    torch.manual_seed(0)
    model = posehead.build_model(preset, **{**TINY_MODEL, "dropout": 0.0})
    images = torch.rand(2, 3, 48, 64, generator=torch.Generator().manual_seed(1))
    K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]).expand(2, 3, 3)
    compiled, counter = compile_once(model, backend="eager")
    out, eager = compiled(images, K), model(images, K)
    keys = ("pred_logits", "pred_boxes", "pred_keypoints", "pred_rotation", "pred_translation")
    for key in keys:
        torch.testing.assert_close(out[key], eager[key], atol=1e-4, rtol=1e-4, msg=lambda m, key=key: f"{key}: {m}")
    params = [p for p in model.parameters() if p.requires_grad]

    def loss(o):
        return sum(o[k].float().square().mean() for k in keys)

    grads = torch.autograd.grad(loss(out), params, allow_unused=True)
    for got, want in zip(grads, torch.autograd.grad(loss(eager), params, allow_unused=True)):
        if want is not None:
            torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-3)
    assert counter.graphs == 1


def test_shifted_window_sdpa_compiles_with_inductor_at_a_padded_shifted_shape():
    """Inductor itself (not aot_eager): model_a's stage-0 map, 24x32 tokens padded to 28x35 by
    window 7, shift 3. The window index maps once computed ``(arange - s) % Hp`` and Inductor
    (torch 2.11-2.13) failed on the scatter after it ("VR[-int_oo, -1]"), breaking
    ``torch.compile`` of Model-A with this implementation."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, 2, 24, 32, 4, generator=g) for _ in range(3))
    table = 0.02 * torch.randn(2, 13 * 13, generator=g)
    torch._dynamo.reset()
    compiled = torch.compile(attnops.shifted_window_attention, fullgraph=True, backend="inductor")
    out = compiled(q, k, v, 7, 3, table, impl="sdpa")
    torch.testing.assert_close(out, attnops.shifted_window_attention(q, k, v, 7, 3, table, impl="reference"))
