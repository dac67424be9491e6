"""What the benchmark tools and suites share: the level tables, encoder-like deformable inputs,
the timed calls and their interleaved medians, the relative error and the argument checks.

The level tables are ``attnops.bench``'s (the shapes behind ``attnops bench``), so every
benchmark times the same YCB-V and COCO shapes. Run the tools from the repository root as
modules (``python -m benchmarks.deformable_cpu``), so this package imports without any
``sys.path`` edits.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence

import torch

from attnops.bench import SHAPES, YCBV_LEVELS
from attnops.deformable import level_start_index_from_shapes, ms_deform_attn
from attnops.timing import synchronize

# the tools' number arguments say what was expected and what was given, like posehead's CLI
from posehead.cli.args import non_negative_int, positive_float, positive_int

__all__ = [
    "COCO_LEVELS",
    "YCBV_LEVELS",
    "autograd_breakdown",
    "deformable_calls",
    "encoder_inputs",
    "interleaved_medians",
    "non_negative_int",
    "pixel_centres",
    "positive_float",
    "positive_int",
    "rel_err",
]

#: COCO encoder levels, ~800x1333 at strides 8..64 (``attnops bench --shape coco-enc``)
COCO_LEVELS = SHAPES["deformable"]["coco-enc"].params["levels"]

Levels = Sequence[tuple[int, int]]


def rel_err(x: torch.Tensor, ref: torch.Tensor) -> float:
    """Relative norm error ``|x - ref| / |ref|``, computed in float64."""
    x, ref = x.to(torch.float64), ref.to(torch.float64)
    return ((x - ref).norm() / ref.norm().clamp_min(1e-300)).item()


def pixel_centres(levels: Levels, device: str | torch.device = "cpu") -> torch.Tensor:
    """Every pixel centre of every level in [0, 1], as (x, y), level by level in row-major
    order: the reference points of an encoder whose queries are the pixels. ``(S, 2)``."""
    centres = []
    for h, w in levels:
        ys, xs = torch.meshgrid(
            (torch.arange(h, device=device) + 0.5) / h, (torch.arange(w, device=device) + 0.5) / w, indexing="ij"
        )
        centres.append(torch.stack([xs, ys], -1).view(-1, 2))
    return torch.cat(centres)


def encoder_inputs(
    levels: Levels, heads: int, head_dim: int, points: int, batch: int = 1, locations: str = "encoder", seed: int = 0
):
    """CPU float32 inputs of a deformable encoder layer whose every pixel is a query.

    ``locations="encoder"``: each query samples around its own pixel centre, points a few
    pixels out (normal, sd 2 px); ``"uniform"``: anywhere in [0, 1]. Returns
    ``value (B,S,M,D), spatial_shapes (L,2), level_start_index (L,), sampling_locations
    (B,S,M,L,P,2), attention_weights (B,S,M,L,P)``.
    """
    g = torch.Generator().manual_seed(seed)
    shapes = torch.tensor(levels)
    L, S = len(levels), sum(h * w for h, w in levels)
    value = torch.randn(batch, S, heads, head_dim, generator=g)
    if locations == "uniform":
        loc = torch.rand(batch, S, heads, L, points, 2, generator=g)
    elif locations == "encoder":
        wh = shapes.flip(-1).float().view(1, 1, 1, L, 1, 2)
        jitter = 2.0 * torch.randn(batch, S, heads, L, points, 2, generator=g) / wh
        loc = pixel_centres(levels).view(1, S, 1, 1, 1, 2) + jitter
    else:
        raise ValueError(f"locations must be 'encoder' or 'uniform', got {locations!r}")
    weights = torch.rand(batch, S, heads, L, points, generator=g).softmax(-1)
    starts = level_start_index_from_shapes(shapes, shapes.device)
    return value, shapes, starts, loc, weights


def deformable_calls(value, shapes, starts, loc, weights, impl: str) -> tuple[Callable, Callable]:
    """``(forward, forward_backward)`` closures of ``ms_deform_attn(..., impl=impl)``.

    ``forward`` runs under ``no_grad``; ``forward_backward`` returns the three input gradients
    through ``torch.autograd.grad`` (nothing accumulates between runs) for a fixed random
    output gradient, on leaf copies of ``value``, ``loc`` and ``weights``.
    """
    leaves = [t.detach().clone().requires_grad_() for t in (value, loc, weights)]
    grad_out = torch.randn(
        value.shape[0], loc.shape[1], value.shape[2] * value.shape[3], generator=torch.Generator().manual_seed(1)
    ).to(value)

    def forward():
        with torch.no_grad():
            return ms_deform_attn(value, shapes, starts, loc, weights, impl=impl)

    def forward_backward():
        out = ms_deform_attn(leaves[0], shapes, starts, leaves[1], leaves[2], impl=impl)
        return torch.autograd.grad(out, leaves, grad_out)

    return forward, forward_backward


def interleaved_medians(
    calls: dict[str, Callable], rounds: int, warmup: int = 1, repeat: int = 1, device: str = "cpu"
) -> dict[str, float]:
    """Median time in seconds of each call over ``rounds`` interleaved rounds.

    ``repeat=1``: one run of each call per round, so every run follows the other
    implementation (caches and the allocator's free memory as that one left them: "cold").
    ``repeat=K>1``: K runs of each call back to back per round, the first one dropped
    ("warm": the steady state of a call repeated, as inside one model's layer loop).
    On CUDA the device is synchronised before and after each timed run.
    """
    for call in calls.values():
        for _ in range(warmup):
            call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            for i in range(repeat):
                synchronize(device)
                t0 = time.perf_counter()
                call()
                synchronize(device)
                if repeat == 1 or i > 0:
                    times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def _host_us(fn: Callable[[], object], calls: int, device: str) -> float:
    """Microseconds per back-to-back call, one synchronisation after the loop."""
    for _ in range(3):
        fn()
    synchronize(device)
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    synchronize(device)
    return (time.perf_counter() - start) / calls * 1e6


def capture_cuda_graph(fn: Callable[[], object]) -> tuple[torch.cuda.CUDAGraph, object]:
    """``fn`` warmed up on a side stream, then captured once in a CUDA graph: ``(graph, what the
    captured call returned)``; ``graph.replay()`` reruns it on the captured buffers."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            fn()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = fn()
    return graph, out


def autograd_breakdown(
    forward: Callable[[], torch.Tensor],
    leaves: Sequence[torch.Tensor],
    grad_out: torch.Tensor,
    device: str,
    calls: int = 300,
    top: int = 14,
) -> dict:
    """Where one small call's forward + ``autograd.grad`` host time goes.

    ``forward()`` builds the output from ``leaves`` (which require grad). Rows (µs per call,
    back-to-back): the forward with the graph recorded; ``autograd.grad`` alone on a kept graph;
    both together; both with autograd's device threads off
    (``torch.autograd.set_multithreading_enabled(False)``: the backward runs in the calling
    thread); and ``autograd.grad`` of ``x * 2`` as autograd's floor. ``python_profile``: the
    ``top`` functions by own time (cProfile, device threads off so it sees the backward),
    per call.
    """
    import cProfile
    import pstats

    def fwd_bwd():
        return torch.autograd.grad(forward(), leaves, grad_out)

    kept = forward()
    x = torch.randn(4, device=device, requires_grad=True)
    rows = {
        "forward, graph recorded": _host_us(forward, calls, device),
        "autograd.grad alone (kept graph)": _host_us(
            lambda: torch.autograd.grad(kept, leaves, grad_out, retain_graph=True), calls, device
        ),
        "forward + autograd.grad": _host_us(fwd_bwd, calls, device),
        "autograd.grad of x * 2 (floor)": _host_us(lambda: torch.autograd.grad(x * 2, x, x), calls, device),
    }
    with torch.autograd.set_multithreading_enabled(False):
        rows["forward + autograd.grad, device threads off"] = _host_us(fwd_bwd, calls, device)
        profiler = cProfile.Profile()
        n = max(10, calls // 3)
        profiler.enable()
        for _ in range(n):
            fwd_bwd()
        profiler.disable()
        synchronize(device)
    stats = pstats.Stats(profiler)
    entries = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]  # by own (total) time
    python = [(f"{func[2]} ({func[0].split('/')[-1]}:{func[1]})", tt / n * 1e6) for func, (_, _, tt, _, _) in entries]
    return {"rows_us": rows, "python_profile_us": python}
