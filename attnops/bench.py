"""``attnops bench``: every operator family × implementation × dtype on one device, at named
shapes, side by side with the reference.

For each row: FLOPs of one call, median time (warm-up, then the median of many synchronised
runs: :mod:`attnops.timing`), achieved GFLOP/s, speed-up over the ``reference``
implementation measured in the same process, peak memory, and the largest absolute
difference from the reference's output (a guard: a fast wrong kernel shows up here).
Combinations an implementation does not support are listed with its own reasons
(``Implementation.not_supported_reasons``), not silently dropped.

**FLOPs** are ``2 × multiply-adds`` of the matrix products, as ``torch.utils.flop_counter``
counts them (softmax, masking, normalisation and elementwise work are not counted):

* dense families (global, shifted window, early fusion): counted by ``FlopCounterMode`` over
  the call itself (:func:`count_flops`). PyTorch has no FLOP formula for the CPU flash
  kernel of ``scaled_dot_product_attention`` (it counts 0); :func:`count_flops` adds the
  standard SDPA formula for it, so the CPU and CUDA counts agree.
* deformable: the op-level formula of :mod:`attnops.flops` (the same for every
  implementation; the sampling is gathers and ``grid_sample``, which ``FlopCounterMode`` does
  not count). The count ``FlopCounterMode`` itself sees is kept in ``--json`` output.

Named shapes (:data:`SHAPES`) follow the paper's YCB-V setting (640×480 images, d_model 256 =
8 heads × 32): ``small`` (every family, seconds on a laptop), ``ycbv`` (every family) and, for
deformable, ``ycbv-enc`` (= ``ycbv``), ``coco-enc`` and ``dec``. The batch depends on the
device (a CPU runs one image, a GPU a batch), and is printed with every row.

    attnops bench --shape small
    attnops bench --shape ycbv --device cuda --dtype bfloat16 --dtype float32 --backward
    attnops bench --shape ycbv-enc --family deformable --threads 8 --json out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from .registry import Registry, registry
from .timing import Timing, environment, gflops_per_second, measure

__all__ = [
    "SHAPES",
    "BenchRow",
    "ShapeSpec",
    "count_flops",
    "flop_counter",
    "format_table",
    "make_case",
    "run_bench",
    "shape_names",
]

# ----------------------------------------------------------------------------- FLOP counting



def flop_counter(**kwargs: Any) -> torch.utils.flop_counter.FlopCounterMode:
    """A ``FlopCounterMode`` (``display=False``); SDPA's CPU kernels are counted through the
    formulas :mod:`attnops.flops` registers when ``attnops`` is imported."""
    from torch.utils.flop_counter import FlopCounterMode

    kwargs.setdefault("display", False)
    return FlopCounterMode(**kwargs)


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one ``fn()`` call (2 × multiply-adds of matmuls, convolutions, attention and
    custom ops with a registered formula), counted by :func:`flop_counter`."""
    with flop_counter() as counter:
        fn()
    return int(counter.get_total_flops())


# ----------------------------------------------------------------------------- named shapes


@dataclasses.dataclass(frozen=True)
class ShapeSpec:
    """One named benchmark shape of one family.

    Attributes:
        family: operator family.
        name: shape name (``"small"``, ``"ycbv"``, ...).
        params: family-specific sizes (see :func:`make_case`).
        batch: ``{device type: batch size}``; ``"default"`` for other devices.
        description: one line saying where the shape comes from.
    """

    family: str
    name: str
    params: Mapping[str, Any]
    batch: Mapping[str, int]
    description: str = ""

    def batch_for(self, device: str) -> int:
        return int(self.batch.get(device, self.batch.get("default", 1)))


YCBV_LEVELS = ((60, 80), (30, 40), (15, 20), (8, 10))  # 640x480 at strides 8, 16, 32, 64
_COCO_LEVELS = ((100, 167), (50, 84), (25, 42), (13, 21))  # ~800x1333 at strides 8..64
_CPU1_GPU8 = {"cpu": 1, "cuda": 8, "default": 1}

