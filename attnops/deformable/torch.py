"""Fast multi-scale deformable attention in plain PyTorch (implementation ``"torch"``).

Bilinear sampling of P points at L levels is a sparse matrix product: every output row
``(b, q, m)`` is a weighted sum of ``4 * L * P`` rows of a value table. So the forward is
one ``embedding_bag`` (a gather-and-weighted-sum that never materialises the gathered
rows), and the backward is

* d(loss)/d(corner weight) = <grad_out row, value row>: ``torch.sparse.sampled_addmm``,
  one dot product per (row, corner), again without materialising the rows;
* d(loss)/d(value), the transposed product: the points are grouped by the table row of
  their top-left corner with one stable sort (so the sums run in a fixed order: the
  result is deterministic) and each corner's weighted gradient rows are summed by one
  more ``embedding_bag``, then shifted onto that corner's rows;
* the chain rule to locations and attention weights: a few elementwise ops.

The value table is zero-padded by two pixels around every level and a sampling location is
clamped into the padded grid, so every corner index is valid without bounds masks: a corner
outside the image reads a zero row, as ``grid_sample``'s zero padding does, and a point
entirely outside (a ±inf location included) reads only zero rows, so its gradients are zero
too. A NaN location gives NaN (the rule of :func:`~.functional.ms_deform_attn`).

Nothing of size ``B*Q*M*L*P*4*D`` is ever held: the largest tensors are the
``B*Q*M*L*P*4`` corner weights and the ``B*Q*M*L*P`` top-left rows (held by the backward
only, which recomputes the corners from the locations: the forward keeps nothing) and the
``(rows, D)`` tables. The index arithmetic runs in pieces of about 2**21 corners, so its
temporaries stay small enough to be reused rather than page-faulted in anew.

What bounds the backward (torch.profiler, ycbv-enc, 2 threads, AMD EPYC): the primitives it is
built on, the transposed product's four ``embedding_bag`` (a quarter), its gathers of the
sorted corner weights (an eighth) and sort of B*Q*M*L*P keys (6%), ``sampled_addmm`` (one
vectorised dot and its horizontal sum per corner: a sixth), and the elementwise arithmetic of
the corners, computed in the forward and again here, and of the point gradients (a fifth).
Each streams its operands once; going further would take a compiled kernel that fuses them.

Precision: float32 and float64 are computed in their own dtype. float16 and bfloat16 are
computed in float32 (the table is upcast, a copy the size of ``value``) and rounded once at
the end, so they are *more* accurate than the reference's half-precision ``grid_sample``.
Locations or weights in a wider dtype than ``value`` widen the computation the same way.

On the CPU the two functions :func:`ms_deform_attn_torch_forward` and
:func:`ms_deform_attn_torch_backward` are the kernels of the ``attnops::ms_deform_attn`` op and
its backward (:mod:`.op`): ``torch.compile(fullgraph=True)`` traces one op, ``FlopCounterMode``
counts its formula. The kernels read the spatial shapes as Python ints from the CPU tensor (to
pad the table). On CUDA the same functions are the kernels of ``attnops::ms_deform_attn_torch``
and its backward (the main op's CUDA kernels are Triton's), compiled and counted the same way
(a ``spatial_shapes`` CUDA tensor is read back once per call, a sync: pass a list of (H, W)
pairs to avoid it).
Indices are int32 while the padded table's rows and the B*Q*M*L*P*4 corners stay below
2**31, else int64. Double backward is not supported (the backward is written by hand).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F

from ..registry import implementation
from .inputs import SpatialShapes, shapes_on_device, to_device_without_sync

__all__ = ["TOLERANCES", "ms_deform_attn_torch", "ms_deform_attn_torch_backward", "ms_deform_attn_torch_forward"]

#: (atol, rtol) against the float64 reference, per dtype of ``value``; used by the tests.
TOLERANCES = {
    torch.float64: (1e-10, 1e-8),
    torch.float32: (2e-5, 1e-4),
    torch.float16: (2e-3, 2e-2),  # computed in float32, one rounding to float16 at the end
    torch.bfloat16: (1e-2, 2e-2),  # computed in float32, one rounding to bfloat16 at the end
}

_PAD = 2  # zero pixels around every level: a clamped location's corners are all padding
_INT32_LIMIT = 2**31 - 1  # past this many rows or corners, indices are int64
_CHUNK_ENTRIES = 2**21  # corners per piece of the index arithmetic: temporaries of ~8 MB


@dataclasses.dataclass(frozen=True)
class _Geometry:
    """Index arithmetic for one (levels, B, M, P, device, dtype): small constant tensors."""

    rows: int  # rows of the padded table, B * M * sum((H+4) * (W+4))
    index_dtype: torch.dtype  # int32 where it fits
    scale: torch.Tensor  # (L*P, 2) (W, H) per point: location -> pixel
    shift: torch.Tensor  # (L*P, 2) 1.5: pixel centre i sits at padded coordinate i + 2.5
    lower: torch.Tensor  # (L*P, 2) zeros, the smallest padded coordinate
    upper: torch.Tensor  # (L*P, 2) the largest, (W+2, H+2)
    row_stride: torch.Tensor  # (L*P,) padded width W+4: one step in y
    base: torch.Tensor  # (B, 1, M, L*P) table row of padded pixel (0, 0) per (b, m, level)
    corner: torch.Tensor  # (4, L*P) row offsets of the corners (y0x0, y0x1, y1x0, y1x1)
    level_starts: tuple[int, ...]  # first padded row of each level inside one (b, m) block
    level_sizes: tuple[int, ...]  # padded rows of each level, (H+4) * (W+4)
    corner_shifts: tuple[tuple[int, ...], ...]  # [c][level] = corner[c] of that level


@functools.lru_cache(maxsize=64)
def _geometry(
    shapes: tuple[tuple[int, int], ...],
    B: int,
    M: int,
    P: int,
    device: torch.device,
    dtype: torch.dtype,
    entries: int,
) -> _Geometry:
    """``entries``: number of (output row, corner) pairs; int32 indices need it < 2**31."""
    padded = [(h + 2 * _PAD, w + 2 * _PAD) for h, w in shapes]
    sizes = [hp * wp for hp, wp in padded]
    level_starts = tuple(sum(sizes[:i]) for i in range(len(sizes)))
    per_block = sum(sizes)
    rows = B * M * per_block
    index_dtype = torch.int32 if max(rows, entries) < _INT32_LIMIT else torch.int64

    def per_point(values: Sequence[float], dt: torch.dtype) -> torch.Tensor:
        # one value per level, repeated for each of the P points of that level -> (L*P,)
        return torch.tensor(values, dtype=dt).repeat_interleave(P)

    wh = [[w for _, w in shapes], [h for h, _ in shapes]]
    scale = torch.stack([per_point(v, dtype) for v in wh], dim=-1)
    upper = scale + _PAD
    wp = per_point([wp for _, wp in padded], index_dtype)
    block = torch.arange(B * M, dtype=torch.int64).view(B, 1, M, 1) * per_block
    base = (block + per_point(list(level_starts), torch.int64)).to(index_dtype)
    corner = torch.stack([torch.zeros_like(wp), torch.ones_like(wp), wp, wp + 1])

    def to(t: torch.Tensor) -> torch.Tensor:
        return to_device_without_sync(t, device)

    return _Geometry(
        rows=rows,
        index_dtype=index_dtype,
        scale=to(scale),
        shift=to(torch.full_like(scale, _PAD - 0.5)),
        lower=to(torch.zeros_like(scale)),
        upper=to(upper),
        row_stride=to(wp),
        base=to(base),
        corner=to(corner),
        level_starts=level_starts,
        level_sizes=tuple(sizes),
        corner_shifts=tuple(tuple(int(o) for o in corner[c, ::P]) for c in range(4)),
    )


def _level_views(table: torch.Tensor, shapes, geo: _Geometry, B: int, M: int):
    """Per level, the (B, M, H, W, D) view of the data pixels inside the padded table."""
    D = table.shape[-1]
    per_block = geo.rows // (B * M)
    blocks = table.view(B, M, per_block, D)
    for (h, w), start in zip(shapes, geo.level_starts):
        hp, wp = h + 2 * _PAD, w + 2 * _PAD
        grid = blocks[:, :, start : start + hp * wp].view(B, M, hp, wp, D)
        yield grid[:, :, _PAD : _PAD + h, _PAD : _PAD + w]


def _pad_value(value: torch.Tensor, shapes, geo: _Geometry) -> torch.Tensor:
    """(B, S, M, D) -> zero-padded table (rows, D), rows ordered (b, m, level, y, x)."""
    B, S, M, D = value.shape
    table = value.new_zeros(geo.rows, D)
    start = 0
    for (h, w), inside in zip(shapes, _level_views(table, shapes, geo, B, M)):
        inside.copy_(value[:, start : start + h * w].view(B, h, w, M, D).permute(0, 3, 1, 2, 4))
        start += h * w
    return table


def _unpad_grad(grad_table: torch.Tensor, shapes, geo: _Geometry, B: int, S: int, M: int):
    """Inverse of :func:`_pad_value` for gradients: (rows, D) -> (B, S, M, D)."""
    D = grad_table.shape[-1]
    grad = grad_table.new_empty(B, S, M, D)
    start = 0
    for (h, w), inside in zip(shapes, _level_views(grad_table, shapes, geo, B, M)):
        grad[:, start : start + h * w].view(B, h, w, M, D).copy_(inside.permute(0, 2, 3, 1, 4))
        start += h * w
    return grad


@dataclasses.dataclass
class _Corners:
    """Corner rows and weights of n = (batches x queries x M) output rows' points."""

    idx00: torch.Tensor  # (n, L*P) table row of each point's top-left corner
    frac: torch.Tensor  # (n, L*P, 2) (fx, fy), the point's position inside its pixel cell
    idx: torch.Tensor  # (n, 4, L*P) rows of the corners (y0x0, y0x1, y1x0, y1x1)
    cw: torch.Tensor  # (n, 4, L*P) their weights, bilinear x attention

    @classmethod
    def empty(cls, n: int, LP: int, geo: _Geometry, dtype: torch.dtype, device: torch.device):
        ints: dict[str, Any] = dict(dtype=geo.index_dtype, device=device)
        floats: dict[str, Any] = dict(dtype=dtype, device=device)
        return cls(
            torch.empty(n, LP, **ints),
            torch.empty(n, LP, 2, **floats),
            torch.empty(n, 4, LP, **ints),
            torch.empty(n, 4, LP, **floats),
        )


