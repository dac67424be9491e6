"""``torch.library`` operators for multi-scale deformable attention (implementation ``"triton"``).

Two operators, so ``torch.compile`` (``fullgraph=True``), ``FlopCounterMode`` and
``torch.library.opcheck`` all see them::

    attnops::ms_deform_attn(Tensor value, Tensor spatial_shapes, Tensor sampling_locations,
                            Tensor attention_weights, str cpu_kernel="torch",
                            bool validated=False) -> Tensor
    attnops::ms_deform_attn_backward(Tensor grad_output, Tensor value, Tensor spatial_shapes,
                            Tensor sampling_locations, Tensor attention_weights,
                            bool deterministic, str cpu_kernel="torch") -> (Tensor, Tensor, Tensor)

Shapes as in :mod:`attnops.deformable.inputs`; ``spatial_shapes`` is an ``(L, 2)`` integer
tensor *on value's device*, read only by the kernels, so a call never syncs.
``level_start_index`` is not an argument: like every implementation in this package, the
kernels derive the level offsets from ``spatial_shapes``. The registry function
:func:`ms_deform_attn_triton` accepts the full functional signature and turns a Python list
of shapes into a cached device tensor (created once per shapes and device, without a sync).

Why ``custom_op`` and not ``triton_op``: ``triton_op`` makes Inductor trace the Python body
for *every* device, so a CPU graph would be decomposed into Triton launches; an opaque
custom op keeps one kernel per device, and Inductor gains nothing from seeing these kernels
(nothing fuses into a gather-scatter).

Kernels:

* ``cuda``: the Triton kernels of :mod:`attnops.deformable.triton_kernels`.
* ``cpu``, chosen by the op's ``cpu_kernel`` argument (no global switch):

  - ``"torch"`` (the default for a direct call): forward = the ``"torch"`` implementation
    (``embedding_bag``); backward = a plain PyTorch formula here (gather the four corner rows,
    dot products, ``index_add_``, which is sequential and so deterministic on CPU), processed
    in chunks so memory stays bounded. (Not autograd through the ``"torch"`` forward:
    autograd is off inside an op's kernel.)
  - ``"triton"`` (what ``impl="triton"`` passes): the Triton kernels under the interpreter,
    which needs ``TRITON_INTERPRET=1`` before triton is first imported (slow; for tests).
* ``Meta``/fake: output shapes only.

Validation: a direct call checks its inputs (``ValueError`` naming the argument);
``ms_deform_attn`` has already checked them once (:class:`~.inputs.MSDeformInputs`) and
passes ``validated=True``, so the kernels run on trusted inputs.

Autograd: the backward op is called with ``deterministic`` =
``torch.are_deterministic_algorithms_enabled()``: ``True`` sums grad_value in 64-bit fixed
point (bitwise reproducible), ``False`` uses float atomics. Double backward is not
supported.

FLOPs: see :func:`attnops.flops.ms_deform_attn_flops` (forward ``10*B*Q*M*L*P*D``, backward
twice that).
"""

from __future__ import annotations

import importlib.util
import os

import torch
from torch import Tensor

from ..checks import check_ndim
from ..flops import ms_deform_attn_flops
from ..registry import implementation
from .inputs import SpatialShapes, check_ms_deform_inputs, shapes_as_tensor

__all__ = [
    "kernels_interpreted",
    "ms_deform_attn_backward_cpu",
    "ms_deform_attn_triton",
    "triton_unavailable_reason",
]

#: (atol, rtol) against the float64 reference per value dtype (computed in fp32/fp64 and
#: rounded once; same budget as the "torch" implementation).
TOLERANCES = {
    torch.float64: (1e-10, 1e-8),
    torch.float32: (2e-5, 1e-4),
    torch.float16: (2e-3, 2e-2),
    torch.bfloat16: (1e-2, 2e-2),
}

_INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"  # read once, at import


#: Whether the ``triton`` package is missing (checked once, without importing it).
_TRITON_MISSING = importlib.util.find_spec("triton") is None


def triton_unavailable_reason() -> str | None:
    """Why the Triton kernels can't run on this machine, or None. (A constant: cheap, and
    traceable by ``torch.compile``, since dispatch asks on every call.)"""
    return "triton is not installed" if _TRITON_MISSING else None


def _kernels():
    from . import triton_kernels as kernels  # imports the triton package: only when a kernel runs

    return kernels