SHAPES: dict[str, dict[str, ShapeSpec]] = {
    "global": {
        "small": ShapeSpec("global", "small", dict(heads=4, Nq=100, Nk=100, d=16), {"default": 2},
                           "100 tokens, 4 heads x 16"),
        "ycbv": ShapeSpec("global", "ycbv", dict(heads=8, Nq=1200, Nk=1200, d=32), _CPU1_GPU8,
                          "encoder self-attention over 640x480 at stride 16 (40x30 tokens), 8 heads x 32"),
        "dec": ShapeSpec("global", "dec", dict(heads=8, Nq=60, Nk=1200, d=32), {"default": 8},
                         "decoder cross-attention: 60 queries over the stride-16 YCB-V memory"),
    },
    "shifted_window": {
        "small": ShapeSpec("shifted_window", "small", dict(heads=4, H=14, W=14, d=16, window=7, shift=3),
                           {"default": 2}, "14x14 map, window 7, shift 3, 4 heads x 16"),
        "ycbv": ShapeSpec("shifted_window", "ycbv", dict(heads=8, H=60, W=80, d=32, window=7, shift=3),
                          _CPU1_GPU8, "640x480 at stride 8 (80x60 tokens), window 7, shift 3, 8 heads x 32"),
    },
    "early_fusion": {
        "small": ShapeSpec("early_fusion", "small", dict(heads=4, Np=100, No=10, d=16), {"default": 2},
                           "10 object queries over 100 patches + themselves, 4 heads x 16"),
        "ycbv": ShapeSpec("early_fusion", "ycbv", dict(heads=8, Np=1200, No=60, d=32), _CPU1_GPU8,
                          "60 object queries over 1200 stride-16 patches + themselves, 8 heads x 32"),
    },
    "deformable": {
        "small": ShapeSpec("deformable", "small", dict(levels=((8, 8), (4, 4)), Q=None, heads=4, d=16, points=4),
                           {"default": 2}, "2 levels (8x8, 4x4), S=Q=80, 4 heads x 16, 4 points"),
        "ycbv": ShapeSpec("deformable", "ycbv", dict(levels=YCBV_LEVELS, Q=None, heads=8, d=32, points=4),
                          _CPU1_GPU8, "= ycbv-enc"),
        "ycbv-enc": ShapeSpec("deformable", "ycbv-enc", dict(levels=YCBV_LEVELS, Q=None, heads=8, d=32, points=4),
                              _CPU1_GPU8, "YCB-V encoder: 640x480 at strides 8-64, S=Q=6380, 8 heads x 32, 4 levels x 4 points"),
        "coco-enc": ShapeSpec("deformable", "coco-enc", dict(levels=_COCO_LEVELS, Q=None, heads=8, d=32, points=4),
                              {"default": 2}, "COCO encoder: ~1333x800 at strides 8-64, S=Q=22223, 8 heads x 32"),
        "dec": ShapeSpec("deformable", "dec", dict(levels=YCBV_LEVELS, Q=60, heads=8, d=32, points=4),
                         {"default": 8}, "decoder cross-attention: 60 queries over the YCB-V encoder memory"),
    },
}


def shape_names() -> list[str]:
    """Every shape name used by some family."""
    names: list[str] = []
    for per_family in SHAPES.values():
        names += [n for n in per_family if n not in names]
    return names


# ----------------------------------------------------------------------------- inputs


@dataclasses.dataclass
class Case:
    """Inputs of one (family, shape, batch, device, dtype).

    ``kwargs`` are the family function's arguments (without ``impl``); ``grad_inputs`` the
    tensors a backward pass differentiates with respect to.
    """

    family: str
    kwargs: dict[str, Any]
    grad_inputs: list[torch.Tensor]
    function: Callable[..., torch.Tensor]

    def call(self, impl: str) -> torch.Tensor:
        return self.function(**self.kwargs, impl=impl)