def _corners(locations: torch.Tensor, weights: torch.Tensor, base: torch.Tensor, geo: _Geometry, out: _Corners) -> None:
    """Fill ``out`` with the corners of every sampling point.

    Args:
        locations: (b, q, M, L*P, 2) sampling locations, in the compute dtype.
        weights: (b, q, M, L*P) attention weights.
        base: (b, 1, M, L*P) table row of padded pixel (0, 0) per (batch, head, level).
        out: n = b*q*M rows to write.
    """
    n, LP = out.idx00.shape
    # Padded pixel coordinate x * W + 1.5: pixel i's centre sits at i + 0.5 + _PAD.
    pix = torch.addcmul(geo.shift, locations.reshape(n, LP, 2), geo.scale, out=out.frac)
    pix.clamp_(geo.lower, geo.upper)  # keeps NaN, as grid_sample does
    cell = pix.floor()
    frac = pix.sub_(cell)  # NaN for a NaN location, so the output is NaN there
    corner0 = cell.nan_to_num_(0.0).to(geo.index_dtype)  # ... but the row must be valid
    idx00 = out.idx00.view(weights.shape)
    torch.addcmul(base, corner0[..., 1].view(weights.shape), geo.row_stride, out=idx00)
    out.idx00.add_(corner0[..., 0])
    torch.add(out.idx00.unsqueeze(1), geo.corner, out=out.idx)
    weights = weights.reshape(n, LP)
    fx, fy = frac[..., 0], frac[..., 1]
    weight_y1 = weights * fy
    wy = (weights - weight_y1, weight_y1)  # attention x bilinear weight in y
    wx = (1.0 - fx, fx)
    cw = out.cw.view(n, 2, 2, LP)
    for cy in range(2):
        for cx in range(2):
            torch.mul(wy[cy], wx[cx], out=cw[:, cy, cx])


