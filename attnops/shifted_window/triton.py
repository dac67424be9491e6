"""``torch.library`` operators for shifted-window attention (implementation ``"triton"``).

Two operators, so ``torch.compile`` (``fullgraph=True``), ``FlopCounterMode`` and
``torch.library.opcheck`` all see them::

    attnops::shifted_window_attention(Tensor q, Tensor k, Tensor v, int window_size,
        int shift_size, Tensor? rel_pos_bias, str cpu_kernel="torch", bool validated=False) -> Tensor
    attnops::shifted_window_attention_backward(Tensor grad_out, Tensor q, Tensor k, Tensor v,
        int window_size, int shift_size, Tensor? rel_pos_bias, str cpu_kernel="torch")
        -> (Tensor dq, Tensor dk, Tensor dv, Tensor d_rel_pos_bias)

Shapes and semantics as :mod:`attnops.shifted_window` (q, k, v (B, heads, H, W, d) of *any*
strides: the module's strided views of its qkv projection are read in place). The output and
dq, dk, dv are (B, heads, H, W, d) tensors laid out as (B, H, W, heads, d) in memory
(:func:`~.triton_kernels.token_major_empty`), which the module's output projection reads as a
view. ``d_rel_pos_bias`` is an empty (0,) tensor when there is no bias (an op cannot return
None).

Kernels:

* ``cuda``: the Triton kernels of :mod:`.triton_kernels` (:mod:`.triton_common`,
  :mod:`.triton_forward`, :mod:`.triton_backward`);
* ``cpu``, chosen by the op's ``cpu_kernel`` argument (no global switch): ``"torch"`` (the
  default for a direct call) runs the ``"sdpa"`` implementation forward and the explicit
  window-attention gradient formulas of :func:`shifted_window_attention_backward_torch`;
  ``"triton"`` (what ``impl="triton"`` passes) runs the Triton kernels under the interpreter,
  which needs ``TRITON_INTERPRET=1`` before triton is first imported (slow; for tests);
* ``Meta``/fake: output shapes and strides only.

Two routes to the same kernels, as the deformable family's (:mod:`attnops.deformable.triton`):
eager calls (no ``torch.compile``, tracing or dispatch mode active) go through
:class:`_EagerTritonShiftedWindow`, an ``autograd.Function`` around the launchers, because the
op's dispatch and its generated autograd node cost more host time than a small window
kernel runs; everything else goes through the op. Both launch the same kernels with the same
arguments and agree bit for bit (tested).

Validation: a direct call checks its inputs (:class:`~.inputs.ShiftedWindowInputs`,
``ValueError`` naming the argument); the registry function passes ``validated=True``.

Autograd saves q, k, v and the bias (no forward output, no log-sum-exp: the backward
recomputes each window's softmax whole). The bias gradient is deterministic (per-program
partial sums reduced in a fixed order, see :mod:`.triton_backward`); there are no atomics, so no
non-deterministic mode either. Double backward is not supported.

FLOPs: :func:`attnops.flops.shifted_window_attention_flops` (the count ``FlopCounterMode``
gives the ``"sdpa"`` implementation's padded windows; backward twice the forward).
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from ..flops import shifted_window_attention_flops
from ..registry import implementation
from ..tolerances import SDPA_TOLERANCES
from ..triton_support import (
    INTERPRET,
    check_cpu_kernel,
    eager_route,
    interpreted,
    interpreter_dtype_reasons,
    triton_unavailable_reason,
)
from .inputs import ShiftedWindowInputs
from .reference import from_windows, relative_position_index, to_windows, window_attention_allowed

__all__ = [
    "kernels_interpreted",
    "shifted_window_attention_backward_torch",
    "shifted_window_attention_triton",
    "triton_unavailable_reason",
]

#: The kernels' limits: a window's w*w tokens fill one tile of at most MAX_TOKENS slots
#: (w <= 11), and the q, k, v and dO tiles, [tile, d] each, live together (d <= MAX_HEAD_DIM).
MAX_TOKENS, MAX_HEAD_DIM = 128, 128


def _kernels():
    from . import triton_kernels as kernels  # imports the triton package: only when a kernel runs

    return kernels


@functools.cache  # fixed once the kernel modules are imported, which the first call does
def kernels_interpreted() -> bool:
    """Whether the Triton kernels run under the interpreter (:mod:`attnops.triton_support`:
    ``TRITON_INTERPRET=1`` before ``triton.language`` and the kernel modules were first imported)."""
    if triton_unavailable_reason() is not None:
        return False
    from .triton_forward import _swin_attn_fwd_kernel

    return interpreted(_swin_attn_fwd_kernel)


def _check_cpu_kernel(cpu_kernel: str) -> None:
    check_cpu_kernel(cpu_kernel, kernels_interpreted)


def _token_major_like(q: Tensor) -> Tensor:
    B, heads, H, W, d = q.shape
    return q.new_empty((B, H, W, heads, d)).permute(0, 3, 1, 2, 4)


# ----------------------------------------------------------------------------- CPU (plain PyTorch)
def shifted_window_attention_backward_torch(
    grad_out: Tensor, q: Tensor, k: Tensor, v: Tensor, window_size: int, shift_size: int, rel_pos_bias: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Gradients of shifted-window attention in plain PyTorch (the ops' CPU backward), by the
    formulas the Triton kernel uses, on the reference's windows: P = softmax(S),
    dV = Pᵀ dO, dP = dO Vᵀ, dS = P ∘ (dP − rowsum(P ∘ dP)), dQ = dS K / √d, dK = dSᵀ Q / √d,
    d bias[h, e] = sum of dS over every window and image at the pairs of offset e. Computed
    in float32 (float64 for float64 inputs)."""
    B, heads, H, W, d = q.shape
    w, s = window_size, shift_size
    dtype = torch.float64 if q.dtype == torch.float64 else torch.float32
    qw, kw, vw, gw = (to_windows(t.to(dtype), w, s) for t in (q, k, v, grad_out))  # (B, nW, heads, N, d)
    scale = 1.0 / math.sqrt(d)
    scores = qw @ kw.transpose(-2, -1) * scale
    index = relative_position_index(w, q.device)  # (N, N)
    if rel_pos_bias is not None:
        scores = scores + rel_pos_bias.to(dtype)[:, index]
    allowed = window_attention_allowed(H, W, w, s, q.device)  # (nW, N, N)
    p = scores.masked_fill(~allowed[:, None], float("-inf")).softmax(-1)
    dv = p.transpose(-2, -1) @ gw
    dp = gw @ vw.transpose(-2, -1)
    ds = p * (dp - (p * dp).sum(-1, keepdim=True))
    dq, dk = ds @ kw * scale, ds.transpose(-2, -1) @ qw * scale
    grads = []
    for g, like in ((dq, q), (dk, k), (dv, v)):
        out = _token_major_like(like)
        out.copy_(from_windows(g, w, s, H, W))
        grads.append(out)
    dbias = None
    if rel_pos_bias is not None:
        summed = ds.sum((0, 1)).flatten(1)  # (heads, N*N)
        dbias = torch.zeros(heads, (2 * w - 1) ** 2, dtype=dtype, device=q.device)
        dbias = dbias.index_add_(1, index.flatten(), summed).to(rel_pos_bias.dtype)  # sequential on CPU
    return grads[0], grads[1], grads[2], dbias


