"""The ``torch.library`` operators of multi-scale deformable attention, shared by the
``"torch"`` and ``"triton"`` implementations.

Two operators (and a second pair for the ``"torch"`` kernels on accelerators, at the end), so
``torch.compile`` (``fullgraph=True``), ``FlopCounterMode`` and ``torch.library.opcheck`` all
see one op per call::

    attnops::ms_deform_attn(Tensor value, Tensor spatial_shapes, Tensor sampling_locations,
                            Tensor attention_weights, str cpu_kernel="torch",
                            bool validated=False) -> Tensor
    attnops::ms_deform_attn_backward(Tensor grad_output, Tensor value, Tensor spatial_shapes,
                            Tensor sampling_locations, Tensor attention_weights,
                            bool deterministic, str cpu_kernel="torch") -> (Tensor, Tensor, Tensor)

Shapes as in :mod:`attnops.deformable.inputs`; ``spatial_shapes`` is an ``(L, 2)`` integer
tensor *on value's device*, read only by the kernels, so a call never syncs.
``level_start_index`` is not an argument: like every implementation in this package, the
kernels derive the level offsets from ``spatial_shapes``.

Why ``custom_op`` and not ``triton_op``: ``triton_op`` makes Inductor trace the Python body
for *every* device, so a CPU graph would be decomposed into Triton launches; an opaque
custom op keeps one kernel per device, and Inductor gains nothing from seeing these kernels
(nothing fuses into a gather-scatter).

Kernels:

* ``cuda``: the Triton kernels of :mod:`attnops.deformable.triton_kernels`.
* ``cpu``, chosen by the op's ``cpu_kernel`` argument (no global switch):

  - ``"torch"`` (what the ``"torch"`` implementation passes, and the default of a direct
    call): the ``"torch"`` implementation's kernels, :func:`~.torch.ms_deform_attn_torch_forward`
    (``embedding_bag``) and :func:`~.torch.ms_deform_attn_torch_backward` (which recomputes the
    corners from the saved inputs; deterministic);
  - ``"triton"`` (what ``impl="triton"`` passes): the Triton kernels under the interpreter,
    which needs ``TRITON_INTERPRET=1`` before triton is first imported (slow; for tests).
* ``Meta``/fake: output shapes only.

Autocast: no autocast rule is registered, so the op sees the dtypes it is given and returns
``value``'s dtype (computed in float32, float64 if any input is float64).

Validation: a direct call checks its inputs (``ValueError`` naming the argument); the
implementations have already checked them once (:class:`~.inputs.MSDeformInputs`) and pass
``validated=True``, so the kernels run on trusted inputs.

Autograd: the backward op is called with ``deterministic`` =
``torch.are_deterministic_algorithms_enabled()``: on CUDA ``True`` sums grad_value in 64-bit
fixed point (bitwise reproducible), ``False`` uses float atomics; the CPU ``"torch"`` kernel is
deterministic either way. Double backward is not supported.

FLOPs: :func:`attnops.flops.ms_deform_attn_flops` (forward ``10*B*Q*M*L*P*D``, backward
twice that), registered for both ops.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from ..checks import check_ndim
from ..flops import ms_deform_attn_flops
from ..triton_support import CPU_KERNELS, check_cpu_kernel
from .inputs import check_ms_deform_inputs
from .torch import ms_deform_attn_torch_backward, ms_deform_attn_torch_forward

__all__ = ["CPU_KERNELS"]


@functools.cache  # an import statement per call is ~1 µs
def _kernels():
    """The launchers' module (:mod:`.triton_kernels`), imported on the first kernel launch: it
    imports the triton package."""
    from . import triton_kernels

    return triton_kernels


def _kernels_interpreted() -> bool:
    from .triton import kernels_interpreted  # triton.py imports this module

    return kernels_interpreted()


_CPU_KERNELS_CHECKED: set[str] = set()  # cpu_kernel values that passed: the answer can't change


def _check_cpu_kernel(cpu_kernel: str) -> None:
    if cpu_kernel not in _CPU_KERNELS_CHECKED:
        check_cpu_kernel(cpu_kernel, _kernels_interpreted)
        _CPU_KERNELS_CHECKED.add(cpu_kernel)


def _pairs(spatial_shapes: Tensor, value: Tensor) -> tuple[tuple[int, int], ...]:
    """A CPU ``(L, 2)`` tensor as (H, W) int pairs (inside a CPU kernel: no sync), checked
    against ``value``'s S tokens (under ``torch.compile`` the validation could not read them)."""
    pairs = tuple((int(h), int(w)) for h, w in spatial_shapes.tolist())
    if any(h <= 0 or w <= 0 for h, w in pairs) or sum(h * w for h, w in pairs) != value.shape[1]:
        raise ValueError(
            f"spatial_shapes must be positive (H, W) pairs with sum(H*W) == S = {value.shape[1]} "
            f"(value.shape[1]), got {[list(p) for p in pairs]}"
        )
    return pairs


