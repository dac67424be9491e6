"""Whole-model fps of the posehead presets on one GPU: eager against CUDA graphs.

Run on the GPU machine, from the repository root: ``python -m benchmarks.gpu_models``
(about 3 minutes on an H100). For each configuration and preset, random-init weights, batch 1
(and the ``--batch`` given), bf16 autocast, inference (``no_grad``):

* ``eager``: the model called as is (every small launch paid in Python);
* ``graphs``: ``torch.compile(model, mode="reduce-overhead")`` — Inductor plus CUDA graphs,
  the flag ``posehead report --compile reduce-overhead`` uses.

Configurations: ``paper`` — the paper's size (d = 256, 6 + 6 layers, 480x640 images, model_b at
4 and 16 points), and ``benchmark`` — ``posehead.BENCHMARK`` (the size of the reference weights
and of the per-model report, whose CPU fps the GPU figure is compared with). Each figure is the
median of timed runs after warm-up (``posehead.measure.measure_fps``); a configuration that fails
(compile error, out of memory) is printed and the rest goes on. The markdown table comes last;
``--json PATH`` writes every figure. ``--dry-run`` (or ``BENCH_DRY_RUN=1``) runs tiny shapes on the CPU, eager only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import traceback

import torch

from posehead import BENCHMARK, build_model
from posehead.measure import measure_fps

from .common import positive_float, positive_int

PRESETS = ("baseline", "model_a", "model_b", "model_c")


def _configs(dry_run: bool) -> list[tuple[str, str, dict]]:
    """(configuration name, preset, build_model overrides)."""
    if dry_run:
        tiny: dict = dict(d_model=32, n_heads=2, ffn_dim=32, encoder_layers=1, decoder_layers=1, num_objects=4)
        tiny["image_size"] = (64, 96)
        return [("tiny", p, dict(tiny)) for p in PRESETS]
    paper: list[tuple[str, str, dict]] = [("paper", p, {}) for p in PRESETS]
    paper.insert(3, ("paper P16", "model_b", {"n_points": 16}))
    bench = [("benchmark", p, dict(BENCHMARK)) for p in PRESETS]
    return paper + bench


def _camera(B: int, H: int, W: int, device: str) -> torch.Tensor:
    """YCB-V's camera scaled to (H, W): ``(B, 3, 3)``."""
    K = torch.tensor([[1066.8 * W / 640, 0.0, 313.0 * W / 640], [0.0, 1067.5 * H / 480, 241.3 * H / 480], [0, 0, 1]])
    return K.expand(B, 3, 3).contiguous().to(device)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=positive_int, default=8, help="the second batch size (default 8; 1: batch 1 only)")
    p.add_argument(
        "--seconds", type=positive_float, default=1.0, help="timed seconds per figure (default 1; a dry run 0.2)"
    )
    p.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float16", "float32"])
    p.add_argument("--modes", default="eager,graphs", help="comma-separated: eager, graphs (default both)")
    p.add_argument("--configs", default="paper,paper P16,benchmark", help="comma-separated subset (default all)")
    p.add_argument("--presets", default=",".join(PRESETS), help="comma-separated subset (default all four)")
    p.add_argument("--json", default=None, help="write every figure to this file")
    p.add_argument("--dry-run", action="store_true", help="tiny shapes on the CPU, eager only")
    a = p.parse_args(argv)
    a.dry_run = a.dry_run or os.environ.get("BENCH_DRY_RUN") == "1"
    device = "cpu" if a.dry_run else "cuda"
    if device == "cuda" and not torch.cuda.is_available():
        p.error("no CUDA device; use --dry-run on a CPU")
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    for m in modes:
        if m not in ("eager", "graphs"):
            p.error(f"--modes: expected eager and/or graphs, got {m!r}")
    if a.dry_run:
        modes = ["eager"]
    dtype = "float32" if a.dry_run else a.dtype
    seconds = 0.2 if a.dry_run else a.seconds
    name = torch.cuda.get_device_name() if device == "cuda" else platform.processor() or platform.machine()
    print(f"# posehead fps · {name} · torch {torch.__version__} · {dtype}", flush=True)
    rows = []
    batches = (1,) if a.batch == 1 else (1, a.batch)
    t0 = time.perf_counter()
    configs = {c.strip() for c in a.configs.split(",")} | {"tiny"}
    presets = {q.strip() for q in a.presets.split(",")}
    known_configs = {name for name, _, _ in _configs(False)}
    if configs - known_configs - {"tiny"}:
        p.error(
            f"--configs: expected names of {sorted(known_configs)}, got {sorted(configs - known_configs - {'tiny'})}"
        )
    if presets - set(PRESETS):
        p.error(f"--presets: expected names of {list(PRESETS)}, got {sorted(presets - set(PRESETS))}")
    for cfg_name, preset, overrides in _configs(a.dry_run):
        if cfg_name not in configs or preset not in presets:
            continue
        torch.manual_seed(0)
        model = build_model(preset, **overrides).to(device).eval()
        H, W = model.config.image_size
        for mode in modes:
            runner = model if mode == "eager" else torch.compile(model, mode="reduce-overhead")
            for B in batches:
                x = torch.rand(B, 3, H, W, device=device)
                K = _camera(B, H, W, device)
                row = dict(config=cfg_name, preset=preset, mode=mode, batch=B, dtype=dtype, size=[H, W])
                try:
                    r = measure_fps(runner, x, K, device, dtype, seconds)  # type: ignore[arg-type]
                    row.update(fps=r["fps"], median_ms=1e3 * r["median_s"])
                except Exception as e:  # one failure must not cost the other figures
                    row.update(error=f"{type(e).__name__}: {str(e).splitlines()[0][:200]}")
                    traceback.print_exc(limit=3)
                rows.append(row)
                shown = f"{row['fps']:.1f} fps" if "fps" in row else row["error"]
                print(
                    f"  {cfg_name:10s} {preset:9s} {mode:6s} b{B}: {shown}  ({time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )
            torch._dynamo.reset()
        del model
        if device == "cuda":
            torch.cuda.empty_cache()
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(device=name, torch=torch.__version__, rows=rows), f, indent=1)
    print("\n| config | preset | mode | " + " | ".join(f"fps b{b}" for b in batches) + " |")
    print("|---|---|---|" + "---:|" * len(batches))
    seen: dict[tuple, dict] = {}
    for r in rows:
        seen.setdefault((r["config"], r["preset"], r["mode"]), {})[r["batch"]] = r
    for (cfg_name, preset, mode), by_b in seen.items():
        cells = [f"{by_b[b]['fps']:.1f}" if "fps" in by_b.get(b, {}) else "failed" for b in batches]
        print(f"| {cfg_name} | {preset} | {mode} | " + " | ".join(cells) + " |")
    return 0 if all("fps" in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
