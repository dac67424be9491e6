"""FLOPs of a benchmark call: counted by ``FlopCounterMode`` (dense families) or, for
deformable attention, the op-level formula of :mod:`attnops.flops`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from .shapes import ShapeSpec

__all__ = ["count_flops", "deformable_flops", "flop_counter"]


def flop_counter(**kwargs: Any) -> torch.utils.flop_counter.FlopCounterMode:
    """A ``FlopCounterMode`` (``display=False``); SDPA's CPU kernels are counted through the
    formulas :mod:`attnops.flops` registers when ``attnops`` is imported."""
    from torch.utils.flop_counter import FlopCounterMode

    kwargs.setdefault("display", False)
    return FlopCounterMode(**kwargs)


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one ``fn()`` call (2 × multiply-adds of matmuls, convolutions, attention and
    custom ops with a registered formula), counted by :func:`flop_counter`."""
    with flop_counter() as counter:
        fn()
    return int(counter.get_total_flops())


def deformable_flops(spec: ShapeSpec, batch: int, backward: bool = False) -> int | None:
    """FLOPs of one deformable call (forward, or forward + backward) from :mod:`attnops.flops`;
    None if that module is missing."""
    try:
        from ..flops import ms_deform_attn_flops
    except ImportError:
        return None
    p = spec.params
    levels = [tuple(hw) for hw in p["levels"]]
    Q = p["Q"] if p["Q"] is not None else sum(h * w for h, w in levels)
    sizes = dict(B=batch, Q=Q, M=p["heads"], L=len(levels), P=p["points"], D=p["d"])
    flops = ms_deform_attn_flops(**sizes)
    if backward:
        flops += ms_deform_attn_flops(**sizes, backward=True)
    return flops