def _check_op_inputs(value: Tensor, spatial_shapes: Tensor, loc: Tensor, attn: Tensor) -> None:
    check_ndim("spatial_shapes", spatial_shapes, 2, "(L, 2) integer tensor on value's device")
    check_ms_deform_inputs(value, spatial_shapes, None, loc, attn)


@torch.library.custom_op("attnops::ms_deform_attn", mutates_args=(), device_types="cuda")
def _ms_deform_attn_op(
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    cpu_kernel: str = "torch",
    validated: bool = False,
) -> Tensor:
    if not validated:
        _check_op_inputs(value, spatial_shapes, sampling_locations, attention_weights)
    return _kernels().ms_deform_attn_forward_triton(value, spatial_shapes, sampling_locations, attention_weights)


@_ms_deform_attn_op.register_kernel("cpu")
def _ms_deform_attn_cpu(
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    cpu_kernel: str = "torch",
    validated: bool = False,
) -> Tensor:
    _check_cpu_kernel(cpu_kernel)
    if not validated:
        _check_op_inputs(value, spatial_shapes, sampling_locations, attention_weights)
    if cpu_kernel == "triton":
        return _kernels().ms_deform_attn_forward_triton(value, spatial_shapes, sampling_locations, attention_weights)
    return ms_deform_attn_torch_forward(value, _pairs(spatial_shapes, value), sampling_locations, attention_weights)


@_ms_deform_attn_op.register_fake
def _ms_deform_attn_fake(
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    cpu_kernel: str = "torch",
    validated: bool = False,
) -> Tensor:
    check_ndim("value", value, 4, "(B, S, M, D)")
    check_ndim("sampling_locations", sampling_locations, 6, "(B, Q, M, L, P, 2)")
    B, _, M, D = value.shape
    return value.new_empty(B, sampling_locations.shape[1], M * D)


@torch.library.custom_op("attnops::ms_deform_attn_backward", mutates_args=(), device_types="cuda")
def _ms_deform_attn_backward_op(
    grad_output: Tensor,
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    deterministic: bool,
    cpu_kernel: str = "torch",
) -> tuple[Tensor, Tensor, Tensor]:
    return _kernels().ms_deform_attn_backward_triton(
        grad_output,
        value,
        spatial_shapes,
        sampling_locations,
        attention_weights,
        deterministic=deterministic,
    )


@_ms_deform_attn_backward_op.register_kernel("cpu")
def _ms_deform_attn_backward_cpu(
    grad_output: Tensor,
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    deterministic: bool,
    cpu_kernel: str = "torch",
) -> tuple[Tensor, Tensor, Tensor]:
    _check_cpu_kernel(cpu_kernel)
    if cpu_kernel == "triton":
        return _kernels().ms_deform_attn_backward_triton(
            grad_output,
            value,
            spatial_shapes,
            sampling_locations,
            attention_weights,
            deterministic=deterministic,
        )
    grads = ms_deform_attn_torch_backward(
        grad_output, value, _pairs(spatial_shapes, value), sampling_locations, attention_weights
    )
    return grads  # type: ignore[return-value]  # every gradient is computed (needs defaults to all)


@_ms_deform_attn_backward_op.register_fake
def _ms_deform_attn_backward_fake(
    grad_output,
    value,
    spatial_shapes,
    sampling_locations,
    attention_weights,
    deterministic,
    cpu_kernel="torch",
):
    return (
        torch.empty_like(value, memory_format=torch.contiguous_format),
        torch.empty_like(sampling_locations, memory_format=torch.contiguous_format),
        torch.empty_like(attention_weights, memory_format=torch.contiguous_format),
    )


