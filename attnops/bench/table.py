"""The markdown table ``attnops bench`` prints."""

from __future__ import annotations

import math
from collections.abc import Sequence

from .run import BenchRow

__all__ = ["format_table"]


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
    header = [
        "family",
        "shape",
        "impl",
        "device",
        "dtype",
        "batch",
        "pass",
        "FLOPs",
        "median ms",
        "GFLOP/s",
        "vs reference",
        "peak mem",
        "max |Δ| vs ref",
        "rel err vs ref",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    skipped = []
    for r in rows:
        if r.skipped:
            skipped.append(r)
            continue
        mem = _bytes(r.peak_memory_bytes)
        cells = [
            r.family,
            r.shape,
            r.impl,
            r.device,
            r.dtype,
            str(r.batch),
            r.pass_,
            _si(r.flops),
            f"{r.median_s * 1e3:.3f}" if r.median_s is not None else "-",
            f"{r.gflops:.1f}" if r.gflops is not None and math.isfinite(r.gflops) else "-",
            f"{r.speedup_vs_reference:.2f}x"
            if r.speedup_vs_reference is not None
            else ("1.00x" if r.impl == "reference" else "-"),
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
