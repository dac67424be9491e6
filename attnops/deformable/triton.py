"""Deformable attention through Triton kernels (implementation ``"triton"``).

The kernels (:mod:`attnops.deformable.triton_kernels`) are the CUDA kernels of the
``attnops::ms_deform_attn`` and ``attnops::ms_deform_attn_backward`` ops
(:mod:`attnops.deformable.op`, which ``torch.compile``, ``FlopCounterMode`` and ``opcheck``
see). On CPU tensors the ops run the kernels under the Triton interpreter when this
implementation passes ``cpu_kernel="triton"`` (needs ``TRITON_INTERPRET=1`` before triton is
first imported; slow, for tests), or the ``"torch"`` implementation's kernels with
``cpu_kernel="torch"``.

The registry function :func:`ms_deform_attn_triton` accepts the full functional signature
and turns a Python list of shapes into a cached device tensor (created once per shapes and
device, without a sync).

Two routes to the same kernels:

* **eager** (no ``torch.compile``, no dispatch mode such as ``FlopCounterMode`` or fake tensors
  active): :class:`_EagerTritonMSDeformAttn`, an ``autograd.Function`` that calls the launchers
  directly, or the forward launcher alone where nothing requires grad (or grad mode is off). A
  small decoder call is host-bound, and the custom op's dispatch, its generated autograd node
  and the backward op's own dispatch are most of that host time;
* **everything else**: the ``attnops::ms_deform_attn`` op, which ``torch.compile`` (one node,
  ``fullgraph=True``), ``FlopCounterMode`` (its formula), fake tensors and ``opcheck`` need.

Both launch the same kernels with the same arguments, so they agree bit for bit (tested).
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from ..registry import implementation
from ..triton_support import INTERPRET, eager_route, interpreted, interpreter_dtype_reasons, triton_unavailable_reason
from .inputs import SpatialShapes, shapes_on_device
from .op import _check_cpu_kernel, _kernels

__all__ = ["kernels_interpreted", "ms_deform_attn_triton", "triton_unavailable_reason"]

#: (atol, rtol) against the float64 reference per value dtype (computed in fp32/fp64 and
#: rounded once; same budget as the "torch" implementation).
TOLERANCES = {
    torch.float64: (1e-10, 1e-8),
    torch.float32: (2e-5, 1e-4),
    torch.float16: (2e-3, 2e-2),
    torch.bfloat16: (1e-2, 2e-2),
}


@functools.cache  # fixed once the kernel modules are imported, which the first call does
def kernels_interpreted() -> bool:
    """Whether the Triton kernels run under the interpreter (:mod:`attnops.triton_support`:
    ``TRITON_INTERPRET=1`` before ``triton.language`` and :mod:`.triton_common`,
    ``triton_forward`` and ``triton_backward`` were first imported)."""
    if triton_unavailable_reason() is not None:
        return False
    from .triton_forward import _ms_deform_attn_fwd_kernel

    return interpreted(_ms_deform_attn_fwd_kernel)


# ----------------------------------------------------------------------------- eager route
class _EagerTritonMSDeformAttn(torch.autograd.Function):
    """The launchers without the op around them (see the module docstring): forward saves its
    inputs, backward runs the backward kernels once (deterministic under
    ``torch.use_deterministic_algorithms``, as the op's backward); no double backward."""

    @staticmethod
    def forward(ctx, value, spatial_shapes, sampling_locations, attention_weights):
        ctx.save_for_backward(value, spatial_shapes, sampling_locations, attention_weights)
        return _kernels().ms_deform_attn_forward_triton(value, spatial_shapes, sampling_locations, attention_weights)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        value, spatial_shapes, sampling_locations, attention_weights = ctx.saved_tensors
        grad_value, grad_loc, grad_attn = _kernels().ms_deform_attn_backward_triton(
            grad_output,
            value,
            spatial_shapes,
            sampling_locations,
            attention_weights,
            deterministic=torch.are_deterministic_algorithms_enabled(),
        )
        return grad_value, None, grad_loc, grad_attn


# ----------------------------------------------------------------------------- registry
def _interpreter_dtypes(inputs) -> list[str]:
    """CPU tensors run under the Triton interpreter, which computes float32/float64 only."""
    value = inputs.get("value")
    if not isinstance(value, Tensor) or value.device.type != "cpu":
        return []
    return interpreter_dtype_reasons(inputs.items())


@implementation(
    "deformable",
    "triton",
    devices=("cuda", "cpu") if INTERPRET else ("cuda",),
    priority={"cuda": 20},
    available=triton_unavailable_reason,
    check=_interpreter_dtypes,
    tolerances=TOLERANCES,
    description=(
        "Triton kernels via torch.library (compile/opcheck/FlopCounter); fp32 accumulation; "
        "deterministic backward under use_deterministic_algorithms"
    ),
)
def ms_deform_attn_triton(
    value: Tensor,
    spatial_shapes: SpatialShapes,
    level_start_index: Tensor | None,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    cpu_kernel: str = "triton",
) -> Tensor:
    """Deformable attention through the ``attnops::ms_deform_attn`` op (Triton kernels).

    Same contract as the reference, on inputs validated by the caller (``ms_deform_attn``);
    ``level_start_index`` is not read (the offsets follow from ``spatial_shapes``).
    ``cpu_kernel``: what runs CPU tensors, the Triton kernels under the interpreter
    (``"triton"``, what ``impl="triton"`` means) or the op's plain PyTorch kernels
    (``"torch"``); CUDA tensors always run the Triton kernels.
    """
    shapes = shapes_on_device(spatial_shapes, value.device)
    if eager_route(value, cpu_kernel):
        if value.device.type == "cpu":
            _check_cpu_kernel(cpu_kernel)  # the interpreter must be on
        if torch.is_grad_enabled() and (
            value.requires_grad or sampling_locations.requires_grad or attention_weights.requires_grad
        ):
            return _EagerTritonMSDeformAttn.apply(value, shapes, sampling_locations, attention_weights)
        # nothing to differentiate: the launcher alone (the Function would only add host time)
        return _kernels().ms_deform_attn_forward_triton(value, shapes, sampling_locations, attention_weights)
    return torch.ops.attnops.ms_deform_attn(value, shapes, sampling_locations, attention_weights, cpu_kernel, True)