# ----------------------------------------------------------------------------- the ops
@torch.library.custom_op("attnops::shifted_window_attention", mutates_args=(), device_types="cuda")
def _swin_op(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    window_size: int,
    shift_size: int,
    rel_pos_bias: Tensor | None,
    cpu_kernel: str = "torch",
    validated: bool = False,
) -> Tensor:
    if not validated:
        ShiftedWindowInputs.validate(q, k, v, window_size, shift_size, rel_pos_bias)
    return _kernels().shifted_window_attention_forward_triton(q, k, v, window_size, shift_size, rel_pos_bias)


@_swin_op.register_kernel("cpu")
def _swin_cpu(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    window_size: int,
    shift_size: int,
    rel_pos_bias: Tensor | None,
    cpu_kernel: str = "torch",
    validated: bool = False,
) -> Tensor:
    _check_cpu_kernel(cpu_kernel)
    if not validated:
        ShiftedWindowInputs.validate(q, k, v, window_size, shift_size, rel_pos_bias)
    if cpu_kernel == "triton":
        return _kernels().shifted_window_attention_forward_triton(q, k, v, window_size, shift_size, rel_pos_bias)
    from .sdpa import shifted_window_attention_sdpa

    bias = None if rel_pos_bias is None else rel_pos_bias.to(q.dtype)
    out = _token_major_like(q)
    out.copy_(shifted_window_attention_sdpa(q, k, v, window_size, shift_size, bias))
    return out