def kernels_interpreted() -> bool:
    """Whether the Triton kernels can run under the interpreter.

    ``@triton.jit`` picks compiled or interpreted when a module is imported, so this needs
    ``TRITON_INTERPRET=1`` set before ``triton.language`` (whose ``tl.sum``, ``tl.zeros``
    are jit functions too) and before the kernel modules (:mod:`attnops.deformable.triton_common`,
    ``triton_forward``, ``triton_backward``) were first imported.
    """
    if triton_unavailable_reason() is not None:
        return False
    import triton.language as tl

    from .triton_forward import _ms_deform_attn_fwd_kernel

    return all(type(fn).__name__ == "InterpretedFunction" for fn in (_ms_deform_attn_fwd_kernel, tl.sum, tl.zeros))


_CPU_KERNELS = ("torch", "triton")


def _check_cpu_kernel(cpu_kernel: str) -> None:
    if cpu_kernel not in _CPU_KERNELS:
        raise ValueError(f"cpu_kernel must be 'torch' or 'triton', got {cpu_kernel!r}")
    if cpu_kernel == "triton" and not kernels_interpreted():
        raise ValueError(
            "cpu_kernel='triton' needs the Triton interpreter: TRITON_INTERPRET=1 in the "
            "environment before the kernels are first used"
        )


