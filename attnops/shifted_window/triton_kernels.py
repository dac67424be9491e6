"""Triton kernels of shifted-window attention (forward and backward) and their launchers.

Semantics are :mod:`.reference`'s, computed without any copy of the inputs:

* **No pad, no roll, no partition.** Slot ``t`` of window ``n`` (window row ``wr``, column
  ``wc`` of the padded map; ``t = r * w + c`` row-major inside the window) holds position
  ``(a, b) = (wr * w + r, wc * w + c)`` of the padded map *after* the roll by ``-s``, i.e.
  the token that the roll moved there from ``(i, j) = ((a + s) mod Hp, (b + s) mod Wp)``.
  The kernels read and write q, k, v, the output and the gradients at ``(i, j)`` through
  the tensors' own strides (the module's q, k, v are strided views of one qkv projection);
  a slot with ``i >= H`` or ``j >= W`` is padding: never read (masked loads give 0), never
  written, never attended as a key.
* **Region mask from coordinates.** Swin labels the rolled, padded map with 3 x 3 regions:
  rows ``[0, Hp - w)``, ``[Hp - w, Hp - s)``, ``[Hp - s, Hp)`` (columns alike). Only the last
  window row (column) straddles two of them, at window-local row (column) ``w - s``. So a
  slot's labels are two booleans, ``row_region = (wr == last) & (r >= w - s)`` and
  ``col_region`` likewise, and a query attends to a key iff both labels agree and the key is
  a real token (with ``s = 0`` every label is False: one region).
* **Relative position bias by index.** For query slot ``(r, c)`` and key slot ``(r', c')``
  the bias is ``table[head, (r - r' + w - 1) * (2w - 1) + (c - c' + w - 1)]`` (Swin's
  ``relative_position_index``), gathered from the (heads, (2w-1)**2) table.

Blocking. A window's ``N = w*w`` tokens (49 for w = 7) fill one ``[BLOCK, BLOCK]`` tile,
``BLOCK`` = N rounded up to a power of two (at least 16, the smallest ``tl.dot``; at most
128, the limit :mod:`.triton` declares), the tail slots masked. With the whole window in one tile the softmax of a
row is exact in one pass (row max, exp, sum in float32): no online rescaling is needed. A
program owns one head and ``windows_per_program`` consecutive windows (flattened over batch
and windows), which it walks in a loop: the bias tile and the slot geometry are built once per
program, and the loop lets Triton overlap one window's loads with the previous one's math.
The head varies fastest across programs, so the programs reading one window's heads (adjacent
in the module's interleaved qkv memory) run side by side and share cache lines.

Backward. A program recomputes each window's probabilities (the whole row is in its tile, so
neither the forward's output nor its log-sum-exp is needed; ``delta = rowsum(P * dP)`` equals
FlashAttention's ``rowsum(dO * O)``), and writes dq, dk, dv of its windows directly: every
token belongs to exactly one window, so no accumulation crosses programs. The bias gradient
sums ``dS`` over every window and image, which is deterministic here: each program adds its
windows' ``dS`` tiles, in a fixed order, into a register tile and writes it to its own slot of
a ``(programs, heads, N * N)`` buffer; the buffer is then summed over programs
(``torch.sum``, a fixed reduction order) and each table entry gathers its ``(t, u)`` pairs
(:func:`bias_grad_from_pairs`). No float atomics anywhere: bitwise reproducible.

Precision. Products and the softmax are float32 for float16/bfloat16/float32 inputs (the
float32 dots in IEEE fp32, not TF32, to match the reference) and float64 for float64 (the
interpreter's tests); P and dS are rounded to the input dtype for their matrix products, as in
FlashAttention. Outputs are rounded once to the input dtype.

Index arithmetic. Per-program bases are int64; per-token offsets are int32 unless a tensor's
element extent exceeds 2**31 (``USE_INT64``).
"""

from __future__ import annotations

import dataclasses
import functools

import torch
import triton
import triton.language as tl

__all__ = [
    "KernelConfig",
    "backward_config",
    "bias_grad_from_pairs",
    "forward_config",
    "shifted_window_attention_backward_triton",
    "shifted_window_attention_forward_triton",
    "token_major_empty",
]

# Sizes change with the image: not specialised (no recompile per size). Strides are, so a
# unit channel stride gives vectorised loads.
#: A tensor whose elements lie further than this from its first one uses int64 token offsets.
_INT32_SAFE_EXTENT = 2**31 - 2**20

_SIZES = ["heads", "H", "W", "Hp", "Wp", "n_win_rows", "n_win_cols", "n_windows", "windows_per_program"]