def _chunks(B: int, Q: int, M: int, LP: int):
    """(batch slice, query slice) pieces of about _CHUNK_ENTRIES corners each.

    The elementwise index arithmetic then runs on bounded temporaries (at P=16, whole-size
    ones cost a quarter of the forward in page faults); a piece splits a batch element
    only when it has more queries than fit in one piece.
    """
    queries = max(1, _CHUNK_ENTRIES // (M * 4 * LP))
    if B == 0 or Q == 0:
        return
    if Q >= queries:
        for b in range(B):
            for q in range(0, Q, queries):
                yield slice(b, b + 1), slice(q, min(Q, q + queries))
    else:
        batches = queries // Q
        for b in range(0, B, batches):
            yield slice(b, min(B, b + batches)), slice(0, Q)


def _piece_rows(B: int, Q: int, M: int, LP: int):
    """Output rows of each piece of :func:`_chunks`."""
    return ((bs.stop - bs.start) * (qs.stop - qs.start) * M for bs, qs in _chunks(B, Q, M, LP))


def _corner_dots(grad_rows: torch.Tensor, table: torch.Tensor, idx: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """<grad_rows[i], table[idx[i, k]]> for every (i, k), as an (n, K) tensor, not (n, K, D).

    ``out``: ``n * K`` zeros the dots are written into:
    ``sampled_addmm`` into its own pattern skips the copy of the pattern's indices and values
    it makes otherwise (a third of its time at the ycbv-enc shape).
    """
    n, K = idx.shape
    crow = torch.arange(0, n * K + 1, K, dtype=idx.dtype, device=idx.device)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": the pattern is ours
        warnings.simplefilter("ignore", UserWarning)
        pattern = torch.sparse_csr_tensor(crow, idx.reshape(-1), out, size=(n, table.shape[0]), check_invariants=False)
        # beta=0 still multiplies out's old values by 0: they must be zeros, never inf or NaN
        torch.sparse.sampled_addmm(pattern, grad_rows, table.t(), beta=0.0, out=pattern)
    return out.view(n, K)


def _transposed_product(
    grad_rows: torch.Tensor, idx00: torch.Tensor, corner_weights: torch.Tensor, geo: _Geometry
) -> torch.Tensor:
    """grad_table[r] = sum over (i, k) with idx[i, k] == r of cw[i, k] * grad_rows[i].

    ``idx00``: (n, L*P) top-left rows; ``corner_weights``: (4, n * L*P), corner-major.
    The points are grouped by their top-left row with one stable sort (the sums then run
    in a fixed order: deterministic). One ``embedding_bag`` per corner sums, for every
    top-left row k, the weighted gradient rows of its points; corner c of a point at k is
    row k + offset_c, offset_c constant within a level, so each corner's sums are added to
    the table shifted by its offset, level by level.
    """
    n, LP = idx00.shape
    keys = idx00.view(-1)
    _, order = torch.sort(keys, stable=True)
    # output row (b, q, m) of each sorted point: its position in (n, L*P) divided by L*P; in
    # the index dtype, as the offsets (int32 embedding_bag indices are a third faster)
    source = torch.div(order.to(idx00.dtype), LP, rounding_mode="floor")
    # offsets[k] = number of points with top-left row < k: where bag k starts (no sync on CUDA)
    counts = torch.zeros(geo.rows + 1, dtype=idx00.dtype, device=idx00.device)
    counts[1:].index_add_(0, keys, torch.ones(1, dtype=idx00.dtype, device=idx00.device).expand_as(keys))
    offsets = counts.cumsum(0, dtype=idx00.dtype)[:-1]
    B, _, M, _ = geo.base.shape
    grad_table = None
    for c in range(4):
        # one 1-D gather per corner: one index_select along dim 1 of the whole (4, n * L*P)
        # took 20 ms against 4 x 2.6 ms (torch.profiler, ycbv-enc, 2 threads)
        weights_c = corner_weights[c].index_select(0, order)
        sums = F.embedding_bag(source, grad_rows, offsets, mode="sum", per_sample_weights=weights_c)
        if grad_table is None:  # corner 0 is the top-left one itself
            grad_table = sums
            continue
        table_blocks = grad_table.view(B * M, -1, grad_rows.shape[1])
        sums_blocks = sums.view_as(table_blocks)
        for start, size, shift in zip(geo.level_starts, geo.level_sizes, geo.corner_shifts[c]):
            # a top-left row's corner stays inside its level, so nothing shifts out
            table_blocks[:, start + shift : start + size] += sums_blocks[:, start : start + size - shift]
    assert grad_table is not None  # set by corner 0
    return grad_table


def _compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    dtype = functools.reduce(torch.promote_types, dtypes)
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _setup(value, shapes, sampling_locations, attention_weights):
    """Compute dtype, geometry, padded table and the (b, q, m, point) views of the inputs."""
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    dtype = _compute_dtype(value.dtype, sampling_locations.dtype, attention_weights.dtype)
    n, LP = B * Q * M, L * P
    wide = n * 4 * LP >= _INT32_LIMIT  # all the geometry cache needs to know
    geo = _geometry(shapes, B, M, P, value.device, dtype, _INT32_LIMIT if wide else 0)
    table = _pad_value(value.to(dtype), shapes, geo)
    locations = sampling_locations.to(dtype).reshape(B, Q, M, LP, 2)
    weights = attention_weights.to(dtype).reshape(B, Q, M, LP)
    return dtype, geo, table, locations, weights


def _is_empty(value: torch.Tensor, sampling_locations: torch.Tensor) -> bool:
    # B, M or D is 0, no queries or no points: nothing to sample (the padded table would cost)
    return value.numel() == 0 or sampling_locations.numel() == 0


def ms_deform_attn_torch_forward(
    value: torch.Tensor,
    shapes: tuple[tuple[int, int], ...],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """The forward: ``(B, Q, M * D)`` in ``value``'s dtype (the op's CPU kernel; no autograd).

    The corners live one cache-sized piece at a time: nothing is kept for the backward,
    which recomputes them (:func:`ms_deform_attn_torch_backward`).
    """
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    if _is_empty(value, sampling_locations):
        return value.new_zeros(B, Q, M * D)
    dtype, geo, table, locations, weights = _setup(value, shapes, sampling_locations, attention_weights)
    LP = L * P
    out = table.new_empty(B, Q, M, D)
    # one piece's scratch, reused by every piece (fresh memory would be page-faulted in anew)
    scratch = _Corners.empty(max(_piece_rows(B, Q, M, LP)), LP, geo, dtype, value.device)
    for bs, qs in _chunks(B, Q, M, LP):
        rows = (bs.stop - bs.start) * (qs.stop - qs.start) * M
        piece = _Corners(scratch.idx00[:rows], scratch.frac[:rows], scratch.idx[:rows], scratch.cw[:rows])
        _corners(locations[bs, qs], weights[bs, qs], geo.base[bs], geo, piece)
        out[bs, qs] = F.embedding_bag(
            piece.idx.view(rows, 4 * LP), table, per_sample_weights=piece.cw.view(rows, 4 * LP), mode="sum"
        ).view(-1, qs.stop - qs.start, M, D)
    return out.view(B, Q, M * D).to(value.dtype)


def ms_deform_attn_torch_backward(
    grad_output: torch.Tensor,
    value: torch.Tensor,
    shapes: tuple[tuple[int, int], ...],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    needs: tuple[bool, bool, bool] = (True, True, True),
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """Gradients of value, sampling locations and attention weights (the op's CPU backward).

    The corners are recomputed from the locations, piece by piece, and each piece's point
    gradients are taken while its corners are in cache; every point's top-left row
    (``B*Q*M*L*P``) and corner weights (``4 * B*Q*M*L*P``) are kept for the transposed product
    that gives grad_value.
    ``needs``: which of the three to compute (None for the others).
    """
    need_value, need_loc, need_weight = needs
    B, S, M, D = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    if _is_empty(value, sampling_locations):
        zeros = (torch.zeros_like(t) for t in (value, sampling_locations, attention_weights))
        return tuple(z if need else None for z, need in zip(zeros, needs))  # type: ignore[return-value]
    dtype, geo, table, locations, weights = _setup(value, shapes, sampling_locations, attention_weights)
    n, LP = B * Q * M, L * P
    grad_rows = grad_output.reshape(n, D).to(dtype).contiguous()
    ints: dict[str, Any] = dict(dtype=geo.index_dtype, device=value.device)
    # kept for the transposed product: top-left rows and corner-major corner weights
    idx00 = torch.empty(n, LP, **ints) if need_value else None
    corner_weights = table.new_empty(4, n, LP) if need_value else None
    point_grads = need_loc or need_weight
    grad_pix = table.new_empty(n, LP, 2) if point_grads else None  # d loss / d (fx, fy), per point
    grad_weight = table.new_empty(n, LP) if point_grads else None
    flat_weights = weights.view(n, LP)
    # one piece's scratch, reused by every piece (fresh memory would be page-faulted in anew)
    rows = max(_piece_rows(B, Q, M, LP))
    scratch = _Corners.empty(rows, LP, geo, dtype, value.device)
    dots = table.new_empty(rows * 4 * LP) if point_grads else None
    for bs, qs in _chunks(B, Q, M, LP):
        first = (bs.start * Q + qs.start) * M
        r = slice(first, first + (bs.stop - bs.start) * (qs.stop - qs.start) * M)
        k = r.stop - r.start
        piece = _Corners(
            idx00[r] if idx00 is not None else scratch.idx00[:k],
            scratch.frac[:k],
            scratch.idx[:k],
            # (k, 4, L*P) view of the corner-major buffer: the corners are written in place
            corner_weights[:, r].transpose(0, 1) if corner_weights is not None else scratch.cw[:k],
        )
        _corners(locations[bs, qs], weights[bs, qs], geo.base[bs], geo, piece)
        if grad_pix is not None and grad_weight is not None and dots is not None:
            # zeroed for every piece: sampled_addmm's beta=0 still multiplies the old values, and an
            # inf dot of one piece (an inf in value) would make 0 * inf = NaN dots in the next
            d = _corner_dots(grad_rows[r], table, piece.idx.view(k, 4 * LP), dots[: k * 4 * LP].zero_())
            _point_grads(d, piece.frac, flat_weights[r], grad_pix[r], grad_weight[r])
    grad_value = grad_loc = grad_attn = None
    if idx00 is not None and corner_weights is not None:
        grad_table = _transposed_product(grad_rows, idx00, corner_weights.view(4, n * LP), geo)
        grad_value = _unpad_grad(grad_table, shapes, geo, B, S, M).to(value.dtype)
    if grad_pix is not None and grad_weight is not None:
        # pix = location * (W, H) + const, so d pix / d location = (W, H)
        grad_loc = grad_pix.mul_(geo.scale).view(B, Q, M, L, P, 2).to(sampling_locations.dtype) if need_loc else None
        grad_attn = grad_weight.view(B, Q, M, L, P).to(attention_weights.dtype) if need_weight else None
    return grad_value, grad_loc, grad_attn


def _point_grads(d, frac, weights, grad_pix, grad_weight) -> None:
    """d loss / d (fx, fy) and d loss / d attention weight of n output rows' points.

    Args:
        d: (n, 4 * L*P) corner dots <grad_out row, value at corner (cy, cx)>;
        frac: (n, L*P, 2); weights: (n, L*P). Writes grad_pix (n, L*P, 2) and grad_weight (n, L*P).
    """
    n, LP = weights.shape
    d = d.view(n, 2, 2, LP)
    fx, fy = frac[..., 0], frac[..., 1]
    dx = d[:, :, 1] - d[:, :, 0]  # (n, 2, LP) x-difference in rows y0 and y1
    along_x = torch.addcmul(d[:, :, 0], fx.unsqueeze(1), dx)  # interpolated in x
    dy = along_x[:, 1] - along_x[:, 0]
    torch.addcmul(along_x[:, 0], fy, dy, out=grad_weight)
    torch.addcmul(dx[:, 0], fy, dx[:, 1] - dx[:, 0], out=grad_pix[..., 0]).mul_(weights)
    torch.mul(dy, weights, out=grad_pix[..., 1])


@implementation(
    "deformable",
    "torch",
    priority={"cpu": 10, "cuda": 5},
    tolerances=TOLERANCES,
    description="embedding_bag gather-sum, hand-written sort-based backward; fp16/bf16 computed in fp32",
)
def ms_deform_attn_torch(
    value: torch.Tensor,
    spatial_shapes: SpatialShapes,
    level_start_index: torch.Tensor | None,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Multi-scale deformable attention via ``embedding_bag``; same contract as the reference.

    CPU tensors run the ``attnops::ms_deform_attn`` op (whose CPU kernels are
    :func:`ms_deform_attn_torch_forward` and :func:`ms_deform_attn_torch_backward`), other
    devices the ``attnops::ms_deform_attn_torch`` op with the same two kernels (that op's CUDA
    kernels being the Triton ones), so on every device ``torch.compile`` sees one op and
    ``FlopCounterMode`` counts its formula. On an accelerator, shapes given as a device tensor
    are read back to the host by the kernels (a sync; a list is not).

    Args:
        value: ``(B, S, M, D)``.
        spatial_shapes: ``(L, 2)`` integer tensor or list of (H, W) per level.
        level_start_index: ``(L,)``; unused, the offsets follow from ``spatial_shapes``.
        sampling_locations: ``(B, Q, M, L, P, 2)``, (x, y) in [0, 1].
        attention_weights: ``(B, Q, M, L, P)``.

    Returns:
        ``(B, Q, M * D)`` in ``value``'s dtype.
    """
    if value.device.type == "cpu":
        shapes = shapes_on_device(spatial_shapes, value.device)
        return torch.ops.attnops.ms_deform_attn(value, shapes, sampling_locations, attention_weights, "torch", True)
    # The op above runs the Triton kernels on CUDA: these kernels have an op of their own there.
    # List shapes travel as a (cached) CPU tensor, which the kernels read without a sync.
    shapes = spatial_shapes if isinstance(spatial_shapes, torch.Tensor) else shapes_on_device(spatial_shapes, _CPU)
    return torch.ops.attnops.ms_deform_attn_torch(value, shapes, sampling_locations, attention_weights)


_CPU = torch.device("cpu")
