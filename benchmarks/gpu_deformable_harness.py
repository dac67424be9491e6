"""What every step of ``python -m benchmarks.gpu_deformable`` shares: the run's settings (dry
run, device, time budget, dtypes and shapes, from the ``BENCH_*`` environment variables), the
results record, guarded execution and logging, timing, and the encoder-like inputs.

Imported first by the tool and by :mod:`benchmarks.gpu_deformable_sweep`: in a dry run it sets
``TRITON_INTERPRET`` before Triton (or an attnops kernel) is imported.
"""

from __future__ import annotations

import math
import os
import time
import traceback

#: ``BENCH_DRY_RUN=1``: smoke-test this script on a CPU (Triton interpreter, tiny shapes,
#: fp32 only, plain wall-clock timing). Numbers are meaningless; the code paths are not.
DRY_RUN = os.environ.get("BENCH_DRY_RUN") == "1"
if DRY_RUN:
    os.environ["TRITON_INTERPRET"] = "1"

# the imports below come after TRITON_INTERPRET is set: Triton reads it as the kernels are defined
import torch  # noqa: E402
from triton.testing import do_bench as _triton_do_bench  # noqa: E402

from .common import COCO_LEVELS, YCBV_LEVELS, pixel_centres  # noqa: E402

DEVICE = "cpu" if DRY_RUN else "cuda"
T0 = time.time()
BUDGET_S = float(os.environ.get("BENCH_BUDGET_S", 7 * 60))  # stop optional work past this
F64 = torch.float64
DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}
REL_TOL = {"fp32": 1e-5, "fp16": 2e-3, "bf16": 1e-2}
YCBV, COCO = YCBV_LEVELS, COCO_LEVELS
SHAPES = {
    # name: (levels, batch, queries (None = one per pixel), heads, head dim, points, locations)
    "ycbv-enc b8 P4": (YCBV, 8, None, 8, 32, 4, "encoder"),
    "ycbv-enc b8 P16": (YCBV, 8, None, 8, 32, 16, "encoder"),
    "coco-enc b2 P4": (COCO, 2, None, 8, 32, 4, "encoder"),
    "ycbv-dec b8 Q60": (YCBV, 8, 60, 8, 32, 4, "decoder"),
    "ycbv-enc b8 P4 uniform": (YCBV, 8, None, 8, 32, 4, "uniform"),
}
# the shapes this script times (BENCH_SHAPES: a comma-separated subset)
TIMED_SHAPES = os.environ["BENCH_SHAPES"].split(",") if os.environ.get("BENCH_SHAPES") else list(SHAPES)
_unknown = sorted(set(TIMED_SHAPES) - set(SHAPES))
if _unknown:
    raise ValueError(f"BENCH_SHAPES names shapes of {sorted(SHAPES)}, got unknown {_unknown}")
SWEEP = os.environ.get("BENCH_SWEEP", "1") == "1"
if DRY_RUN:
    DTYPES = {"fp32": torch.float32}
    YCBV, COCO = [(3, 4), (1, 2)], [(2, 5), (1, 3)]
    SHAPES = {
        name: (YCBV if "ycbv" in name else COCO, 1, spec[2] and 3, 2, 4, min(spec[5], 2), spec[6])
        for name, spec in SHAPES.items()
    }
RESULTS: dict = {"correctness": [], "timings": [], "sweep": [], "errors": []}


def do_bench(fn, warmup=25, rep=100, return_mode="median"):
    if DRY_RUN:
        start = time.perf_counter()
        fn()
        return (time.perf_counter() - start) * 1e3
    return _triton_do_bench(fn, warmup=warmup, rep=rep, return_mode=return_mode)


def empty_cache() -> None:
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def device_name() -> str:
    return "CPU (dry run)" if DRY_RUN else torch.cuda.get_device_name()


def log(msg: str) -> None:
    print(f"[{time.time() - T0:6.1f}s] {msg}", flush=True)


def guarded(label: str, fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except Exception as exc:  # one variant failing must not stop the others
        text = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
        log(f"FAILED {label}: {text}")
        RESULTS["errors"].append({"label": label, "error": text, "traceback": traceback.format_exc()[-3000:]})
        empty_cache()
        return None


# ----------------------------------------------------------------------------- inputs
def make_inputs(levels, B, Q, M, D, P, kind, dtype, seed=0):
    gen = torch.Generator(device=DEVICE).manual_seed(seed)
    L, S = len(levels), sum(h * w for h, w in levels)
    size = torch.tensor([[w, h] for h, w in levels], device=DEVICE, dtype=torch.float32)
    if kind in ("encoder", "uniform", "uniform-wide"):
        ref = pixel_centres(levels, DEVICE)
    else:  # decoder: learned reference points anywhere
        ref = torch.rand(Q, 2, device=DEVICE, generator=gen)
    Qn = ref.shape[0]
    if kind == "uniform":
        loc = torch.rand(B, Qn, M, L, P, 2, device=DEVICE, generator=gen)
    elif kind == "uniform-wide":  # a fifth of the points outside [0, 1]
        loc = torch.rand(B, Qn, M, L, P, 2, device=DEVICE, generator=gen) * 1.25 - 0.125
    else:
        # Deformable DETR's init: head h's points along direction h, point i at i+1 pixels,
        # plus per-query jitter of a pixel (what training adds)
        theta = torch.arange(M, device=DEVICE) * (2 * math.pi / M)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        ring = grid.view(M, 1, 1, 2) * torch.arange(1, P + 1, device=DEVICE).view(1, 1, P, 1)
        jitter = torch.randn(B, Qn, M, L, P, 2, device=DEVICE, generator=gen)
        offsets = ring.view(1, 1, M, 1, P, 2) + jitter
        loc = ref.view(1, Qn, 1, 1, 1, 2) + offsets / size.view(1, 1, 1, L, 1, 2)
    value = torch.randn(B, S, M, D, device=DEVICE, generator=gen)
    attn = torch.randn(B, Qn, M, L * P, device=DEVICE, generator=gen).softmax(-1).view(B, Qn, M, L, P)
    return value.to(dtype), loc.to(dtype), attn.to(dtype)


def input_bytes(value, loc, attn):
    out = value.shape[0] * loc.shape[1] * value.shape[2] * value.shape[3] * value.element_size()
    return sum(t.numel() * t.element_size() for t in (value, loc, attn)) + out


# ----------------------------------------------------------------------------- timing
def bench_ms(fn, heavy=False):
    rep = 60 if heavy else 100
    return do_bench(fn, warmup=10 if heavy else 25, rep=rep, return_mode="median")