@_swin_op.register_fake
def _swin_fake(q, k, v, window_size, shift_size, rel_pos_bias, cpu_kernel="torch", validated=False):
    return _token_major_like(q)


@torch.library.custom_op("attnops::shifted_window_attention_backward", mutates_args=(), device_types="cuda")
def _swin_backward_op(
    grad_out: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    window_size: int,
    shift_size: int,
    rel_pos_bias: Tensor | None,
    cpu_kernel: str = "torch",
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    return _no_none_bias(
        _kernels().shifted_window_attention_backward_triton(grad_out, q, k, v, window_size, shift_size, rel_pos_bias),
        q,
    )


@_swin_backward_op.register_kernel("cpu")
def _swin_backward_cpu(
    grad_out: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    window_size: int,
    shift_size: int,
    rel_pos_bias: Tensor | None,
    cpu_kernel: str = "torch",
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    _check_cpu_kernel(cpu_kernel)
    if cpu_kernel == "triton":
        grads = _kernels().shifted_window_attention_backward_triton(
            grad_out, q, k, v, window_size, shift_size, rel_pos_bias
        )
    else:
        grads = shifted_window_attention_backward_torch(grad_out, q, k, v, window_size, shift_size, rel_pos_bias)
    return _no_none_bias(grads, q)


def _no_none_bias(grads, q: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    dq, dk, dv, dbias = grads
    return dq, dk, dv, q.new_empty(0) if dbias is None else dbias


@_swin_backward_op.register_fake
def _swin_backward_fake(grad_out, q, k, v, window_size, shift_size, rel_pos_bias, cpu_kernel="torch"):
    dbias = q.new_empty(0) if rel_pos_bias is None else torch.empty_like(rel_pos_bias)
    return _token_major_like(q), _token_major_like(q), _token_major_like(q), dbias


def _setup_context(ctx, inputs, output) -> None:
    q, k, v, window_size, shift_size, rel_pos_bias, cpu_kernel, _ = inputs
    ctx.save_for_backward(q, k, v, rel_pos_bias)
    ctx.window_size, ctx.shift_size, ctx.cpu_kernel = window_size, shift_size, cpu_kernel


def _backward(ctx, grad_out):
    q, k, v, rel_pos_bias = ctx.saved_tensors
    dq, dk, dv, dbias = _swin_backward_op(
        grad_out, q, k, v, ctx.window_size, ctx.shift_size, rel_pos_bias, ctx.cpu_kernel
    )
    return dq, dk, dv, None, None, None if rel_pos_bias is None else dbias, None, None


_swin_op.register_autograd(_backward, setup_context=_setup_context)


# ----------------------------------------------------------------------------- eager route
class _EagerTritonShiftedWindow(torch.autograd.Function):
    """The launchers without the op around them (module docstring): forward saves q, k, v and
    the bias, backward runs the backward kernel once; no double backward."""

    @staticmethod
    def forward(ctx, q, k, v, window_size, shift_size, rel_pos_bias):
        ctx.save_for_backward(q, k, v, rel_pos_bias)
        ctx.window_size, ctx.shift_size = window_size, shift_size
        return _kernels().shifted_window_attention_forward_triton(q, k, v, window_size, shift_size, rel_pos_bias)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        q, k, v, rel_pos_bias = ctx.saved_tensors
        dq, dk, dv, dbias = _kernels().shifted_window_attention_backward_triton(
            grad_out, q, k, v, ctx.window_size, ctx.shift_size, rel_pos_bias
        )
        return dq, dk, dv, None, None, dbias


# ----------------------------------------------------------------------------- FLOPs
def _register_flop_formulas() -> None:
    from torch.utils.flop_counter import register_flop_formula

    @register_flop_formula(torch.ops.attnops.shifted_window_attention)
    def _forward_flops(q_shape, k_shape, v_shape, window_size, *args, **kwargs) -> int:
        B, heads, H, W, d = q_shape
        return shifted_window_attention_flops(B, heads, H, W, d, window_size)

    @register_flop_formula(torch.ops.attnops.shifted_window_attention_backward)
    def _backward_flops(grad_shape, q_shape, k_shape, v_shape, window_size, *args, **kwargs) -> int:
        B, heads, H, W, d = q_shape
        return shifted_window_attention_flops(B, heads, H, W, d, window_size, backward=True)


_register_flop_formulas()


# ----------------------------------------------------------------------------- registry
def _check(inputs) -> list[str]:
    """Limits of the one-tile kernels, and the interpreter's dtypes on CPU tensors (reads only
    the entries present: a capability probe may pass just the tensors)."""
    q, w = inputs.get("q"), inputs.get("window_size")
    reasons: list[str] = []
    if not isinstance(q, Tensor):
        return reasons
    if isinstance(w, int) and w * w > MAX_TOKENS:
        reasons.append(
            f"window_size={w}: the Triton kernels hold a window's w*w tokens in one tile of at most "
            f"{MAX_TOKENS} (window_size <= 11); use impl='sdpa'"
        )
    if q.shape[-1] > MAX_HEAD_DIM:
        reasons.append(f"head dim d={q.shape[-1]}: the Triton kernels take d <= {MAX_HEAD_DIM}")
    if q.device.type == "cpu":
        reasons.extend(interpreter_dtype_reasons([("q", q)]))
    return reasons


@implementation(
    "shifted_window",
    "triton",
    devices=("cuda", "cpu") if INTERPRET else ("cuda",),
    priority={"cuda": 20},
    available=triton_unavailable_reason,
    check=_check,
    tolerances=SDPA_TOLERANCES,
    description=(
        "fused Triton kernels via torch.library (compile/opcheck/FlopCounter): one tile a window, "
        "shift and padding by index, fp32 softmax, deterministic bias gradient"
    ),
)
def shifted_window_attention_triton(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    window_size: int,
    shift_size: int = 0,
    rel_pos_bias: Tensor | None = None,
    cpu_kernel: str = "triton",
) -> Tensor:
    """Shifted-window attention through the Triton kernels: the eager route or the
    ``attnops::shifted_window_attention`` op (module docstring).

    Same contract as the reference, on inputs validated by the caller; ``cpu_kernel`` picks
    what runs CPU tensors: the Triton kernels under the interpreter (``"triton"``, what
    ``impl="triton"`` means) or the op's plain PyTorch kernels (``"torch"``).
    """
    if eager_route(q, cpu_kernel):
        if q.device.type == "cpu":
            _check_cpu_kernel(cpu_kernel)  # the interpreter must be on
        return _EagerTritonShiftedWindow.apply(q, k, v, window_size, shift_size, rel_pos_bias)
    return torch.ops.attnops.shifted_window_attention(q, k, v, window_size, shift_size, rel_pos_bias, cpu_kernel, True)
