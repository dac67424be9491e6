"""PNG plots of a ``posehead report``: accuracy against speed, and cost per operator.

Uses matplotlib's object API with the Agg canvas (no pyplot, no display, no global state),
so it works in a headless job and inside tests.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from typing import TypeGuard

__all__ = ["plot_accuracy_vs_fps", "plot_cost", "plot_training_curves", "write_plots"]


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    return fig


def _finite(v: object) -> TypeGuard[int | float]:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def plot_accuracy_vs_fps(
    models: Sequence[dict], path: str, fps_of: Callable[[dict], dict | None], floor: dict | None = None
) -> str:
    """Scatter of AUC ADD(-S) (filled) and AUC ADD-S (hollow) against fps, one label per model;
    ``floor`` (the mean-pose predictor's accuracy) as dashed lines."""
    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    if floor:
        for key, style in (("auc_add_or_add_s", "--"), ("auc_add_s", ":")):
            if _finite(floor.get(key)):
                ax.axhline(
                    100 * floor[key],
                    color="grey",
                    linestyle=style,
                    linewidth=1,
                    label=f"mean-pose floor ({'ADD(-S)' if key == 'auc_add_or_add_s' else 'ADD-S'})",
                )
    label = None
    for i, m in enumerate(models):
        f = fps_of(m)
        acc = m.get("accuracy") or {}
        if f is None or not _finite(f.get("fps")):
            continue
        label = (
            f"fps ({f['device']}, {f['dtype']}, batch {f['batch']}, {f['threads']} threads)"
            if f["device"] == "cpu"
            else f"fps ({f['device']}, {f['dtype']}, batch {f['batch']})"
        )
        color = f"C{i % 10}"
        x = f["fps"]
        for key, filled in (("auc_add_or_add_s", True), ("auc_add_s", False)):
            y = acc.get(key)
            if _finite(y):
                ax.scatter(
                    [x],
                    [100 * y],
                    s=60,
                    color=color if filled else "none",
                    edgecolors=color,
                    label=m["key"] if filled else None,
                    zorder=3,
                )
        y = acc.get("auc_add_or_add_s")
        if _finite(y):
            ax.annotate(m["key"], (x, 100 * y), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlabel(label or "fps")
    ax.set_ylabel("AUC (%)  filled: ADD(-S), hollow: ADD-S")
    ax.set_title("accuracy vs speed")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    return path


def plot_cost(models: Sequence[dict], path: str) -> str:
    """Bar charts of forward GFLOPs (one image) and millions of parameters per model."""
    fig = _figure(max(6.4, 1.1 * len(models) + 2), 4.0)
    keys = [m["key"] for m in models]
    flops = [m["flops"]["total"] / 1e9 for m in models]
    params = [m["params"] / 1e6 for m in models]
    colors = [f"C{i % 10}" for i in range(len(models))]
    size = models[0]["flops"].get("image_size") if models else None
    for j, (values, title) in enumerate(
        (
            (flops, f"GFLOPs, one {size[0]}x{size[1]} image" if size else "GFLOPs"),
            (params, "parameters (millions)"),
        )
    ):
        ax = fig.add_subplot(1, 2, j + 1)
        bars = ax.bar(range(len(keys)), values, color=colors)
        ax.set_xticks(range(len(keys)))
        ax.set_xticklabels(keys, rotation=30, ha="right", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
        for b, v in zip(bars, values):
            ax.annotate(
                f"{v:.3g}", (b.get_x() + b.get_width() / 2, b.get_height()), ha="center", va="bottom", fontsize=7
            )
    fig.tight_layout()
    fig.savefig(path)
    return path


def plot_training_curves(logs: dict[str, list[dict]], path: str) -> str:
    """The training loss (log scale) against the optimiser step, one line per model; ``logs``
    maps a model's key to its ``train_log.jsonl`` records."""
    fig = _figure(6.4, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for i, (key, records) in enumerate(logs.items()):
        points = [(r["step"], r["loss"]) for r in records if _finite(r.get("loss")) and "step" in r]
        if points:
            ax.plot(*zip(*points), color=f"C{i % 10}", linewidth=1.2, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("training loss (Hungarian, all layers)")
    ax.set_title("training curves")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    return path


def write_plots(
    models: Sequence[dict], out: str, fps_of: Callable[[dict], dict | None], floor: dict | None = None
) -> dict[str, str]:
    """The plots into ``out``; returns ``{"accuracy_vs_fps": path, "flops_params": path}`` and, when
    a model was trained here (its ``training.checkpoint`` folder holds a log), ``"training_curves"``."""
    paths = {
        "accuracy_vs_fps": plot_accuracy_vs_fps(models, os.path.join(out, "accuracy_vs_fps.png"), fps_of, floor),
        "flops_params": plot_cost(models, os.path.join(out, "flops_params.png")),
    }
    logs = {}
    for m in models:
        ckpt = (m.get("training") or {}).get("checkpoint")
        log = os.path.join(os.path.dirname(ckpt), "train_log.jsonl") if ckpt else None
        if m.get("training", {}).get("source") == "trained" and log and os.path.isfile(log):
            with open(log) as f:
                logs[m["key"]] = [json.loads(line) for line in f if line.strip()]
    if logs:
        paths["training_curves"] = plot_training_curves(logs, os.path.join(out, "training_curves.png"))
    return paths
