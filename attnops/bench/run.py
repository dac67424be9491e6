"""Running the benchmark: every (family, shape, implementation, dtype, pass) of
:func:`run_bench`, the reference first, as :class:`BenchRow` s."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import torch

from ..registry import Registry, registry
from ..timing import Timing, gflops_per_second, measure
from .cases import Case, make_case
from .flop_count import count_flops, deformable_flops
from .shapes import SHAPES

__all__ = ["BenchRow", "parse_dtype", "run_bench"]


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


def parse_dtype(name: str) -> torch.dtype:
    dt = getattr(torch, name, None)
    if dt not in (torch.float32, torch.float16, torch.bfloat16, torch.float64):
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
                rows.append(
                    BenchRow(
                        family,
                        shape,
                        "*",
                        device,
                        "*",
                        0,
                        "forward",
                        skipped=f"no shape {shape!r} for {family}; its shapes: {known}",
                    )
                )
                continue
            B = batch or spec.batch_for(device)
            names = reg.list_implementations(family)
            names = ["reference"] + [n for n in names if n != "reference"] if "reference" in names else names
            if impls:
                names = [n for n in names if n in impls or n == "reference"]
            for dtype_name in dtypes:
                dtype = parse_dtype(dtype_name)
                for bwd in passes:
                    rows += _bench_case(
                        family,
                        spec,
                        B,
                        device,
                        dtype,
                        bwd,
                        names,
                        reg,
                        impls,
                        dict(
                            max_seconds=max_seconds,
                            warmup=warmup,
                            min_runs=min_runs,
                            compile=compile,
                            cuda_graph=cuda_graph,
                            memory=memory,
                        ),
                        progress,
                    )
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
