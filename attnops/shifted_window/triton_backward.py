"""The Triton backward kernel of shifted-window attention and its launcher (semantics,
blocking and precision: :mod:`.triton_common`).

Backward. A program recomputes each window's probabilities (the whole row is in its tile, so
neither the forward's output nor its log-sum-exp is needed; ``delta = rowsum(P * dP)`` equals
FlashAttention's ``rowsum(dO * O)``), and writes dq, dk, dv of its windows directly: every
token belongs to exactly one window, so no accumulation crosses programs. The bias gradient
sums ``dS`` over every window and image, which is deterministic here: each program adds its
windows' ``dS`` tiles, in a fixed order, into a register tile and writes it to its own slot of
a ``(programs, heads, N * N + 1)`` buffer (the last entry a zero); the buffer is then summed over programs
(``torch.sum``, a fixed reduction order) and each table entry gathers its ``(t, u)`` pairs
(:func:`bias_grad_from_pairs`). No float atomics anywhere: bitwise reproducible.
"""

from __future__ import annotations

import functools

import torch
import triton
import triton.language as tl

from ..triton_launch import CachedKernel
from .triton_common import (
    _SIZES,
    KernelConfig,
    _bias_tile,
    _common_args,
    _program_setup,
    _tile_mask,
    _tile_offsets,
    _window_probabilities,
    _window_slots,
    backward_config,
    token_major_empty,
)

__all__ = ["bias_grad_from_pairs", "shifted_window_attention_backward_triton"]


# fmt: off
@triton.jit(do_not_specialize=_SIZES)
def _swin_attn_bwd_kernel(
    q_ptr, k_ptr, v_ptr, bias_ptr, do_ptr,
    dq_ptr, dk_ptr, dv_ptr,  # written, in one layout (strides sg_*)
    dbias_ptr,  # written: (programs // heads, heads, N * N + 1) partial sums of dS and a 0, compute dtype
    # strides (batch, head, row, column, channel) of q, k, v, dO and the gradients
    sq_b, sq_h, sq_i, sq_j, sq_c,
    sk_b, sk_h, sk_i, sk_j, sk_c,
    sv_b, sv_h, sv_i, sv_j, sv_c,
    sdo_b, sdo_h, sdo_i, sdo_j, sdo_c,
    sg_b, sg_h, sg_i, sg_j, sg_c,
    heads, H, W, Hp, Wp, n_win_rows, n_win_cols, n_windows, windows_per_program,
    D: tl.constexpr,
    WINDOW: tl.constexpr,
    SHIFT: tl.constexpr,
    BLOCK: tl.constexpr,
    BLOCK_D: tl.constexpr,
    HAS_BIAS: tl.constexpr,
    IS_F64: tl.constexpr,
    USE_INT64: tl.constexpr,
    PRECISION: tl.constexpr,
):
    # fmt: on
    head, group, first, last, ch, scale = _program_setup(heads, n_windows, windows_per_program, D, BLOCK_D, IS_F64)
    cdt = scale.dtype
    ch_ok = ch < D
    bias = _bias_tile(bias_ptr, head, WINDOW, BLOCK, cdt) if HAS_BIAS else 0.0
    dbias = tl.zeros([BLOCK, BLOCK], dtype=cdt)  # this program's sum of dS over its windows
    windows_per_image = n_win_rows * n_win_cols
    h64 = head.to(tl.int64)
    for flat in range(first, last):
        b = flat // windows_per_image  # int64, like flat
        n = (flat % windows_per_image).to(tl.int32)  # the window in its image: int32 slot arithmetic
        i, j, real, row_region, col_region = _window_slots(
            n, n_win_rows, n_win_cols, H, W, Hp, Wp, WINDOW, SHIFT, BLOCK
        )
        mask = _tile_mask(real, ch_ok, D, BLOCK_D)
        base, offs = _tile_offsets(b, h64, i, j, ch, sq_b, sq_h, sq_i, sq_j, sq_c, USE_INT64)
        q = tl.load(q_ptr + base + offs, mask=mask, other=0.0)
        base, offs = _tile_offsets(b, h64, i, j, ch, sk_b, sk_h, sk_i, sk_j, sk_c, USE_INT64)
        k = tl.load(k_ptr + base + offs, mask=mask, other=0.0)
        base, offs = _tile_offsets(b, h64, i, j, ch, sv_b, sv_h, sv_i, sv_j, sv_c, USE_INT64)
        v = tl.load(v_ptr + base + offs, mask=mask, other=0.0)
        # dO of padded query slots is 0 (masked): their rows of dP, and so of dS, vanish
        base, offs = _tile_offsets(b, h64, i, j, ch, sdo_b, sdo_h, sdo_i, sdo_j, sdo_c, USE_INT64)
        do = tl.load(do_ptr + base + offs, mask=mask, other=0.0).to(q.dtype)
        p = _window_probabilities(q, k, bias, scale, row_region, col_region, real, HAS_BIAS, PRECISION)
        dv = tl.dot(tl.trans(p.to(q.dtype)), do, input_precision=PRECISION)
        dp = tl.dot(do, tl.trans(v), input_precision=PRECISION)
        # dS = P * (dP - rowsum(P * dP)): the gradient of the scaled, biased scores
        ds = p * (dp - tl.sum(p * dp, axis=1)[:, None])
        dq = tl.dot(ds.to(q.dtype), k, input_precision=PRECISION) * scale
        dk = tl.dot(tl.trans(ds.to(q.dtype)), q, input_precision=PRECISION) * scale
        out_ty = dq_ptr.dtype.element_ty
        base, offs = _tile_offsets(b, h64, i, j, ch, sg_b, sg_h, sg_i, sg_j, sg_c, USE_INT64)  # dq, dk, dv alike
        tl.store(dq_ptr + base + offs, dq.to(out_ty), mask=mask)
        tl.store(dk_ptr + base + offs, dk.to(out_ty), mask=mask)
        tl.store(dv_ptr + base + offs, dv.to(out_ty), mask=mask)
        if HAS_BIAS:
            dbias += ds
    if HAS_BIAS:
        # this program's N x N partial sum, compact (t * N + u), into its own slot, then a 0 at
        # slot N * N, where the table gather sends the pairs that fall outside the window
        t = tl.arange(0, BLOCK)
        inside = (t < WINDOW * WINDOW)[:, None] & (t < WINDOW * WINDOW)[None, :]
        slot = dbias_ptr + (group.to(tl.int64) * heads + head) * (WINDOW * WINDOW * WINDOW * WINDOW + 1)
        tl.store(slot + t[:, None] * (WINDOW * WINDOW) + t[None, :], dbias, mask=inside)
        tl.store(slot + WINDOW * WINDOW * WINDOW * WINDOW + t, tl.zeros([BLOCK], dtype=cdt), mask=t < 1)