def _deformable_inputs(p: Mapping[str, Any], B: int, device: str, dtype: torch.dtype, gen: torch.Generator,
                       requires_grad: bool) -> tuple[dict[str, Any], list[torch.Tensor]]:
    """Deformable DETR-like inputs: queries sample a few pixels around their reference point.

    Encoder shapes (``Q=None``): one query per token, reference = the token's centre.
    Decoder shapes: reference points uniform in the image. Offsets ~ N(0, 2 pixels) of each
    level; weights softmax over (L, P).
    """
    levels = [tuple(hw) for hw in p["levels"]]
    S = sum(h * w for h, w in levels)
    M, D, L, P = p["heads"], p["d"], len(levels), p["points"]
    shapes = torch.tensor(levels, dtype=torch.long, device=device)
    starts = torch.cat([shapes.new_zeros(1), (shapes[:, 0] * shapes[:, 1]).cumsum(0)[:-1]])
    if p["Q"] is None:
        refs = []
        for h, w in levels:
            y, x = torch.meshgrid((torch.arange(h, device=device) + 0.5) / h, (torch.arange(w, device=device) + 0.5) / w,
                                  indexing="ij")
            refs.append(torch.stack([x.flatten(), y.flatten()], -1))
        ref = torch.cat(refs)[None].expand(B, S, 2)  # (B, Q=S, 2)
    else:
        ref = torch.rand(B, p["Q"], 2, generator=gen, device=device)
    Q = ref.shape[1]
    wh = shapes.flip(-1).to(torch.float32)  # (L, 2) as (W, H)
    offsets = torch.randn(B, Q, M, L, P, 2, generator=gen, device=device) * 2.0 / wh[None, None, None, :, None, :]
    locations = (ref[:, :, None, None, None, :] + offsets).to(dtype)
    weights = torch.randn(B, Q, M, L * P, generator=gen, device=device).softmax(-1).view(B, Q, M, L, P).to(dtype)
    value = torch.randn(B, S, M, D, generator=gen, device=device).to(dtype)
    grads = [value, locations, weights]
    for t in grads:
        t.requires_grad_(requires_grad)
    kwargs = dict(value=value, spatial_shapes=shapes, level_start_index=starts, sampling_locations=locations,
                  attention_weights=weights)
    return kwargs, grads


def make_case(family: str, spec: ShapeSpec, batch: int, device: str, dtype: torch.dtype, *,
              requires_grad: bool = False, seed: int = 0, reg: Registry = registry) -> Case:
    """Random inputs for ``family`` at ``spec`` (batch ``batch``) on ``device`` in ``dtype``."""
    gen = torch.Generator(device=device).manual_seed(seed)
    p = spec.params

    def rand(*shape: int, scale: float = 1.0) -> torch.Tensor:
        t = (torch.randn(*shape, generator=gen, device=device) * scale).to(dtype)
        return t.requires_grad_(requires_grad)

    B = batch
    if family == "global":
        q = rand(B, p["heads"], p["Nq"], p["d"])
        k, v = (rand(B, p["heads"], p["Nk"], p["d"]) for _ in range(2))
        kwargs: dict[str, Any] = dict(q=q, k=k, v=v, key_padding_mask=None)
        grads = [q, k, v]
    elif family == "shifted_window":
        q, k, v = (rand(B, p["heads"], p["H"], p["W"], p["d"]) for _ in range(3))
        table = rand(p["heads"], (2 * p["window"] - 1) ** 2, scale=0.02)
        kwargs = dict(q=q, k=k, v=v, window_size=p["window"], shift_size=p["shift"], rel_pos_bias=table)
        grads = [q, k, v, table]
    elif family == "early_fusion":
        q_obj, k_obj, v_obj = (rand(B, p["heads"], p["No"], p["d"]) for _ in range(3))
        k_patch, v_patch = (rand(B, p["heads"], p["Np"], p["d"]) for _ in range(2))
        kwargs = dict(q_obj=q_obj, k_patch=k_patch, v_patch=v_patch, k_obj=k_obj, v_obj=v_obj,
                      patch_padding_mask=None)
        grads = [q_obj, k_patch, v_patch, k_obj, v_obj]
    elif family == "deformable":
        kwargs, grads = _deformable_inputs(p, B, device, dtype, gen, requires_grad)
    else:
        raise ValueError(f"no benchmark inputs for operator family {family!r}; known: {', '.join(SHAPES)}")
    function = reg.get(family).function
    if function is None:
        raise ValueError(f"operator {family!r} has no functional entry point to benchmark")
    return Case(family, kwargs, grads, function)


# ----------------------------------------------------------------------------- FLOP formulas


def deformable_flops(spec: ShapeSpec, batch: int, backward: bool = False) -> int | None:
    """FLOPs of one deformable call (forward, or forward + backward) from :mod:`attnops.flops`;
    None if that module is missing."""
    try:
        from .flops import ms_deform_attn_flops
    except ImportError:
        return None
    p = spec.params
    levels = [tuple(hw) for hw in p["levels"]]
    Q = p["Q"] if p["Q"] is not None else sum(h * w for h, w in levels)
    sizes = dict(B=batch, Q=Q, M=p["heads"], L=len(levels), P=p["points"], D=p["d"])
    flops = ms_deform_attn_flops(**sizes)
    if backward:
        flops += ms_deform_attn_flops(**sizes, backward=True)
    return flops


# ----------------------------------------------------------------------------- running


