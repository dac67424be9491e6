"""The deformable tests' inputs: random problems (hypothesis), their tensors, the outputs and
gradients of an implementation, and the registry's tolerances and capability checks."""

from __future__ import annotations

import torch
from hypothesis import strategies as st
from registry_cases import require, tolerance

from attnops.deformable import ms_deform_attn
from attnops.deformable.inputs import level_start_index_from_shapes

__all__ = ["forward_and_grads", "make_inputs", "problems", "supported", "tolerances"]


def tolerances(impl: str, dtype: torch.dtype) -> dict:
    return tolerance("deformable", impl, dtype)


def supported(impl, value, shapes, starts, locations, weights, grad=True):
    """Skip unless ``impl`` runs these inputs (with its own reasons)."""
    inputs = dict(
        value=value,
        spatial_shapes=shapes,
        level_start_index=starts,
        sampling_locations=locations,
        attention_weights=weights,
    )
    with torch.set_grad_enabled(grad):
        if grad:
            inputs = {
                k: v.detach().requires_grad_() if isinstance(v, torch.Tensor) and v.is_floating_point() else v
                for k, v in inputs.items()
            }
        require("deformable", impl, inputs)


@st.composite
def problems(draw, max_side: int = 7):
    """Sizes of a small random problem: odd sides, 1 head, several levels, D not 2**k."""
    levels = draw(st.integers(1, 3))
    shapes = [(draw(st.integers(1, max_side)), draw(st.integers(1, max_side))) for _ in range(levels)]
    return {
        "shapes": shapes,
        "B": draw(st.integers(1, 2)),
        "Q": draw(st.integers(1, 6)),
        "M": draw(st.integers(1, 3)),
        "D": draw(st.integers(1, 6)),
        "P": draw(st.integers(1, 3)),
        "seed": draw(st.integers(0, 2**31 - 1)),
    }


def make_inputs(shapes, B, Q, M, D, P, seed, dtype=torch.float64, device="cpu", grid_aligned=False):
    """Random value, locations in [-0.2, 1.2] (some outside the image) and positive weights.

    ``grid_aligned`` keeps every location's fractional pixel position in [0.1, 0.9], away
    from the pixel boundaries where bilinear sampling is not differentiable (gradcheck).
    """
    g = torch.Generator().manual_seed(seed)
    L, S = len(shapes), sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g, dtype=dtype)
    if grid_aligned:
        size = torch.tensor([[w, h] for h, w in shapes], dtype=dtype).view(L, 1, 2)
        low, high = -0.2 * size - 0.5, 1.2 * size - 0.5  # pixel coordinates of [-0.2, 1.2]
        cell = torch.floor(low + torch.rand(B, Q, M, L, P, 2, generator=g, dtype=dtype) * (high - low))
        pixel = cell + 0.1 + 0.8 * torch.rand(B, Q, M, L, P, 2, generator=g, dtype=dtype)
        locations = (pixel + 0.5) / size
    else:
        locations = torch.rand(B, Q, M, L, P, 2, generator=g, dtype=dtype) * 1.4 - 0.2
    weights = torch.rand(B, Q, M, L, P, generator=g, dtype=dtype) + 0.05  # never zero
    starts = level_start_index_from_shapes(shapes, torch.device("cpu"))
    to = dict(device=device)
    return (
        value.to(**to),
        torch.tensor(shapes, **to),
        starts.to(**to),
        locations.to(**to),
        weights.to(**to),
    )


def forward_and_grads(impl, value, shapes, starts, locations, weights, seed=0):
    """Output and d(<out, G>)/d(value, locations, weights) for a fixed random G."""
    inputs = [t.detach().clone().requires_grad_() for t in (value, locations, weights)]
    out = ms_deform_attn(inputs[0], shapes, starts, inputs[1], inputs[2], impl=impl)
    # drawn in float64 whatever out's dtype, so every dtype sees the same G
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    grads = torch.autograd.grad(out, inputs, g.to(out.device, out.dtype))
    return out.detach(), grads
