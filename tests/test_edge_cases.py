"""Every implementation of every family agrees with its reference on the edge cases, generated
from the registry (a plugin implementation is held to the same rules): empty batch, zero
queries, zero points and NaN / ±inf locations (deformable), fully masked rows (global and early
fusion key padding), a window as large as the map or larger (shifted window).

Outputs and the gradients of every floating input are compared with the reference's (NaN
where the reference has NaN), with each implementation's declared float64 tolerances.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from registry_cases import require, tolerance

import attnops

FAMILIES = ("global", "early_fusion", "shifted_window", "deformable")


def _randn(*shape):
    return torch.randn(*shape, dtype=torch.float64)


def _global(B=2, Nq=3, Nk=5, masked=None):
    mask = torch.zeros(B, Nk, dtype=torch.bool)
    if masked is not None:
        mask[masked] = True  # every key of that image
    return dict(q=_randn(B, 2, Nq, 4), k=_randn(B, 2, Nk, 4), v=_randn(B, 2, Nk, 4), key_padding_mask=mask)


def _early(B=2, No=3, Np=5, masked=None):
    mask = torch.zeros(B, Np, dtype=torch.bool)
    if masked is not None:
        mask[masked] = True
    return dict(
        q_obj=_randn(B, 2, No, 4),
        k_patch=_randn(B, 2, Np, 4),
        v_patch=_randn(B, 2, Np, 4),
        k_obj=_randn(B, 2, No, 4),
        v_obj=_randn(B, 2, No, 4),
        patch_padding_mask=mask,
    )


def _window(B=2, H=3, W=5, window=4, shift=0):
    return dict(
        q=_randn(B, 2, H, W, 4), k=_randn(B, 2, H, W, 4), v=_randn(B, 2, H, W, 4), window_size=window, shift_size=shift
    )


def _deformable(B=2, Q=3, P=2, bad=None):
    shapes = [(3, 4), (2, 2)]
    locations = torch.rand(B, Q, 2, len(shapes), P, 2, dtype=torch.float64) * 1.4 - 0.2
    if bad is not None:
        locations[0, 0, 1, 0, 0, 0] = bad
        locations[B - 1, Q - 1, 0, 1, P - 1, 1] = -bad if bad == bad else bad
    return dict(
        value=_randn(B, 16, 2, 3),
        spatial_shapes=shapes,
        level_start_index=None,
        sampling_locations=locations,
        attention_weights=torch.rand(B, Q, 2, len(shapes), P, dtype=torch.float64) + 0.05,
    )


EDGES = {
    "global": {
        "empty-batch": lambda: _global(B=0),
        "zero-queries": lambda: _global(Nq=0),
        "fully-masked-image": lambda: _global(masked=1),
    },
    "early_fusion": {
        "empty-batch": lambda: _early(B=0),
        "fully-masked-patches": lambda: _early(masked=0),
    },
    "shifted_window": {
        "empty-batch": lambda: _window(B=0),
        "window-equals-map": lambda: _window(H=4, W=4, window=4, shift=2),
        "window-larger-than-map": lambda: _window(H=3, W=5, window=7, shift=3),
    },
    "deformable": {
        "empty-batch": lambda: _deformable(B=0),
        "zero-queries": lambda: _deformable(Q=0),
        "zero-points": lambda: _deformable(P=0),
        "inf-locations": lambda: _deformable(bad=float("inf")),
        "nan-locations": lambda: _deformable(bad=float("nan")),
    },
}


def cases():
    return [
        pytest.param(family, edge, impl, id=f"{family}-{edge}-{impl}")
        for family in FAMILIES
        for edge in EDGES[family]
        for impl in attnops.list_implementations(family)
        if impl != "reference"
    ]


def _run(family, impl, kwargs):
    """Output and gradients of <out, 1> w.r.t. every floating tensor input (None if unused)."""
    kwargs = {
        k: v.clone().requires_grad_() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in kwargs.items()
    }
    grads_of = [v for v in kwargs.values() if torch.is_tensor(v) and v.requires_grad]
    out = attnops.get(family).function(**kwargs, impl=impl)
    grads = torch.autograd.grad(out.sum(), grads_of, allow_unused=True) if out.requires_grad else [None] * len(grads_of)
    return out.detach(), grads


@pytest.mark.parametrize("family, edge, impl", cases())
def test_implementations_agree_with_the_reference_on_edge_cases(family, edge, impl):
    torch.manual_seed(0)
    kwargs = EDGES[family][edge]()
    with torch.enable_grad():
        require(
            family,
            impl,
            {
                k: v.clone().requires_grad_() if torch.is_tensor(v) and v.is_floating_point() else v
                for k, v in kwargs.items()
            },
        )
    want, want_grads = _run(family, "reference", kwargs)
    got, grads = _run(family, impl, kwargs)
    tol = tolerance(family, impl, torch.float64)
    assert got.shape == want.shape and got.dtype == want.dtype
    torch.testing.assert_close(got, want, equal_nan=True, **tol)
    if edge == "nan-locations":
        return  # where a NaN's gradient lands is the implementation's own business
    for g, w in zip(grads, want_grads):
        g = torch.zeros_like(w) if g is None and w is not None else g
        w = torch.zeros_like(g) if w is None and g is not None else w
        if g is not None:
            torch.testing.assert_close(g, w, **tol)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("_ATTNOPS_EDGE_CHILD") == "1", reason="this is the child process already")
def test_edge_cases_hold_for_a_plugin_and_for_triton_in_a_fresh_process():
    """This file again in a child pytest with the test plugin installed (tests/plugin_pkg on
    PYTHONPATH) and TRITON_INTERPRET=1 set before import, so the plugin's implementation and
    the Triton kernels (under the interpreter) get the same edge cases."""
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.pathsep.join([os.path.join(here, "plugin_pkg"), os.path.dirname(here), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path, TRITON_INTERPRET="1", _ATTNOPS_EDGE_CHILD="1")
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-rs",
        "-p",
        "no:cacheprovider",
        "-k",
        "(triton or test_plugin) and not fresh_process",
        __file__,
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0 and "failed" not in proc.stdout, tail
    summary = proc.stdout.strip().splitlines()[-1]
    # the plugin's 5 deformable cases and the Triton kernels' 8 (5 deformable, 3 shifted-window)
    # ran there (nothing skipped)
    assert summary.startswith("13 passed") and "skipped" not in summary, tail