#: launches _swin_attn_bwd_kernel without JITFunction.run's per-call binding (attnops.triton_launch)
_swin_attn_bwd_launch = CachedKernel(_swin_attn_bwd_kernel)


def shifted_window_attention_backward_triton(
    grad_out: torch.Tensor,
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    window_size: int,
    shift_size: int,
    rel_pos_bias: torch.Tensor | None,
    *,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    config: KernelConfig | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Backward: (dq, dk, dv, d rel_pos_bias or None), each in its input's dtype; dq, dk, dv
    in the :func:`token_major_empty` layout, or ``out`` (three tensors of one layout)."""
    B, heads, H, W, d = q.shape
    if out is None:
        dq, dk, dv = (token_major_empty(B, heads, H, W, d, q.dtype, q.device) for _ in range(3))
    else:
        dq, dk, dv = out
        if not dq.stride() == dk.stride() == dv.stride():
            raise ValueError("out: dq, dk and dv must share one layout (strides)")
    w = window_size
    N = w * w
    compute = torch.float64 if q.dtype == torch.float64 else torch.float32
    if dq.numel() == 0:
        dbias = None if rel_pos_bias is None else torch.zeros_like(rel_pos_bias)
        return dq, dk, dv, dbias
    n_windows = B * -(-H // w) * -(-W // w)
    cfg = config or backward_config(n_windows, heads, w, q.dtype)
    sizes, meta, groups = _common_args(q, w, shift_size, (q, k, v, grad_out, dq), cfg)
    has_bias = rel_pos_bias is not None
    bias = rel_pos_bias.contiguous() if rel_pos_bias is not None else q
    partial = torch.empty(groups if has_bias else 0, heads, N * N + 1, dtype=compute, device=q.device)
    _swin_attn_bwd_launch[(groups * heads,)](
        q, k, v, bias, grad_out, dq, dk, dv, partial,
        *q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dq.stride(), *sizes,
        HAS_BIAS=has_bias, **meta,
    )  # fmt: skip
    if rel_pos_bias is None:
        return dq, dk, dv, None
    dbias = bias_grad_from_pairs(partial.sum(0), w)  # fixed-order sums: deterministic
    return dq, dk, dv, dbias.to(rel_pos_bias.dtype)


@functools.lru_cache(maxsize=32)
def _pair_index(window_size: int, device: torch.device) -> torch.Tensor:
    """(E, N): for each table entry e (an offset (dr, dc)) and each query slot t of a window,
    the compact index ``t * N + u`` of the pair whose key slot u has offset e from t, or
    ``N * N`` (the zero slot) where that u falls outside the window."""
    w = window_size
    N, side = w * w, 2 * w - 1
    e = torch.arange(side * side)
    dr, dc = e // side - (w - 1), e % side - (w - 1)  # (E,) query minus key
    t = torch.arange(N)
    key_r = (t // w)[None, :] - dr[:, None]  # (E, N)
    key_c = (t % w)[None, :] - dc[:, None]
    valid = (key_r >= 0) & (key_r < w) & (key_c >= 0) & (key_c < w)
    index = torch.where(valid, t[None, :] * N + key_r * w + key_c, N * N)
    with torch.inference_mode(False):
        return index.to(device)


def bias_grad_from_pairs(ds_sum: torch.Tensor, window_size: int) -> torch.Tensor:
    """(heads, N*N + 1) summed dS of every (query, key) slot pair, then a zero → (heads,
    (2w-1)**2): each table entry the sum of its pairs (one gather and a fixed-order sum:
    deterministic; two ops, since a small backward's host time is its op count; ``index_select``
    rather than advanced indexing, which costs more host time for the same gather)."""
    index = _pair_index(window_size, ds_sum.device)
    return ds_sum.index_select(1, index.view(-1)).view(ds_sum.shape[0], *index.shape).sum(-1)
