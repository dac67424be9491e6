"""Shared parts of the Triton shifted-window kernels (:mod:`.triton_forward`,
:mod:`.triton_backward`): the semantics, blocking and precision, the jit helpers both kernels
call (window geometry, bias tile, softmax of a window), and the blocking of a launch.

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

The backward and its deterministic bias gradient: :mod:`.triton_backward`.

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

__all__ = ["KernelConfig", "backward_config", "forward_config", "token_major_empty"]

#: A tensor whose elements lie further than this from its first one uses int64 token offsets.
_INT32_SAFE_EXTENT = 2**31 - 2**20

# Sizes change with the image: not specialised (no recompile per size). Strides are, so a
# unit channel stride gives vectorised loads.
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
def _window_probabilities(
    q, k, bias, scale, row_region, col_region, real, HAS_BIAS: tl.constexpr, PRECISION: tl.constexpr
):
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
def _tile_offsets(b, head, i, j, ch, s_b, s_h, s_row, s_col, s_ch, USE_INT64: tl.constexpr):
    """Where the tile of tokens (i, j), channels ``ch`` of image ``b`` and head ``head`` (int64
    scalars) lies in a (B, heads, H, W, d) tensor of strides ``s_*``: the int64 scalar offset of
    the (image, head) and the [BLOCK, BLOCK_D] element offsets from there, int32 unless
    USE_INT64. Add them to the pointer in that order (``ptr + base + offsets``), so only the
    scalar is 64-bit."""
    if USE_INT64:
        i = i.to(tl.int64)
        j = j.to(tl.int64)
    return b * s_b + head * s_h, (i * s_row + j * s_col)[:, None] + (ch * s_ch)[None, :]


@triton.jit
def _tile_mask(real, ch_ok, D: tl.constexpr, BLOCK_D: tl.constexpr):
    """[BLOCK, BLOCK_D] mask of real tokens' channels. With no channel tail it is constant along
    the channels, which lets the loads and stores of a row vectorise."""
    if D == BLOCK_D:
        return tl.broadcast_to(real[:, None], [real.shape[0], BLOCK_D])
    return real[:, None] & ch_ok[None, :]


# --------------------------------------------------------------------------- launch settings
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


def _warps_and_stages(window_size: int, dtype: torch.dtype) -> tuple[int, int]:
    """Warps and pipeline stages of both kernels: 4 and 2 for 16-bit and float32 (whose tile
    products are three-pass TF32 on the tensor cores, :data:`FP32_DOTS`), 8 and 1 for float64
    (IEEE dots on the FMA units, where 4 warps spill). An H100 sweep at Swin-T stage 1, best
    windows per program (benchmarks/RESULTS.md): forward fp32 0.197 ms against 0.440 with 8
    warps, 1 stage; backward bf16 0.198 against 0.305 with 8 warps, 2 stages, fp32 0.696 against
    1.210 with 8 warps, 1 stage."""
    wide, stages = (8, 1) if dtype == torch.float64 else (4, 2)
    return _warps(_block(window_size), wide), stages


@functools.lru_cache(maxsize=256)
def forward_config(n_windows: int, heads: int, window_size: int, dtype: torch.dtype) -> KernelConfig:
    """Forward blocking: two windows a program (the next window's q, k, v copied asynchronously
    with 2 stages; 149 registers for w = 7, d = 32, bf16 on sm_90); warps and stages as
    :func:`_warps_and_stages`."""
    warps, stages = _warps_and_stages(window_size, dtype)
    return KernelConfig(windows_per_program=2, num_warps=warps, num_stages=stages)


@functools.lru_cache(maxsize=256)
def backward_config(n_windows: int, heads: int, window_size: int, dtype: torch.dtype) -> KernelConfig:
    """Backward blocking: enough windows a program that the bias-gradient buffer (one N x N tile
    a program) holds about 1024 programs' tiles; warps and stages as :func:`_warps_and_stages`."""
    per_program = max(1, triton.cdiv(n_windows * heads, 1024))
    warps, stages = _warps_and_stages(window_size, dtype)
    return KernelConfig(windows_per_program=per_program, num_warps=warps, num_stages=stages)


def token_major_empty(
    B: int, heads: int, H: int, W: int, d: int, dtype: torch.dtype, device: torch.device | str
) -> torch.Tensor:
    """An uninitialised (B, heads, H, W, d) tensor laid out as (B, H, W, heads, d) in memory:
    the module's next step, ``permute(0, 2, 3, 1, 4).reshape(B, H, W, heads * d)``, is then a
    view, not a copy (and it is the memory order of the qkv projection q, k, v come from)."""
    return torch.empty(B, H, W, heads, d, dtype=dtype, device=device).permute(0, 3, 1, 2, 4)


#: How float32 inputs' tile products run. ``"tf32x3"``: on the tensor cores, each operand split
#: into a TF32 high and low part and three products summed (hi*hi + hi*lo + lo*hi), close to
#: float32 accuracy (GPU tests: relative error within 1e-5 of float64); ``"ieee"``: true float32
#: on the FMA units (what PyTorch's matmul does with TF32 off), slower. Triton's plain default
#: would be single-pass TF32 (10-bit mantissa), which float32 callers do not expect. float64
#: always runs IEEE; 16-bit inputs use the tensor cores directly. The interpreter ignores it.
FP32_DOTS = "tf32x3"


def _extent(t: torch.Tensor) -> int:
    """Largest element offset of ``t`` from its first element, plus one."""
    return 1 + sum((n - 1) * s for n, s in zip(t.shape, t.stride()) if n > 0)


def _needs_int64(tensors) -> bool:
    """Whether any tensor's elements lie further than ``_INT32_SAFE_EXTENT`` from its first one.
    A storage no larger than that bounds every view of it, so the exact extent is only computed
    for tensors on a larger storage (one cheap call each on the common path)."""
    return any(
        t.untyped_storage().nbytes() > _INT32_SAFE_EXTENT * t.element_size() and _extent(t) > _INT32_SAFE_EXTENT
        for t in tensors
    )


@functools.lru_cache(maxsize=512)
def _launch_args(shape, dtype, window_size, shift_size, config: KernelConfig, use_int64: bool, fp32_dots: str):
    """(sizes, constexprs and launch options, programs per head) of one launch: a function of
    its arguments only, so computed once per such signature."""
    B, heads, H, W, d = shape
    w = window_size
    Hp, Wp = -(-H // w) * w, -(-W // w) * w
    n_windows = B * (Hp // w) * (Wp // w)
    is_f64 = dtype == torch.float64
    sizes = (heads, H, W, Hp, Wp, Hp // w, Wp // w, n_windows, config.windows_per_program)
    meta = dict(
        D=d,
        WINDOW=w,
        SHIFT=shift_size,
        BLOCK=_block(w),
        BLOCK_D=max(16, triton.next_power_of_2(d)),
        IS_F64=is_f64,
        USE_INT64=use_int64,
        PRECISION="ieee" if is_f64 else fp32_dots if dtype == torch.float32 else "tf32",
        num_warps=config.num_warps,
        num_stages=config.num_stages,
    )
    groups = -(-n_windows // config.windows_per_program)
    return sizes, meta, groups


def _common_args(q, window_size, shift_size, tensors, config: KernelConfig):
    """:func:`_launch_args` of ``q``'s shape and dtype; ``tensors`` decide int64 offsets. The
    returned ``meta`` is shared between calls: read it, never change it."""
    key = (tuple(q.shape), q.dtype, window_size, shift_size, config, _needs_int64(tensors), FP32_DOTS)
    return _launch_args(*key)
