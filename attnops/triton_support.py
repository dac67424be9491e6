"""What every family's Triton implementation asks of the machine: whether triton is installed,
whether its kernels run under the interpreter (CPU tensors), and the checks that follow.

``@triton.jit`` picks compiled or interpreted when a module is imported, so the interpreter
needs ``TRITON_INTERPRET=1`` set before ``triton.language`` (whose ``tl.sum`` and ``tl.zeros`` are
jit functions too) and before a family's kernel modules are first imported. Nothing here
imports triton until a family asks whether its kernels are interpreted.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable, Iterable

import torch
from torch.utils._python_dispatch import _get_current_dispatch_mode

__all__ = [
    "CPU_KERNELS",
    "INTERPRET",
    "check_cpu_kernel",
    "eager_route",
    "interpreted",
    "interpreter_dtype_reasons",
    "triton_unavailable_reason",
]

#: Read once, at import: whether Triton kernels may run on CPU tensors (the interpreter).
INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"

#: What a family's op may run CPU tensors with: its plain PyTorch kernels or the interpreter.
CPU_KERNELS = ("torch", "triton")

_TRITON_MISSING = importlib.util.find_spec("triton") is None  # checked without importing it


def triton_unavailable_reason() -> str | None:
    """Why Triton kernels can't run on this machine, or None. (A constant: cheap, and traceable
    by ``torch.compile``, since dispatch asks on every call.)"""
    return "triton is not installed" if _TRITON_MISSING else None


def interpreted(kernel: object) -> bool:
    """Whether ``kernel`` (a family's ``@triton.jit`` function, its module imported) and
    ``triton.language`` run under the interpreter. Call only where triton is installed."""
    import triton.language as tl

    return all(type(fn).__name__ == "InterpretedFunction" for fn in (kernel, tl.sum, tl.zeros))


def check_cpu_kernel(cpu_kernel: str, kernels_interpreted: Callable[[], bool]) -> None:
    """``ValueError`` unless ``cpu_kernel`` is one of :data:`CPU_KERNELS` and, for ``"triton"``,
    the family's kernels run under the interpreter (``kernels_interpreted()``)."""
    if cpu_kernel not in CPU_KERNELS:
        raise ValueError(f"cpu_kernel must be 'torch' or 'triton', got {cpu_kernel!r}")
    if cpu_kernel == "triton" and not kernels_interpreted():
        raise ValueError(
            "cpu_kernel='triton' needs the Triton interpreter: TRITON_INTERPRET=1 in the "
            "environment before the kernels are first used"
        )


def eager_route(t: torch.Tensor, cpu_kernel: str) -> bool:
    """Whether a call may launch a family's Triton kernels through its ``autograd.Function``
    instead of its ``torch.library`` op: Triton kernels run it (CUDA, or CPU tensors with
    ``cpu_kernel="triton"``) and nothing that must see the op (``torch.compile``, tracing, a
    dispatch mode such as ``FlopCounterMode`` or fake tensors) is active. At small shapes the
    op's dispatch and generated autograd node are most of a call's host time."""
    if t.device.type == "cpu" and cpu_kernel != "triton":
        return False
    return not (torch.compiler.is_compiling() or torch.jit.is_tracing() or _get_current_dispatch_mode() is not None)


def interpreter_dtype_reasons(tensors: Iterable[tuple[str, object]]) -> list[str]:
    """One reason per float16/bfloat16 tensor among ``(name, value)`` pairs: the Triton
    interpreter (CPU tensors) computes float32/float64 only. The caller decides the tensors
    are on the CPU."""
    return [
        f"the Triton interpreter (CPU tensors) computes float32/float64 only, got {name} "
        + str(t.dtype).replace("torch.", "")
        for name, t in tensors
        if isinstance(t, torch.Tensor) and t.dtype in (torch.float16, torch.bfloat16)
    ]