@dataclasses.dataclass
class BenchRow:
    """One line of the table (``skipped`` set: the implementation cannot run the case)."""

    family: str
    shape: str
    impl: str
    device: str
    dtype: str
    batch: int
    pass_: str  # "forward" | "forward+backward"
    flops: int | None = None
    flops_source: str = ""
    flops_counted: int | None = None  # what FlopCounterMode saw (deformable: for the record)
    median_s: float | None = None
    timing: dict | None = None
    gflops: float | None = None
    speedup_vs_reference: float | None = None
    max_abs_diff_vs_reference: float | None = None
    #: max over the outputs (and gradients) of ||x - ref|| / ||ref||: scale-free, so a large
    #: but rare difference (a location gradient at a bilinear kink) does not read as a bug
    rel_err_vs_reference: float | None = None
    peak_memory_bytes: int | None = None
    skipped: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["pass"] = d.pop("pass_")
        return d


def _dtype(name: str) -> torch.dtype:
    dt = getattr(torch, name, None)
    if not isinstance(dt, torch.dtype):
        raise ValueError(f"unknown dtype {name!r}; use float32, float16, bfloat16 or float64")
    return dt


def _dtype_name(dt: torch.dtype) -> str:
    return str(dt).replace("torch.", "")


def _run_pass(case: Case, impl: str, backward: bool) -> Callable[[], Any]:
    if not backward:
        def forward() -> Any:
            with torch.no_grad():
                return case.call(impl)

        return forward
    probe = case.call(impl).detach()
    gen = torch.Generator(device=probe.device).manual_seed(1)  # the same for every implementation
    grad_out = torch.randn(probe.shape, generator=gen, device=probe.device).to(probe.dtype)
    del probe

    def forward_backward() -> Any:
        # autograd.grad rather than .backward(): nothing accumulates between runs
        return torch.autograd.grad(case.call(impl), case.grad_inputs, grad_out, allow_unused=True)

    return forward_backward


def _max_over_tensors(metric: Callable[[torch.Tensor, torch.Tensor], float], a: Any, b: Any) -> float:
    """``metric`` of each pair of tensors in two (nested) outputs, the largest; 0 for none."""
    if isinstance(a, torch.Tensor):
        return metric(a.detach().double(), b.detach().double()) if a.numel() else 0.0
    values = [_max_over_tensors(metric, x, y) for x, y in zip(a, b) if x is not None and y is not None]
    return max(values) if values else 0.0


def _max_abs_diff(a: Any, b: Any) -> float:
    return _max_over_tensors(lambda x, y: float((x - y).abs().max()), a, b)


def _rel_err(a: Any, b: Any) -> float:
    return _max_over_tensors(lambda x, y: float((x - y).norm() / y.norm().clamp_min(1e-300)), a, b)


def run_bench(
    shapes: Sequence[str],
    device: str = "cpu",
    dtypes: Sequence[str] = ("float32",),
    *,
    backward: bool = False,
    families: Sequence[str] | None = None,
    impls: Sequence[str] | None = None,
    batch: int | None = None,
    max_seconds: float = 1.0,
    warmup: int = 2,
    min_runs: int = 3,
    compile: bool = False,
    cuda_graph: bool = False,
    memory: bool = True,
    reg: Registry = registry,
    progress: Callable[[str], None] | None = None,
) -> list[BenchRow]:
    """Measure every (family, shape, implementation, dtype, pass); see the module doc.

    The reference of each family is measured first and every other implementation of the
    same case right after it, in this process, so speed-ups compare like with like.
    """
    rows: list[BenchRow] = []
    families = list(families) if families else reg.list_operators()
    passes = [False, True] if backward else [False]
    for family in families:
        for shape in shapes:
            spec = SHAPES.get(family, {}).get(shape)
            if spec is None:
                known = ", ".join(SHAPES.get(family, {})) or "none (no benchmark inputs for this family)"
                rows.append(BenchRow(family, shape, "*", device, "*", 0, "forward",
                                     skipped=f"no shape {shape!r} for {family}; its shapes: {known}"))
                continue
            B = batch or spec.batch_for(device)
            names = reg.list_implementations(family)
            names = ["reference"] + [n for n in names if n != "reference"] if "reference" in names else names
            if impls:
                names = [n for n in names if n in impls or n == "reference"]
            for dtype_name in dtypes:
                dtype = _dtype(dtype_name)
                for bwd in passes:
                    rows += _bench_case(family, spec, B, device, dtype, bwd, names, reg, impls,
                                        dict(max_seconds=max_seconds, warmup=warmup, min_runs=min_runs,
                                             compile=compile, cuda_graph=cuda_graph, memory=memory), progress)
    return rows