# --------------------------------------------------------------------------- geometry
@triton.jit
def _window_slots(
    n, n_win_rows, n_win_cols, H, W, Hp, Wp, WINDOW: tl.constexpr, SHIFT: tl.constexpr, BLOCK: tl.constexpr
):
    """The ``BLOCK`` tile slots of window ``n`` (of one image; row-major over the windows).

    Returns, per slot: the token's row ``i`` and column ``j`` in the original ``H x W`` map,
    whether it is a real token (a slot of the window, inside the map) and its two Swin region
    labels (see the module docstring).
    """
    wr = n // n_win_cols
    wc = n % n_win_cols
    t = tl.arange(0, BLOCK)
    r = t // WINDOW
    c = t % WINDOW
    # position (wr*w + r, wc*w + c) of the rolled map holds token ((a + s) mod Hp, (b + s) mod Wp);
    # a + s < Hp + w, so one conditional subtraction is the modulo
    i = wr * WINDOW + r + SHIFT
    i = tl.where(i >= Hp, i - Hp, i)
    j = wc * WINDOW + c + SHIFT
    j = tl.where(j >= Wp, j - Wp, j)
    real = (t < WINDOW * WINDOW) & (i < H) & (j < W)
    # only the last window row (column) is split: its last s rows (columns) came round the roll
    row_region = (wr == n_win_rows - 1) & (r >= WINDOW - SHIFT)
    col_region = (wc == n_win_cols - 1) & (c >= WINDOW - SHIFT)
    return i, j, real, row_region, col_region


@triton.jit
def _bias_tile(bias_ptr, head, WINDOW: tl.constexpr, BLOCK: tl.constexpr, cdt: tl.constexpr):
    """[BLOCK, BLOCK] relative position bias of head ``head``: the table entry of the offset
    (query slot minus key slot) of every pair; 0 outside the window's N x N pairs."""
    t = tl.arange(0, BLOCK)
    r = t // WINDOW
    c = t % WINDOW
    side = 2 * WINDOW - 1
    index = (r[:, None] - r[None, :] + WINDOW - 1) * side + (c[:, None] - c[None, :] + WINDOW - 1)
    inside = (t < WINDOW * WINDOW)[:, None] & (t < WINDOW * WINDOW)[None, :]
    return tl.load(bias_ptr + head * (side * side) + index, mask=inside, other=0.0).to(cdt)


@triton.jit
def _window_probabilities(q, k, bias, scale, row_region, col_region, real, HAS_BIAS: tl.constexpr, PRECISION):
    """Softmax over the allowed keys of each query row of one window tile: [BLOCK, BLOCK] in
    the compute dtype. Rows with no allowed key (slots that are not real tokens) are all 0."""
    scores = tl.dot(q, tl.trans(k), input_precision=PRECISION) * scale
    if HAS_BIAS:
        scores += bias
    allowed = (row_region[:, None] == row_region[None, :]) & (col_region[:, None] == col_region[None, :])
    allowed = allowed & real[None, :]
    scores = tl.where(allowed, scores, float("-inf"))
    row_max = tl.max(scores, axis=1)
    row_max = tl.where(row_max == float("-inf"), 0.0, row_max)  # an empty row: exp(-inf) = 0, no NaN
    p = tl.exp(scores - row_max[:, None])
    row_sum = tl.sum(p, axis=1)
    row_sum = tl.where(row_sum == 0.0, 1.0, row_sum)
    return p / row_sum[:, None]


@triton.jit
def _program_setup(heads, n_windows, windows_per_program, D: tl.constexpr, BLOCK_D: tl.constexpr, IS_F64: tl.constexpr):
    """Head, first and last (exclusive) flattened window of this program, the channel range,
    the compute dtype's 1/sqrt(d) (computed here, so float64 keeps every bit)."""
    pid = tl.program_id(0)
    head = pid % heads
    group = pid // heads
    # int64 bounds: the loop's window index, and every batch offset made from it, is int64
    first = group.to(tl.int64) * windows_per_program
    last = tl.minimum(first + windows_per_program, n_windows)
    ch = tl.arange(0, BLOCK_D)
    if IS_F64:
        scale = 1.0 / tl.sqrt(tl.full([], D, tl.float64))
    else:
        scale = 1.0 / tl.sqrt(tl.full([], D, tl.float32))
    return head, group, first, last, ch, scale


