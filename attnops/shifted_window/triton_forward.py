"""The Triton forward kernel of shifted-window attention and its launcher (semantics, blocking
and precision: :mod:`.triton_common`)."""

from __future__ import annotations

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
    forward_config,
    token_major_empty,
)

__all__ = ["shifted_window_attention_forward_triton"]


# fmt: off
@triton.jit(do_not_specialize=_SIZES)
def _swin_attn_fwd_kernel(
    q_ptr, k_ptr, v_ptr, bias_ptr, out_ptr,
    # strides (batch, head, row, column, channel) of q, k, v and the output
    sq_b, sq_h, sq_i, sq_j, sq_c,
    sk_b, sk_h, sk_i, sk_j, sk_c,
    sv_b, sv_h, sv_i, sv_j, sv_c,
    so_b, so_h, so_i, so_j, so_c,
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
    head, _, first, last, ch, scale = _program_setup(heads, n_windows, windows_per_program, D, BLOCK_D, IS_F64)
    cdt = scale.dtype
    ch_ok = ch < D
    bias = _bias_tile(bias_ptr, head, WINDOW, BLOCK, cdt) if HAS_BIAS else 0.0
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
        p = _window_probabilities(q, k, bias, scale, row_region, col_region, real, HAS_BIAS, PRECISION)
        out = tl.dot(p.to(v.dtype), v, input_precision=PRECISION)
        base, offs = _tile_offsets(b, h64, i, j, ch, so_b, so_h, so_i, so_j, so_c, USE_INT64)
        tl.store(out_ptr + base + offs, out.to(out_ptr.dtype.element_ty), mask=mask)


#: launches _swin_attn_fwd_kernel without JITFunction.run's per-call binding (attnops.triton_launch)
_swin_attn_fwd_launch = CachedKernel(_swin_attn_fwd_kernel)


def shifted_window_attention_forward_triton(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    window_size: int,
    shift_size: int,
    rel_pos_bias: torch.Tensor | None,
    *,
    out: torch.Tensor | None = None,
    config: KernelConfig | None = None,
) -> torch.Tensor:
    """Forward on validated inputs: q, k, v (B, heads, H, W, d) of any strides, rel_pos_bias
    (heads, (2w-1)**2) or None → (B, heads, H, W, d) in q's dtype (:func:`token_major_empty`
    layout, or ``out``, any layout, every element written)."""
    B, heads, H, W, d = q.shape
    if out is None:
        out = token_major_empty(B, heads, H, W, d, q.dtype, q.device)
    if out.numel() == 0:
        return out
    cfg = config or forward_config(B * -(-H // window_size) * -(-W // window_size), heads, window_size, q.dtype)
    sizes, meta, groups = _common_args(q, window_size, shift_size, (q, k, v, out), cfg)
    bias = rel_pos_bias.contiguous() if rel_pos_bias is not None else q
    _swin_attn_fwd_launch[(groups * heads,)](
        q, k, v, bias, out, *q.stride(), *k.stride(), *v.stride(), *out.stride(), *sizes,
        HAS_BIAS=rel_pos_bias is not None, **meta,
    )  # fmt: skip
    return out