def _bench_case(family, spec, B, device, dtype, bwd, names, reg, impls, timing_kw, progress) -> list[BenchRow]:
    rows = []
    pass_ = "forward+backward" if bwd else "forward"
    case = make_case(family, spec, B, device, dtype, requires_grad=bwd, reg=reg)
    formula = deformable_flops(spec, B, bwd) if family == "deformable" else None
    ref_time, ref_out = None, None
    for name in names:
        row = BenchRow(family, spec.name, name, device, _dtype_name(dtype), B, pass_)
        impl = reg.implementation(family, name)
        with torch.set_grad_enabled(bwd):
            reasons = impl.not_supported_reasons(case.kwargs)
        if bwd and not impl.differentiable:
            reasons.append("no backward")
        if reasons:
            row.skipped = "; ".join(reasons)
            rows.append(row)
            continue
        if progress:
            progress(f"{family} {spec.name} {name} {device} {_dtype_name(dtype)} {pass_}")
        try:
            fn = _run_pass(case, name, bwd)
            out = fn()
            counted = count_flops(fn)
            # CUDA graphs capture the forward only (autograd.grad is not captured here)
            t: Timing = measure(fn, device, **{**timing_kw, "cuda_graph": timing_kw["cuda_graph"] and not bwd})
        except Exception as exc:  # an implementation that breaks must not hide the others
            row.skipped = f"FAILED: {type(exc).__name__}: {exc}"
            rows.append(row)
            continue
        if family == "deformable":
            row.flops, row.flops_counted = formula, counted
            row.flops_source = "attnops.flops formula" if formula is not None else "missing (attnops.flops)"
        else:
            row.flops, row.flops_counted, row.flops_source = counted, counted, "FlopCounterMode"
        row.median_s, row.timing, row.peak_memory_bytes = t.median_s, t.to_dict(), t.peak_memory_bytes
        row.gflops = gflops_per_second(row.flops, t.median_s)
        if name == "reference":
            ref_time, ref_out = t.median_s, out
        else:
            if ref_time is not None:
                row.speedup_vs_reference = ref_time / t.median_s
            if ref_out is not None:
                row.max_abs_diff_vs_reference = _max_abs_diff(out, ref_out)
                row.rel_err_vs_reference = _rel_err(out, ref_out)
        if name == "reference" and impls and "reference" not in impls:
            continue  # measured only as the baseline of the others
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- output


