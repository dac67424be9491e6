"""Triton kernels of shifted-window attention: the launchers and their blocking, in one place
for callers (``attnops.shifted_window.triton``, ``benchmarks/gpu_shifted_window.py``).

* :mod:`.triton_common`: semantics (shift, padding and regions by index), blocking and
  precision; the shared jit helpers, :class:`KernelConfig`, :func:`forward_config`,
  :func:`backward_config` and :func:`token_major_empty`;
* :mod:`.triton_forward`: the forward kernel and :func:`shifted_window_attention_forward_triton`;
* :mod:`.triton_backward`: the backward kernel (dq, dk, dv and the deterministic bias gradient)
  and :func:`shifted_window_attention_backward_triton`.
"""

from __future__ import annotations

from .triton_backward import bias_grad_from_pairs, shifted_window_attention_backward_triton
from .triton_common import KernelConfig, backward_config, forward_config, token_major_empty
from .triton_forward import shifted_window_attention_forward_triton

__all__ = [
    "KernelConfig",
    "backward_config",
    "bias_grad_from_pairs",
    "forward_config",
    "shifted_window_attention_backward_triton",
    "shifted_window_attention_forward_triton",
    "token_major_empty",
]
