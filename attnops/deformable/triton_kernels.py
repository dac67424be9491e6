"""Triton kernels for multi-scale deformable attention: the launchers and their blocking, in
one place for callers (``attnops.deformable.triton``, ``benchmarks/gpu_deformable.py``).

* :mod:`.triton_common`: tensor layout, semantics, blocking and precision; the shared jit
  helpers and :class:`KernelConfig` / :func:`forward_config` / :func:`backward_config`;
* :mod:`.triton_forward`: the forward kernel and :func:`ms_deform_attn_forward_triton`;
* :mod:`.triton_backward`: the backward kernel (float atomics or 64-bit fixed point for
  ``grad_value``) and :func:`ms_deform_attn_backward_triton`.
"""

from __future__ import annotations

from .triton_backward import ms_deform_attn_backward_triton
from .triton_common import KernelConfig, backward_config, forward_config
from .triton_forward import ms_deform_attn_forward_triton

__all__ = [
    "KernelConfig",
    "backward_config",
    "forward_config",
    "ms_deform_attn_backward_triton",
    "ms_deform_attn_forward_triton",
]