def _si(x: float | None, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    for factor, prefix in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= factor:
            return f"{x / factor:.3g} {prefix}{unit}"
    return f"{x:.3g} {unit}".strip()


def _bytes(n: int | None) -> str:
    if n is None:
        return "-"
    for factor, unit in ((2**30, "GiB"), (2**20, "MiB"), (2**10, "KiB")):
        if n >= factor:
            return f"{n / factor:.3g} {unit}"
    return f"{n} B"


def format_table(rows: Sequence[BenchRow]) -> str:
    """A markdown table of the rows; skipped ones listed after it with their reasons."""
    header = ["family", "shape", "impl", "device", "dtype", "batch", "pass", "FLOPs", "median ms",
              "GFLOP/s", "vs reference", "peak mem", "max |Δ| vs ref", "rel err vs ref"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    skipped = []
    for r in rows:
        if r.skipped:
            skipped.append(r)
            continue
        mem = _bytes(r.peak_memory_bytes)
        cells = [
            r.family, r.shape, r.impl, r.device, r.dtype, str(r.batch), r.pass_, _si(r.flops),
            f"{r.median_s * 1e3:.3f}" if r.median_s is not None else "-",
            f"{r.gflops:.1f}" if r.gflops is not None and math.isfinite(r.gflops) else "-",
            f"{r.speedup_vs_reference:.2f}x" if r.speedup_vs_reference is not None else ("1.00x" if r.impl == "reference" else "-"),
            mem,
            f"{r.max_abs_diff_vs_reference:.2e}" if r.max_abs_diff_vs_reference is not None else "-",
            f"{r.rel_err_vs_reference:.1e}" if r.rel_err_vs_reference is not None else "-",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if skipped:
        lines.append("")
        lines.append("Not run:")
        for r in skipped:
            what = f"{r.family} {r.shape} {r.impl}" + (f" {r.device} {r.dtype} {r.pass_}" if r.impl != "*" else "")
            lines.append(f"- {what}: {r.skipped}")
    return "\n".join(lines)


def describe_shapes(shapes: Sequence[str] | None = None) -> str:
    lines = []
    for family, per in SHAPES.items():
        for name, spec in per.items():
            if shapes and name not in shapes:
                continue
            batches = ", ".join(f"{k} {v}" for k, v in spec.batch.items())
            lines.append(f"{family:<15} {name:<9} batch {batches}: {spec.description}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shape", action="append", default=None, metavar="NAME",
                   help=f"named shape, repeatable ({', '.join(shape_names())}; default small)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="where to run (default cpu)")
    p.add_argument("--dtype", action="append", default=None, metavar="DTYPE",
                   help="float32 | bfloat16 | float16 | float64, repeatable (default float32; "
                   "on cuda float32 and bfloat16)")
    p.add_argument("--backward", action="store_true", help="also time forward+backward")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads(N) first")
    p.add_argument("--family", action="append", default=None, help="only this operator family (repeatable)")
    p.add_argument("--impl", action="append", default=None,
                   help="only this implementation (repeatable; the reference still runs as the baseline)")
    p.add_argument("--batch", type=int, default=None, help="override the shape's batch size")
    p.add_argument("--max-seconds", type=float, default=1.0,
                   help="timed seconds per row, at least 3 runs after 2 warm-up runs (default 1)")
    p.add_argument("--compile", action="store_true", help="torch.compile each call first")
    p.add_argument("--cuda-graph", action="store_true", help="time CUDA-graph replays (cuda, forward)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write every row and the settings as JSON")
    p.add_argument("--list-shapes", action="store_true", help="print the named shapes and exit")


def main(args: argparse.Namespace) -> int:
    if args.list_shapes:
        print(describe_shapes())
        return 0
    if args.device == "cuda" and not torch.cuda.is_available():
        print(f"attnops bench: error: --device cuda but CUDA is not available (torch {torch.__version__})",
              file=sys.stderr)
        return 2
    if args.threads is not None:
        if args.threads < 1:
            print("attnops bench: error: --threads must be >= 1", file=sys.stderr)
            return 2
        torch.set_num_threads(args.threads)
    shapes = args.shape or ["small"]
    unknown = [s for s in shapes if s not in shape_names()]
    if unknown:
        print(f"attnops bench: error: unknown shape(s) {unknown}; known: {', '.join(shape_names())}", file=sys.stderr)
        return 2
    dtypes = args.dtype or (["float32", "bfloat16"] if args.device == "cuda" else ["float32"])
    try:
        for d in dtypes:
            _dtype(d)
        if args.family:
            for f in args.family:
                registry.get(f)
    except (ValueError, KeyError) as e:
        print(f"attnops bench: error: {e}", file=sys.stderr)
        return 2
    env = environment(args.device)
    when = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(f"attnops bench on {env['device_name']} ({args.device}); torch {env['torch']}; "
          f"{env['threads']} threads (of {env['cpu_count']} CPUs); {when}")
    print(f"shapes: {', '.join(shapes)}; dtypes: {', '.join(dtypes)}; median of >= 3 runs after 2 warm-up, "
          f"~{args.max_seconds:g} s per row" + ("; torch.compile" if args.compile else "")
          + ("; CUDA graphs" if args.cuda_graph else ""))
    print(describe_shapes(shapes))
    rows = run_bench(
        shapes, args.device, dtypes, backward=args.backward, families=args.family, impls=args.impl,
        batch=args.batch, max_seconds=args.max_seconds, compile=args.compile, cuda_graph=args.cuda_graph,
        progress=lambda s: print(f"  running {s}", file=sys.stderr, flush=True),
    )
    print()
    print(format_table(rows))
    print("\nFLOPs = 2 x multiply-adds (FlopCounterMode; deformable: attnops.flops formula); "
          "speed-up = reference median / median, same process; peak mem: CUDA max_memory_allocated above "
          "the inputs, CPU peak RSS growth after malloc_trim (approximate, see attnops.timing).")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"settings": {**env, "date": when, "shapes": shapes, "dtypes": dtypes,
                                    "backward": args.backward, "max_seconds": args.max_seconds,
                                    "compile": args.compile, "cuda_graph": args.cuda_graph},
                       "rows": [r.to_dict() for r in rows]}, f, indent=1)
        print(f"wrote {args.json}")
    return 0