def _setup_context(ctx, inputs, output) -> None:
    value, spatial_shapes, sampling_locations, attention_weights, cpu_kernel, _ = inputs
    ctx.save_for_backward(value, spatial_shapes, sampling_locations, attention_weights)
    ctx.cpu_kernel = cpu_kernel


def _backward(ctx, grad_output):
    value, spatial_shapes, sampling_locations, attention_weights = ctx.saved_tensors
    grad_value, grad_loc, grad_attn = _ms_deform_attn_backward_op(
        grad_output,
        value,
        spatial_shapes,
        sampling_locations,
        attention_weights,
        torch.are_deterministic_algorithms_enabled(),
        ctx.cpu_kernel,
    )
    return grad_value, None, grad_loc, grad_attn, None, None


_ms_deform_attn_op.register_autograd(_backward, setup_context=_setup_context)


# ----------------------------------------------------------------------------- the "torch" kernels on every device
# The ``"torch"`` implementation on an accelerator: the op above runs the Triton kernels on CUDA,
# so the same plain-PyTorch kernels get an op of their own there, with the same autograd, fake
# kernels and FLOP formulas, and torch.compile and FlopCounterMode see it like the other.


@torch.library.custom_op("attnops::ms_deform_attn_torch", mutates_args=())
def _ms_deform_attn_torch_op(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """The ``"torch"`` forward on any device, on validated inputs (``spatial_shapes`` is read
    back to the host: a sync on an accelerator, as the ``"torch"`` implementation always did)."""
    return ms_deform_attn_torch_forward(value, _pairs(spatial_shapes, value), sampling_locations, attention_weights)


@_ms_deform_attn_torch_op.register_fake
def _ms_deform_attn_torch_fake(value, spatial_shapes, sampling_locations, attention_weights):
    return _ms_deform_attn_fake(value, spatial_shapes, sampling_locations, attention_weights)


@torch.library.custom_op("attnops::ms_deform_attn_torch_backward", mutates_args=())
def _ms_deform_attn_torch_backward_op(
    grad_output: Tensor, value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    grads = ms_deform_attn_torch_backward(
        grad_output, value, _pairs(spatial_shapes, value), sampling_locations, attention_weights
    )
    return grads  # type: ignore[return-value]  # every gradient is computed (needs defaults to all)


@_ms_deform_attn_torch_backward_op.register_fake
def _ms_deform_attn_torch_backward_fake(grad_output, value, spatial_shapes, sampling_locations, attention_weights):
    return _ms_deform_attn_backward_fake(
        grad_output, value, spatial_shapes, sampling_locations, attention_weights, False
    )


def _torch_setup_context(ctx, inputs, output) -> None:
    ctx.save_for_backward(*inputs)


def _torch_backward(ctx, grad_output):
    value, spatial_shapes, sampling_locations, attention_weights = ctx.saved_tensors
    grad_value, grad_loc, grad_attn = _ms_deform_attn_torch_backward_op(
        grad_output, value, spatial_shapes, sampling_locations, attention_weights
    )
    return grad_value, None, grad_loc, grad_attn


_ms_deform_attn_torch_op.register_autograd(_torch_backward, setup_context=_torch_setup_context)


def _register_flop_formulas() -> None:
    """One forward and one backward formula, for both op pairs (same schema prefix, same work)."""
    from torch.utils.flop_counter import register_flop_formula

    @register_flop_formula([torch.ops.attnops.ms_deform_attn, torch.ops.attnops.ms_deform_attn_torch])
    def _forward_flops(value_shape, spatial_shapes_shape, loc_shape, *args, **kwargs) -> int:
        B, _, M, D = value_shape
        _, Q, _, L, P, _ = loc_shape
        return ms_deform_attn_flops(B, Q, M, L, P, D)

    @register_flop_formula([torch.ops.attnops.ms_deform_attn_backward, torch.ops.attnops.ms_deform_attn_torch_backward])
    def _backward_flops(grad_shape, value_shape, spatial_shapes_shape, loc_shape, *args, **kwargs) -> int:
        B, _, M, D = value_shape
        _, Q, _, L, P, _ = loc_shape
        return ms_deform_attn_flops(B, Q, M, L, P, D, backward=True)


_register_flop_formulas()
