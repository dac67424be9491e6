"""Timing and memory measurement shared by ``attnops bench``, ``posehead report`` and the
pytest-benchmark suite.

One rule for every number: **warm up, then take the median of many runs**, with the device
synchronised around each timed run. On CUDA each run is bracketed by CUDA events (device time,
no host jitter) and the stream is synchronised before the events are read; on the CPU a run is
``time.perf_counter`` around the call. Optionally the callable is first wrapped in
``torch.compile`` or captured into a CUDA graph (then a run is one graph replay).

Peak memory: on CUDA, ``torch.cuda.max_memory_allocated`` above what was allocated before the
run (the caching allocator's exact peak of live tensors). On the CPU there is no allocator
statistic, so the peak **resident set growth** is read from ``/proc/self/status`` (``VmHWM``
after resetting it through ``/proc/self/clear_refs``; Linux only, else ``None``), after
``malloc_trim(0)`` has handed freed heap pages back to the OS (glibc), so that the run has to
fault in what it uses. It counts pages, not tensors (allocator slack and library scratch
buffers included, memory some other allocator keeps cached excluded): good for comparing
implementations run in one process, not an exact figure.

    from attnops.timing import measure
    t = measure(lambda: model(x), device="cpu", warmup=3, min_runs=10, max_seconds=2.0)
    print(t.median_s, t.runs, t.peak_memory_bytes)
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

__all__ = [
    "Timing",
    "cpu_peak_rss_growth",
    "measure",
    "peak_memory",
    "synchronize",
    "environment",
    "gflops_per_second",
]


@dataclasses.dataclass(frozen=True)
class Timing:
    """Result of :func:`measure`. Times in seconds.

    Attributes:
        median_s: median over the timed runs (the number to report).
        min_s, max_s: fastest and slowest run.
        iqr_s: interquartile range (spread; large = a noisy machine).
        runs: number of timed runs after warm-up.
        warmup: number of untimed runs before them.
        device: ``"cpu"`` or ``"cuda"`` (what synchronised the runs).
        method: ``"perf_counter"``, ``"cuda_events"`` or ``"cuda_graph"``.
        compiled: whether the callable ran through ``torch.compile``.
        peak_memory_bytes: see the module doc; ``None`` where it could not be measured.
        times_s: every timed run, in order.
    """

    median_s: float
    min_s: float
    max_s: float
    iqr_s: float
    runs: int
    warmup: int
    device: str
    method: str
    compiled: bool = False
    peak_memory_bytes: int | None = None
    times_s: tuple[float, ...] = ()

    def to_dict(self, with_times: bool = False) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if not with_times:
            d.pop("times_s")
        else:
            d["times_s"] = list(self.times_s)
        return d


def _device_type(device: str | torch.device | None) -> str:
    if device is None:
        return "cpu"
    return torch.device(device).type


def synchronize(device: str | torch.device | None) -> None:
    """Wait for all queued work on ``device`` (a no-op on the CPU)."""
    if _device_type(device) == "cuda":
        torch.cuda.synchronize(device)


# ----------------------------------------------------------------------------- CPU memory


def _read_status_kib(field: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # "5": reset the peak RSS (VmHWM) to the current RSS (Linux >= 4.0)
        return True
    except OSError:
        return False


def _malloc_trim() -> None:
    """Hand freed heap pages back to the OS (glibc), so a run must fault in what it uses."""
    global _LIBC
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim  # noqa: B018  (raises AttributeError on a libc without it)
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC: Any = None


def cpu_peak_rss_growth(fn: Callable[[], Any]) -> tuple[Any, int | None]:
    """Run ``fn()``; return (its result, peak resident-set growth in bytes or None).

    Linux only (``/proc``); see the module doc for what this does and does not count.
    """
    gc.collect()
    _malloc_trim()
    if not _reset_peak_rss():
        return fn(), None
    before = _read_status_kib("VmRSS")
    out = fn()
    peak = _read_status_kib("VmHWM")
    if before is None or peak is None:
        return out, None
    return out, max(0, peak - before) * 1024


def peak_memory(fn: Callable[[], Any], device: str | torch.device | None = "cpu") -> int | None:
    """Peak extra memory of one ``fn()`` call in bytes (see the module doc), or None."""
    if _device_type(device) == "cuda":
        synchronize(device)
        gc.collect()
        torch.cuda.empty_cache()
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        out = fn()
        synchronize(device)
        peak = torch.cuda.max_memory_allocated(device) - base
        del out
        return int(peak)
    out, grown = cpu_peak_rss_growth(fn)
    del out
    return grown


# ----------------------------------------------------------------------------- timing


def _cuda_graph(fn: Callable[[], Any], device: str | torch.device) -> Callable[[], Any]:
    """Capture ``fn`` (already warmed up) into a CUDA graph; returns ``replay``."""
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):  # warm-up on a side stream, as the CUDA graph docs ask
        for _ in range(2):
            fn()
    torch.cuda.current_stream(device).wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        static_out = fn()

    def replay() -> Any:
        graph.replay()
        return static_out

    return replay


def measure(
    fn: Callable[[], Any],
    device: str | torch.device | None = "cpu",
    *,
    warmup: int = 3,
    min_runs: int = 5,
    max_runs: int = 200,
    max_seconds: float = 2.0,
    compile: bool = False,
    cuda_graph: bool = False,
    memory: bool = False,
) -> Timing:
    """Time ``fn()``: ``warmup`` untimed calls, then at least ``min_runs`` timed ones, more
    while the timed total stays under ``max_seconds`` (at most ``max_runs``).

    Args:
        fn: the work, with its inputs bound (``lambda: op(q, k, v)``).
        device: where the work runs; ``"cuda"`` synchronises and uses CUDA events.
        compile: wrap ``fn`` in ``torch.compile`` first (its compilation is part of warm-up).
        cuda_graph: capture ``fn`` into a CUDA graph and time replays (CUDA only; ``fn`` must
            be capturable: static shapes, no host syncs).
        memory: also measure the peak memory of one call (:func:`peak_memory`).

    Returns:
        a :class:`Timing`; ``median_s`` is the number to report.
    """
    if min_runs < 1 or max_runs < min_runs:
        raise ValueError(f"need 1 <= min_runs <= max_runs, got min_runs={min_runs}, max_runs={max_runs}")
    if warmup < 0:
        raise ValueError(f"warmup must be >= 0, got {warmup}")
    dev = _device_type(device)
    if cuda_graph and dev != "cuda":
        raise ValueError(f"cuda_graph=True needs a CUDA device, got device={device!r}")
    call = torch.compile(fn) if compile else fn
    for _ in range(max(warmup, 1 if compile else 0)):
        call()
    synchronize(device)
    method = "perf_counter"
    if cuda_graph:
        assert device is not None  # dev == "cuda" was checked above, and None means the CPU
        call = _cuda_graph(call, device)
        method = "cuda_graph"
    elif dev == "cuda":
        method = "cuda_events"

    peak = peak_memory(call, device) if memory else None

    times: list[float] = []
    spent = 0.0
    if dev == "cuda":
        while len(times) < min_runs or (len(times) < max_runs and spent < max_seconds):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            call()
            end.record()
            end.synchronize()
            dt = start.elapsed_time(end) / 1000.0
            times.append(dt)
            spent += dt
    else:
        while len(times) < min_runs or (len(times) < max_runs and spent < max_seconds):
            t0 = time.perf_counter()
            call()
            dt = time.perf_counter() - t0
            times.append(dt)
            spent += dt
    return _summarise(times, warmup, dev, method, compile, peak)


def _summarise(times: list[float], warmup: int, device: str, method: str, compiled: bool, peak: int | None) -> Timing:
    ordered = sorted(times)
    if len(ordered) >= 4:
        q = statistics.quantiles(ordered, n=4)
        iqr = q[2] - q[0]
    else:
        iqr = ordered[-1] - ordered[0]
    return Timing(
        median_s=statistics.median(ordered),
        min_s=ordered[0],
        max_s=ordered[-1],
        iqr_s=iqr,
        runs=len(ordered),
        warmup=warmup,
        device=device,
        method=method,
        compiled=compiled,
        peak_memory_bytes=peak,
        times_s=tuple(times),
    )


# ----------------------------------------------------------------------------- environment


def environment(device: str | torch.device | None = "cpu") -> dict[str, Any]:
    """What a measurement depends on: torch version, threads, device name, CPU count, load,
    niceness."""
    env: dict[str, Any] = {
        "torch": str(torch.__version__),
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "cpu_count": os.cpu_count(),
        "device": _device_type(device),
    }
    try:
        env["load_average_1min"] = round(os.getloadavg()[0], 2)
        env["nice"] = os.nice(0)  # > 0: this process yields to others on a shared CPU
    except (OSError, AttributeError):
        pass
    if env["device"] == "cuda" and torch.cuda.is_available():
        env["device_name"] = torch.cuda.get_device_name(device)
        env["cuda"] = torch.version.cuda
    else:
        env["device_name"] = _cpu_name()
    return env


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def gflops_per_second(flops: int | float | None, seconds: float) -> float:
    """Achieved GFLOP/s, NaN when either is unknown or zero."""
    if not flops or not seconds or not math.isfinite(seconds):
        return math.nan
    return flops / seconds / 1e9