def _compute_dtype(*tensors: Tensor) -> torch.dtype:
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def ms_deform_attn_backward_cpu(
    grad_output: Tensor,
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    chunk_elements: int = 2**22,
) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients of deformable attention in plain PyTorch (the ops' CPU backward).

    Same formulas as the Triton kernel: with ``d_c = <grad_out row, corner row c>``,
    grad_attention = sum_c w_c d_c, grad_x = a W sum_c (dw_c/dfx) d_c, grad_y likewise, and
    grad_value[corner row c] += a w_c grad_out row (``index_add_``). Computed in float32
    (float64 if any input is float64), over chunks of ``(b, q, m)`` rows so that no more than
    ``chunk_elements`` gathered values are held at once.
    """
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    LP = L * P
    dtype = _compute_dtype(value, sampling_locations, attention_weights, grad_output)
    shapes = spatial_shapes.to(torch.int64)
    areas = shapes[:, 0] * shapes[:, 1]
    starts = (torch.cumsum(areas, 0) - areas).repeat_interleave(P)  # (L*P,)
    height = shapes[:, 0].repeat_interleave(P)
    width = shapes[:, 1].repeat_interleave(P)
    size = torch.stack([width, height], -1).to(dtype)  # (L*P, 2) as (W, H)

    table = value.to(dtype).reshape(B * S * M, D)  # row (b, s, m)
    n = B * Q * M
    loc = sampling_locations.to(dtype).reshape(n, LP, 2)
    attn = attention_weights.to(dtype).reshape(n, LP)
    grad = grad_output.to(dtype).reshape(n, D)
    # table row of pixel (0, 0) of every sample's level, for each (b, q, m) row
    bqm = torch.arange(n)
    b_idx, m_idx = bqm // (Q * M), bqm % M
    grad_table = torch.zeros_like(table)
    grad_loc = torch.empty(n, LP, 2, dtype=dtype)
    grad_attn = torch.empty(n, LP, dtype=dtype)
    zero = torch.zeros((), dtype=dtype)

    step = max(1, chunk_elements // max(1, LP * D * 4))
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        pix = loc[lo:hi] * size - 0.5  # (c, LP, 2) pixel coordinates, align_corners=False
        pix = pix.clamp(min=-2.0).minimum(size + 1)  # ±inf: outside, finite weights; NaN stays
        corner0 = torch.floor(pix)
        frac = pix - corner0
        fx, fy = frac[..., 0], frac[..., 1]
        x0, y0 = corner0[..., 0], corner0[..., 1]
        a = attn[lo:hi]
        g = grad[lo:hi]
        base = (b_idx[lo:hi, None] * S + starts) * M + m_idx[lo:hi, None]  # (c, LP)
        dots, weights, rows, inside = [], [], [], []
        for dy in (0, 1):
            for dx in (0, 1):
                xi, yi = x0 + dx, y0 + dy
                ok = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)  # NaN: False
                wx = fx if dx else 1 - fx
                wy = fy if dy else 1 - fy
                s = torch.where(ok, yi * width + xi, zero).to(torch.int64)
                row = base + s * M
                corner_rows = torch.where(ok[..., None], table[row], zero)  # (c, LP, D)
                dots.append((corner_rows * g[:, None, :]).sum(-1))
                weights.append(wx * wy)  # NaN for a NaN location, as in the reference
                rows.append(row)
                inside.append(ok)
        d00, d01, d10, d11 = dots
        w00, w01, w10, w11 = weights
        grad_attn[lo:hi] = w00 * d00 + w01 * d01 + w10 * d10 + w11 * d11
        grad_loc[lo:hi, :, 0] = a * ((1 - fy) * (d01 - d00) + fy * (d11 - d10)) * size[:, 0]
        grad_loc[lo:hi, :, 1] = a * ((1 - fx) * (d10 - d00) + fx * (d11 - d01)) * size[:, 1]
        for w, row, ok in zip(weights, rows, inside):
            contribution = (a * w)[..., None] * g[:, None, :]  # (c, LP, D)
            grad_table.index_add_(0, row[ok], contribution[ok])

    return (
        grad_table.view(B, S, M, D).to(value.dtype),
        grad_loc.view(sampling_locations.shape).to(sampling_locations.dtype),
        grad_attn.view(attention_weights.shape).to(attention_weights.dtype),
    )


# ----------------------------------------------------------------------------- the ops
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
    from .torch import ms_deform_attn_torch

    return ms_deform_attn_torch(value, spatial_shapes, None, sampling_locations, attention_weights)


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
    return ms_deform_attn_backward_cpu(grad_output, value, spatial_shapes, sampling_locations, attention_weights)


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


# ----------------------------------------------------------------------------- FLOPs
def _register_flop_formulas() -> None:
    from torch.utils.flop_counter import register_flop_formula

    @register_flop_formula(torch.ops.attnops.ms_deform_attn)
    def _forward_flops(value_shape, spatial_shapes_shape, loc_shape, *args, **kwargs) -> int:
        B, _, M, D = value_shape
        _, Q, _, L, P, _ = loc_shape
        return ms_deform_attn_flops(B, Q, M, L, P, D)

    @register_flop_formula(torch.ops.attnops.ms_deform_attn_backward)
    def _backward_flops(grad_shape, value_shape, spatial_shapes_shape, loc_shape, *args, **kwargs) -> int:
        B, _, M, D = value_shape
        _, Q, _, L, P, _ = loc_shape
        return ms_deform_attn_flops(B, Q, M, L, P, D, backward=True)


_register_flop_formulas()


# ----------------------------------------------------------------------------- registry
_SHAPES_CACHE: dict[tuple, Tensor] = {}
_SHAPES_CACHE_SIZE = 64


def _shapes_on_device(spatial_shapes: SpatialShapes, device: torch.device) -> Tensor:
    """``spatial_shapes`` as an ``(L, 2)`` int64 tensor on ``device``, without a sync.

    A tensor is returned as is (validation checks its device). A list is converted once per
    (shapes, device) and cached; under ``torch.compile`` it becomes a graph constant.
    """
    if isinstance(spatial_shapes, Tensor):
        return spatial_shapes
    try:
        pairs = tuple(tuple(int(v) for v in pair) for pair in spatial_shapes)
    except (TypeError, ValueError):
        raise ValueError(
            f"spatial_shapes must be an (L, 2) integer tensor or a list of (H, W) pairs, got {spatial_shapes!r}"
        ) from None
    if torch.compiler.is_compiling():
        return torch.tensor(pairs, dtype=torch.int64, device=device)
    key = (pairs, device)
    cached = _SHAPES_CACHE.get(key)
    if cached is None:
        cached = shapes_as_tensor(pairs, device)  # validates; pinned non-blocking copy
        if len(_SHAPES_CACHE) >= _SHAPES_CACHE_SIZE:
            _SHAPES_CACHE.pop(next(iter(_SHAPES_CACHE)))
        _SHAPES_CACHE[key] = cached
    return cached


def _interpreter_dtypes(inputs) -> list[str]:
    """CPU tensors run under the Triton interpreter, which computes float32/float64 only."""
    value = inputs.get("value")
    if not isinstance(value, Tensor) or value.device.type != "cpu":
        return []
    return [
        f"the Triton interpreter (CPU tensors) computes float32/float64 only, got {name} "
        + str(t.dtype).replace("torch.", "")
        for name, t in inputs.items()
        if isinstance(t, Tensor) and t.dtype in (torch.float16, torch.bfloat16)
    ]


@implementation(
    "deformable",
    "triton",
    devices=("cuda", "cpu") if _INTERPRET else ("cuda",),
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
    shapes = _shapes_on_device(spatial_shapes, value.device)
    return torch.ops.attnops.ms_deform_attn(value, shapes, sampling_locations, attention_weights, cpu_kernel, True)
