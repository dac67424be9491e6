"""Step 4 of ``python -m benchmarks.gpu_deformable``: a sweep of the Triton kernels' blockings
(queries x points per program, warps) on a few shapes, and its lines of the report."""

from __future__ import annotations

import time

# first: in a dry run it sets TRITON_INTERPRET, which Triton reads as the kernels are defined
from .gpu_deformable_harness import (
    BUDGET_S,
    DEVICE,
    DRY_RUN,
    DTYPES,
    RESULTS,
    SHAPES,
    T0,
    bench_ms,
    guarded,
    log,
    make_inputs,
)

# isort: split
import torch

from attnops.deformable import triton_kernels as kernels

from .common import rel_err

# (queries per program, points per chunk, warps)
FWD_CONFIGS = [
    (16, 4, 4),
    (32, 2, 4),
    (16, 2, 2),
    (32, 4, 4),
    (8, 4, 2),
    (16, 2, 4),
    (32, 1, 4),
    (64, 1, 4),
    (64, 2, 8),
    (8, 8, 4),
    (128, 1, 4),
]
BWD_CONFIGS = [(8, 4, 4), (4, 4, 4), (16, 4, 4), (8, 2, 4), (4, 4, 2)]
if DRY_RUN:
    FWD_CONFIGS, BWD_CONFIGS = FWD_CONFIGS[:2], BWD_CONFIGS[:2]


def sweep(shape_name, dtype_name, with_backward):
    levels, B, Q, M, D, P, kind = SHAPES[shape_name]
    dtype = DTYPES[dtype_name]
    value, loc, attn = make_inputs(levels, B, Q, M, D, P, kind, dtype)
    grad_out = torch.randn(B, loc.shape[1], M * D, device=DEVICE).to(dtype)
    shapes_t = torch.tensor(levels, device=DEVICE)
    ref_out = kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn)
    default_f = kernels.forward_config(loc.shape[1], P, D, dtype)
    default_b = kernels.backward_config(loc.shape[1], P, D)
    for bq, bp, nw in FWD_CONFIGS:
        if time.time() - T0 > BUDGET_S:
            return
        cfg = kernels.KernelConfig(bq, bp, nw)

        def one():
            out = kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn, config=cfg)
            ok = rel_err(out, ref_out) < 1e-2
            ms = bench_ms(lambda: kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn, config=cfg))
            RESULTS["sweep"].append(
                dict(
                    shape=shape_name,
                    dtype=dtype_name,
                    kernel="fwd",
                    config=[bq, bp, nw],
                    ms=ms,
                    ok=ok,
                    default=cfg == default_f,
                )
            )

        guarded(f"sweep fwd {shape_name} {dtype_name} {cfg}", one)
    for det in ((False, True) if dtype_name == "fp32" else (False,)) if with_backward else ():
        for bq, bp, nw in BWD_CONFIGS:
            if time.time() - T0 > BUDGET_S:
                return
            cfg = kernels.KernelConfig(bq, bp, nw)

            def one():
                ms = bench_ms(
                    lambda: kernels.ms_deform_attn_backward_triton(
                        grad_out, value, shapes_t, loc, attn, deterministic=det, config=cfg
                    )
                )
                RESULTS["sweep"].append(
                    dict(
                        shape=shape_name,
                        dtype=dtype_name,
                        kernel="bwd-det" if det else "bwd-atomic",
                        config=[bq, bp, nw],
                        ms=ms,
                        ok=True,
                        default=cfg == default_b,
                    )
                )

            guarded(f"sweep bwd det={det} {shape_name} {dtype_name} {cfg}", one)
    log(f"sweep {shape_name} {dtype_name} done")


def sweep_lines() -> list[str]:
    """The report's lines of the sweep: per shape, dtype and kernel, the configs fastest first."""
    if not RESULTS["sweep"]:
        return []
    lines = ["\nblocking sweep (ms; config = queries/program, points/chunk, warps; * = default)"]
    groups = {}
    for r in RESULTS["sweep"]:
        groups.setdefault((r["shape"], r["dtype"], r["kernel"]), []).append(r)
    for (shape, dtype, kern), rows in groups.items():
        rows = sorted(rows, key=lambda r: r["ms"])
        cells = " ".join(
            f"{tuple(r['config'])}{'*' if r['default'] else ''}={r['ms']:.3f}{'' if r['ok'] else '!'}" for r in rows
        )
        lines.append(f"- {shape} {dtype} {kern}: {cells}")
    return lines
