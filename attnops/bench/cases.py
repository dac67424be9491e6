"""Random inputs of one benchmark case: a family's function arguments at a named shape."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import torch

from ..registry import Registry, registry
from .shapes import SHAPES, ShapeSpec

__all__ = ["Case", "make_case"]


@dataclasses.dataclass
class Case:
    """Inputs of one (family, shape, batch, device, dtype).

    ``kwargs`` are the family function's arguments (without ``impl``); ``grad_inputs`` the
    tensors a backward pass differentiates with respect to.
    """

    family: str
    kwargs: dict[str, Any]
    grad_inputs: list[torch.Tensor]
    function: Callable[..., torch.Tensor]

    def call(self, impl: str) -> torch.Tensor:
        return self.function(**self.kwargs, impl=impl)


def _deformable_inputs(
    p: Mapping[str, Any], B: int, device: str, dtype: torch.dtype, gen: torch.Generator, requires_grad: bool
) -> tuple[dict[str, Any], list[torch.Tensor]]:
    """Deformable DETR-like inputs: queries sample a few pixels around their reference point.

    Encoder shapes (``Q=None``): one query per token, reference = the token's centre.
    Decoder shapes: reference points uniform in the image. Offsets ~ N(0, 2 pixels) of each
    level; weights softmax over (L, P).
    """
    levels = [tuple(hw) for hw in p["levels"]]
    S = sum(h * w for h, w in levels)
    M, D, L, P = p["heads"], p["d"], len(levels), p["points"]
    shapes = torch.tensor(levels, dtype=torch.long, device=device)
    starts = torch.cat([shapes.new_zeros(1), (shapes[:, 0] * shapes[:, 1]).cumsum(0)[:-1]])
    if p["Q"] is None:
        refs = []
        for h, w in levels:
            y, x = torch.meshgrid(
                (torch.arange(h, device=device) + 0.5) / h, (torch.arange(w, device=device) + 0.5) / w, indexing="ij"
            )
            refs.append(torch.stack([x.flatten(), y.flatten()], -1))
        ref = torch.cat(refs)[None].expand(B, S, 2)  # (B, Q=S, 2)
    else:
        ref = torch.rand(B, p["Q"], 2, generator=gen, device=device)
    Q = ref.shape[1]
    wh = shapes.flip(-1).to(torch.float32)  # (L, 2) as (W, H)
    offsets = torch.randn(B, Q, M, L, P, 2, generator=gen, device=device) * 2.0 / wh[None, None, None, :, None, :]
    locations = (ref[:, :, None, None, None, :] + offsets).to(dtype)
    weights = torch.randn(B, Q, M, L * P, generator=gen, device=device).softmax(-1).view(B, Q, M, L, P).to(dtype)
    value = torch.randn(B, S, M, D, generator=gen, device=device).to(dtype)
    grads = [value, locations, weights]
    for t in grads:
        t.requires_grad_(requires_grad)
    kwargs = dict(
        value=value,
        spatial_shapes=shapes,
        level_start_index=starts,
        sampling_locations=locations,
        attention_weights=weights,
    )
    return kwargs, grads


def make_case(
    family: str,
    spec: ShapeSpec,
    batch: int,
    device: str,
    dtype: torch.dtype,
    *,
    requires_grad: bool = False,
    seed: int = 0,
    reg: Registry = registry,
) -> Case:
    """Random inputs for ``family`` at ``spec`` (batch ``batch``) on ``device`` in ``dtype``."""
    gen = torch.Generator(device=device).manual_seed(seed)
    p = spec.params

    def rand(*shape: int, scale: float = 1.0) -> torch.Tensor:
        t = (torch.randn(*shape, generator=gen, device=device) * scale).to(dtype)
        return t.requires_grad_(requires_grad)

    B = batch
    if family == "global":
        q = rand(B, p["heads"], p["Nq"], p["d"])
        k, v = (rand(B, p["heads"], p["Nk"], p["d"]) for _ in range(2))
        kwargs: dict[str, Any] = dict(q=q, k=k, v=v, key_padding_mask=None)
        grads = [q, k, v]
    elif family == "shifted_window":
        q, k, v = (rand(B, p["heads"], p["H"], p["W"], p["d"]) for _ in range(3))
        table = rand(p["heads"], (2 * p["window"] - 1) ** 2, scale=0.02)
        kwargs = dict(q=q, k=k, v=v, window_size=p["window"], shift_size=p["shift"], rel_pos_bias=table)
        grads = [q, k, v, table]
    elif family == "early_fusion":
        q_obj, k_obj, v_obj = (rand(B, p["heads"], p["No"], p["d"]) for _ in range(3))
        k_patch, v_patch = (rand(B, p["heads"], p["Np"], p["d"]) for _ in range(2))
        kwargs = dict(q_obj=q_obj, k_patch=k_patch, v_patch=v_patch, k_obj=k_obj, v_obj=v_obj, patch_padding_mask=None)
        grads = [q_obj, k_patch, v_patch, k_obj, v_obj]
    elif family == "deformable":
        kwargs, grads = _deformable_inputs(p, B, device, dtype, gen, requires_grad)
    else:
        raise ValueError(f"no benchmark inputs for operator family {family!r}; known: {', '.join(SHAPES)}")
    function = reg.get(family).function
    if function is None:
        raise ValueError(f"operator {family!r} has no functional entry point to benchmark")
    return Case(family, kwargs, grads, function)