@triton.jit
def _tile_ptrs(ptr, b, head, i, j, ch, s_b, s_h, s_row, s_col, s_ch, USE_INT64: tl.constexpr):
    """[BLOCK, BLOCK_D] pointers to tokens (i, j), channels ``ch`` of image ``b`` and head
    ``head`` (int64 scalars) of a (B, heads, H, W, d) tensor with strides ``s_*``: the int64
    (image, head) base is added to the scalar pointer first, so the per-element offsets stay
    int32 (unless USE_INT64)."""
    if USE_INT64:
        i = i.to(tl.int64)
        j = j.to(tl.int64)
    base = ptr + (b * s_b + head * s_h)
    return base + ((i * s_row + j * s_col)[:, None] + (ch * s_ch)[None, :])


@triton.jit
def _tile_mask(real, ch_ok, D: tl.constexpr, BLOCK_D: tl.constexpr):
    """[BLOCK, BLOCK_D] mask of real tokens' channels. With no channel tail it is constant along
    the channels, which lets the loads and stores of a row vectorise."""
    if D == BLOCK_D:
        return tl.broadcast_to(real[:, None], [real.shape[0], BLOCK_D])
    return real[:, None] & ch_ok[None, :]


# --------------------------------------------------------------------------- forward
@triton.jit(do_not_specialize=_SIZES)
def _swin_attn_fwd_kernel(
    q_ptr,
    k_ptr,
    v_ptr,
    bias_ptr,
    out_ptr,
    sq_b,
    sq_h,
    sq_i,
    sq_j,
    sq_c,
    sk_b,
    sk_h,
    sk_i,
    sk_j,
    sk_c,
    sv_b,
    sv_h,
    sv_i,
    sv_j,
    sv_c,
    so_b,
    so_h,
    so_i,
    so_j,
    so_c,
    heads,
    H,
    W,
    Hp,
    Wp,
    n_win_rows,
    n_win_cols,
    n_windows,
    windows_per_program,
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
        q = tl.load(_tile_ptrs(q_ptr, b, h64, i, j, ch, sq_b, sq_h, sq_i, sq_j, sq_c, USE_INT64), mask=mask, other=0.0)
        k = tl.load(_tile_ptrs(k_ptr, b, h64, i, j, ch, sk_b, sk_h, sk_i, sk_j, sk_c, USE_INT64), mask=mask, other=0.0)
        v = tl.load(_tile_ptrs(v_ptr, b, h64, i, j, ch, sv_b, sv_h, sv_i, sv_j, sv_c, USE_INT64), mask=mask, other=0.0)
        p = _window_probabilities(q, k, bias, scale, row_region, col_region, real, HAS_BIAS, PRECISION)
        out = tl.dot(p.to(v.dtype), v, input_precision=PRECISION)
        o_ptrs = _tile_ptrs(out_ptr, b, h64, i, j, ch, so_b, so_h, so_i, so_j, so_c, USE_INT64)
        tl.store(o_ptrs, out.to(out_ptr.dtype.element_ty), mask=mask)


# --------------------------------------------------------------------------- backward
@triton.jit(do_not_specialize=_SIZES)
def _swin_attn_bwd_kernel(
    q_ptr,
    k_ptr,
    v_ptr,
    bias_ptr,
    do_ptr,
    dq_ptr,
    dk_ptr,
    dv_ptr,
    dbias_ptr,  # (programs // heads, heads, N * N) partial sums of dS, compute dtype
    sq_b,
    sq_h,
    sq_i,
    sq_j,
    sq_c,
    sk_b,
    sk_h,
    sk_i,
    sk_j,
    sk_c,
    sv_b,
    sv_h,
    sv_i,
    sv_j,
    sv_c,
    sdo_b,
    sdo_h,
    sdo_i,
    sdo_j,
    sdo_c,
    sg_b,  # dq, dk and dv share one layout (allocated alike)
    sg_h,
    sg_i,
    sg_j,
    sg_c,
    heads,
    H,
    W,
    Hp,
    Wp,
    n_win_rows,
    n_win_cols,
    n_windows,
    windows_per_program,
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
        q = tl.load(_tile_ptrs(q_ptr, b, h64, i, j, ch, sq_b, sq_h, sq_i, sq_j, sq_c, USE_INT64), mask=mask, other=0.0)
        k = tl.load(_tile_ptrs(k_ptr, b, h64, i, j, ch, sk_b, sk_h, sk_i, sk_j, sk_c, USE_INT64), mask=mask, other=0.0)
        v = tl.load(_tile_ptrs(v_ptr, b, h64, i, j, ch, sv_b, sv_h, sv_i, sv_j, sv_c, USE_INT64), mask=mask, other=0.0)
        # dO of padded query slots is 0 (masked): their rows of dP, and so of dS, vanish
        do_ptrs = _tile_ptrs(do_ptr, b, h64, i, j, ch, sdo_b, sdo_h, sdo_i, sdo_j, sdo_c, USE_INT64)
        do = tl.load(do_ptrs, mask=mask, other=0.0).to(q.dtype)
        p = _window_probabilities(q, k, bias, scale, row_region, col_region, real, HAS_BIAS, PRECISION)
        dv = tl.dot(tl.trans(p.to(q.dtype)), do, input_precision=PRECISION)
        dp = tl.dot(do, tl.trans(v), input_precision=PRECISION)
        # dS = P * (dP - rowsum(P * dP)): the gradient of the scaled, biased scores
        ds = p * (dp - tl.sum(p * dp, axis=1)[:, None])
        dq = tl.dot(ds.to(q.dtype), k, input_precision=PRECISION) * scale
        dk = tl.dot(tl.trans(ds.to(q.dtype)), q, input_precision=PRECISION) * scale
        out_ty = dq_ptr.dtype.element_ty  # dq, dk and dv share one layout (strides sg_*)
        tl.store(
            _tile_ptrs(dq_ptr, b, h64, i, j, ch, sg_b, sg_h, sg_i, sg_j, sg_c, USE_INT64), dq.to(out_ty), mask=mask
        )
        tl.store(
            _tile_ptrs(dk_ptr, b, h64, i, j, ch, sg_b, sg_h, sg_i, sg_j, sg_c, USE_INT64), dk.to(out_ty), mask=mask
        )
        tl.store(
            _tile_ptrs(dv_ptr, b, h64, i, j, ch, sg_b, sg_h, sg_i, sg_j, sg_c, USE_INT64), dv.to(out_ty), mask=mask
        )
        if HAS_BIAS:
            dbias += ds
    if HAS_BIAS:
        # this program's N x N partial sum, compact (t * N + u), into its own slot
        t = tl.arange(0, BLOCK)
        inside = (t < WINDOW * WINDOW)[:, None] & (t < WINDOW * WINDOW)[None, :]
        slot = dbias_ptr + (group.to(tl.int64) * heads + head) * (WINDOW * WINDOW * WINDOW * WINDOW)
        tl.store(slot + t[:, None] * (WINDOW * WINDOW) + t[None, :], dbias, mask=inside)


# --------------------------------------------------------------------------- launchers
@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """One launch's blocking: windows walked by each program, warps, software-pipeline stages."""

    windows_per_program: int = 1
    num_warps: int = 4
    num_stages: int = 2

    def __post_init__(self):
        for name in ("windows_per_program", "num_warps", "num_stages"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"KernelConfig.{name} must be a positive int, got {v!r}")
        if self.num_warps & (self.num_warps - 1):
            raise ValueError(f"KernelConfig.num_warps must be a power of two, got {self.num_warps}")


def _block(window_size: int) -> int:
    return max(16, triton.next_power_of_2(window_size * window_size))


def _warps(block: int, wide: int) -> int:
    """Warps for a tile of ``block`` slots: one per 16 rows of a 16/32-slot tile, ``wide`` (4 or
    8) for 64 slots, 8 for 128."""
    return {16: 1, 32: 2, 64: wide}.get(block, 8)


@functools.lru_cache(maxsize=256)
def forward_config(n_windows: int, heads: int, window_size: int, dtype: torch.dtype) -> KernelConfig:
    """Forward blocking: two windows a program. 16-bit: 4 warps, 2 pipeline stages (the next
    window's q, k, v copied asynchronously; 149 registers for w = 7, d = 32 on sm_90). float32
    (IEEE dots on the FMA units, operands in registers): 8 warps, 1 stage (122 registers; 4
    warps spill)."""
    half = dtype in (torch.float16, torch.bfloat16)
    block = _block(window_size)
    return KernelConfig(windows_per_program=2, num_warps=_warps(block, 4 if half else 8), num_stages=2 if half else 1)


@functools.lru_cache(maxsize=256)
def backward_config(n_windows: int, heads: int, window_size: int, dtype: torch.dtype) -> KernelConfig:
    """Backward blocking: 8 warps (P, dP, dS, the dS sum and three gradient tiles are live: 4
    warps spill), 2 stages for 16-bit inputs, 1 for float32; enough windows a program that the
    bias-gradient buffer (one N x N tile a program) holds about 1024 programs' tiles."""
    half = dtype in (torch.float16, torch.bfloat16)
    per_program = max(1, triton.cdiv(n_windows * heads, 1024))
    block = _block(window_size)
    return KernelConfig(windows_per_program=per_program, num_warps=_warps(block, 8), num_stages=2 if half else 1)


def token_major_empty(
    B: int, heads: int, H: int, W: int, d: int, dtype: torch.dtype, device: torch.device | str
) -> torch.Tensor:
    """An uninitialised (B, heads, H, W, d) tensor laid out as (B, H, W, heads, d) in memory:
    the module's next step, ``permute(0, 2, 3, 1, 4).reshape(B, H, W, heads * d)``, is then a
    view, not a copy (and it is the memory order of the qkv projection q, k, v come from)."""
    return torch.empty(B, H, W, heads, d, dtype=dtype, device=device).permute(0, 3, 1, 2, 4)


def _extent(t: torch.Tensor) -> int:
    """Largest element offset of ``t`` from its first element, plus one."""
    return 1 + sum((n - 1) * s for n, s in zip(t.shape, t.stride()) if n > 0)


def _common_args(q, window_size, shift_size, tensors, config: KernelConfig):
    B, heads, H, W, d = q.shape
    w = window_size
    Hp, Wp = -(-H // w) * w, -(-W // w) * w
    n_windows = B * (Hp // w) * (Wp // w)
    is_f64 = q.dtype == torch.float64
    sizes = (heads, H, W, Hp, Wp, Hp // w, Wp // w, n_windows, config.windows_per_program)
    meta = dict(
        D=d,
        WINDOW=w,
        SHIFT=shift_size,
        BLOCK=_block(w),
        BLOCK_D=max(16, triton.next_power_of_2(d)),
        IS_F64=is_f64,
        USE_INT64=max(_extent(t) for t in tensors) > _INT32_SAFE_EXTENT,
        # float32 dots in true fp32 (Triton's default would be TF32); 16-bit inputs: the default
        PRECISION="ieee" if q.dtype in (torch.float32, torch.float64) else "tf32",
        num_warps=config.num_warps,
        num_stages=config.num_stages,
    )
    groups = triton.cdiv(n_windows, config.windows_per_program)
    return sizes, meta, groups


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
    _swin_attn_fwd_kernel[(groups * heads,)](
        q, k, v, bias, out, *q.stride(), *k.stride(), *v.stride(), *out.stride(), *sizes,
        HAS_BIAS=rel_pos_bias is not None, **meta,
    )  # fmt: skip
    return out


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
    partial = torch.empty(groups if has_bias else 0, heads, N * N, dtype=compute, device=q.device)
    _swin_attn_bwd_kernel[(groups * heads,)](
        q, k, v, bias, grad_out, dq, dk, dv, partial,
        *q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dq.stride(), *sizes,
        HAS_BIAS=has_bias, **meta,
    )  # fmt: skip
    if rel_pos_bias is None:
        return dq, dk, dv, None
    dbias = bias_grad_from_pairs(partial.sum(0), w)  # fixed-order sums: deterministic
    return dq, dk, dv, dbias.to(rel_pos_bias.dtype)


@functools.lru_cache(maxsize=32)
def _pair_tables(window_size: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """For each table entry e (an offset (dr, dc)) and each query slot t of a window: the
    compact index ``t * N + u`` of the pair whose key slot u has offset e from t, and whether
    u is inside the window. Both (E, N)."""
    w = window_size
    N, side = w * w, 2 * w - 1
    e = torch.arange(side * side)
    dr, dc = e // side - (w - 1), e % side - (w - 1)  # (E,) query minus key
    t = torch.arange(N)
    key_r = (t // w)[None, :] - dr[:, None]  # (E, N)
    key_c = (t % w)[None, :] - dc[:, None]
    valid = (key_r >= 0) & (key_r < w) & (key_c >= 0) & (key_c < w)
    index = torch.where(valid, t[None, :] * N + key_r * w + key_c, 0)
    with torch.inference_mode(False):
        return index.to(device), valid.to(device)


def bias_grad_from_pairs(ds_sum: torch.Tensor, window_size: int) -> torch.Tensor:
    """(heads, N*N) summed dS of every (query, key) slot pair → (heads, (2w-1)**2): each table
    entry the sum of its pairs (a gather and a fixed-order sum: deterministic)."""
    index, valid = _pair_tables(window_size, ds_sum.device)
    gathered = ds_sum[:, index]  # (heads, E, N)
    return torch.where(valid, gathered, torch.zeros((), dtype=ds_sum.dtype, device=ds_sum.device)).sum(-1)
