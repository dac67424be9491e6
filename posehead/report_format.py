"""Writing a ``posehead report``: ``report.md`` (the paper's table, then the details),
``report.json`` (every number with its settings) and the PNG plots (``posehead.plots``).

Both files are replaced atomically, so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
import os

from . import plots
from .report_settings import QUICK, jsonable

__all__ = [
    "METRICS_TEXT",
    "PAPER_RANKING",
    "breakdown_lines",
    "floor_ratio",
    "format_markdown",
    "main_fps",
    "onnxruntime_notes",
    "ort_fps_record",
    "ort_fps_text",
    "pct_text",
    "ranking_lines",
    "write_report",
]

#: The metrics, in two sentences (the YCB-Video toolbox's definitions, as ``posehead.metrics``).
METRICS_TEXT = (
    "**ADD** is the mean distance between the object's model points under the predicted and the true pose, "
    "**ADD-S** the mean distance from each predicted point to the nearest true one (so symmetric objects are not "
    "penalised for an equivalent pose), and **ADD(-S)** uses ADD-S for the symmetric classes and ADD for the rest; "
    "**AUC** is the area under the accuracy-threshold curve for thresholds from 0 to 10 cm, in %, and "
    "**ADD(-S) < 0.1d** the share of instances whose ADD(-S) is under a tenth of the object's diameter."
)

#: The paper's ranking on YCB-V (Periyasamy, Tsaturyan, Behnke): accuracy and speed, best first.
PAPER_RANKING = {
    "accuracy": "model_b first, baseline (YOLOPose) last",
    "note": "Model-B (multi-resolution deformable attention with query aggregation) is the most accurate and "
    "YOLOPose (the baseline) the least; YOLOPose runs faster (41.8 fps against 25.9 fps for Model-B with "
    "16 points, on an A100)",
}


def pct_text(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.1f}"


def _add_s_pair(acc: dict | None) -> str:
    """``"AUC ADD-S / AUC ADD(-S)"`` of an accuracy record, or ``"-"``."""
    return f"{pct_text(acc['auc_add_s'])} / {pct_text(acc['auc_add_or_add_s'])}" if acc else "-"


def _flops_text(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v / 1e9:.3g} G" if v >= 1e9 else f"{v / 1e6:.3g} M"


def _params_text(v: int | None) -> str:
    if v is None:
        return "-"
    return f"{v / 1e6:.3g} M" if v >= 1e6 else f"{v / 1e3:.3g} k"


def main_fps(entry: dict) -> dict | None:
    """The fps figure of the main table: CUDA batch 1 when measured, else CPU batch 1."""
    fps = entry.get("fps") or []
    cuda = [f for f in fps if f["device"] == "cuda" and f["batch"] == 1]
    cpu = [f for f in fps if f["device"] == "cpu" and f["batch"] == 1]
    return (cuda or cpu or [None])[0]


#: What an ONNX Runtime cell without a figure shows (the footnote says why).
NOT_MEASURED = "–"


def ort_fps_record(entry: dict, batch: int) -> dict | None:
    """The ONNX Runtime CPU fps record of ``entry`` at ``batch``, or None."""
    ort = entry.get("onnxruntime") or {}
    return next((f for f in ort.get("fps") or [] if f["batch"] == batch), None)


def ort_fps_text(entry: dict, batch: int) -> str:
    """The ONNX Runtime CPU fps at ``batch`` as a table cell; ``–`` without one."""
    f = ort_fps_record(entry, batch)
    return f"{f['fps']:.1f}" if f else NOT_MEASURED


def onnxruntime_notes(models: list) -> list[str]:
    """One line per reason some models have no ONNX Runtime figures (onnxruntime not installed,
    the export failed, a record from before the column), naming those models."""
    why: dict[str, list[str]] = {}
    for m in models:
        ort = m.get("onnxruntime")
        if ort and ort.get("status") == "done":
            continue
        reason = (ort or {}).get("reason") or "not measured (a record from before the ONNX Runtime column)"
        why.setdefault(reason, []).append(m["key"])
    return [f"ONNX Runtime CPU {NOT_MEASURED} ({', '.join(keys)}): {reason}" for reason, keys in why.items()]


def _ort_sentence(done: list) -> str:
    """The fps bullet's sentence on the ONNX Runtime figures."""
    measured = [m["onnxruntime"] for m in done if (m.get("onnxruntime") or {}).get("status") == "done"]
    if not measured:
        return "ONNX Runtime CPU: none measured (see the note under the table)."
    worst = max(r["export"]["max_abs_diff"] for r in measured)
    return (
        f"ONNX Runtime CPU: the same timing of the model exported to ONNX (posehead export: opset "
        f"{measured[0]['export']['opset']}, deformable attention as GridSample, dense attention as MatMul/Softmax, "
        "whatever implementation a row names) in onnxruntime "
        f"{measured[0]['version']} (CPUExecutionProvider, intra-op threads = the torch threads), float32; "
        f"its outputs matched PyTorch's on random batches within {worst:.1e} (max abs difference)."
    )


def format_markdown(report: dict) -> str:
    s = report["settings"]
    ds = s["dataset"]
    env = s["environment"]
    done = [m for m in report["models"] if m.get("status") == "done"]
    ort = "onnxruntime_fps" in s  # reports written before the ONNX Runtime column render without it
    lines = [f"# posehead report{' (--quick)' if s.get('quick') else ''}", ""]
    budget = " or ".join(
        x
        for x in (
            f"{s['minutes_per_model']:g} min (wall clock, evaluation excluded)" if s.get("minutes_per_model") else "",
            f"{s['steps_per_model']} optimiser steps" if s.get("steps_per_model") else "",
        )
        if x
    ) or (
        "none: the reference weights (posehead/weights), see the train steps below"
        if s.get("pretrained")
        else "none (checkpoints)"
    )
    if ds.get("synthetic"):
        data_name = (
            "the embedded synthetic benchmark" if ds.get("default") else "a synthetic dataset"
        ) + f" (posehead.data.synthetic, `{ds['root']}`)"
    else:
        data_name = f"BOP dataset `{ds['root']}`"
    fps_dev = "CUDA" if any((main_fps(m) or {}).get("device") == "cuda" for m in done) else "CPU"
    ho = ds.get("holdout")
    holdout_head = f"seed-{ho['seed']} test: ADD-S / ADD(-S)" if ho else "other-seed test"
    holdout_note = (
        f"Seed-{ho['seed']} test: the same metrics on {ho['test_images']} test images rendered from "
        f"another seed (`{ho['root']}`)."
        if ho
        else ""
    )
    lines += [
        f"{s['date']}; torch {env['torch']}; git {s.get('git_commit') or '?'}; "
        f"training on {s['train_device']}; total wall time {report['wall_seconds'] / 60:.1f} min.",
        "",
        f"- **Data**: {data_name}: {ds['train_images']} training images ({ds['train_split']}), accuracy on "
        f"{ds['eval_images']} of {ds['test_images']} `{ds['test_split']}` images, {ds['image_size'][0]}x{ds['image_size'][1]} "
        f"pixels, {len(ds['classes'])} classes.",
        (
            f"- **Training**: {budget}; "
            if s.get("pretrained")
            else f"- **Training budget**: {budget} per model, batch {s['batch_size']}, "
            f"AdamW lr {s['lr']:g}, warm-up {s['warmup_steps']} steps, seed {s['seed']}"
            + "".join(
                f", {what} {json.dumps(s[key])}"
                for key, what in (("loss_weights", "loss weights"), ("matcher_costs", "matcher costs"))
                if s.get(key)
            )
            + "; "
        )
        + f"model overrides {json.dumps(s['model_overrides']) if s['model_overrides'] else 'none (paper sizes)'}.",
        f"- **CPU**: {env['device_name']}, {env['threads']} torch thread(s) of {env['cpu_count']} cores"
        f"{'; shared with other jobs while measuring (load average ' + str(env.get('load_average_1min')) + ' at the start), so CPU times are noisy' if env.get('load_average_1min', 0) and env.get('load_average_1min', 0) > 0.5 * env['cpu_count'] else ''}.",
    ]
    if s.get("cuda"):
        lines.append(
            f"- **GPU**: {s['cuda']['device_name']} (CUDA {s['cuda'].get('cuda')}), fps in "
            f"{s['cuda_dtype']} autocast and float32."
        )
    if s.get("quick"):
        used = {k: s.get(k, v) for k, v in QUICK.items() if k != "model_overrides"}  # with any overrides
        lines.append(
            f"- **--quick settings**: {', '.join(f'{k}={v}' for k, v in used.items())}"
            f"; model {json.dumps(QUICK['model_overrides'])} (the benchmark configuration, "
            "posehead.models.BENCHMARK, the same for every preset)."
        )
    end_load = report.get("load_average_end")
    if env.get("nice"):
        lines.append(
            f"- The run was niced ({env['nice']}) on a CPU shared with other jobs; load average "
            f"{env.get('load_average_1min')} at the start, {end_load} at the end."
        )
    lines += [
        f"- **FLOPs**: one forward pass of one {ds['image_size'][0]}x{ds['image_size'][1]} image, 2 x multiply-adds "
        "(FlopCounterMode; deformable sampling by the attnops.flops formula where the implementation is invisible to it).",
        f"- **fps**: images/s of `model(images, K)` in eval mode under no_grad, median of >= 5 timed runs after "
        f"2 warm-up runs; main table: {fps_dev} batch 1{', float32' if fps_dev == 'CPU' else ', ' + s['cuda_dtype']}"
        + (f" (PyTorch). {_ort_sentence(done)}" if ort else "."),
        "",
        "",
        METRICS_TEXT,
        "",
        f"| model | attention | AUC ADD-S | AUC ADD(-S) | ADD(-S) < 0.1d | × floor | {holdout_head} | params | FLOPs | "
        f"fps ({fps_dev}, batch 1) |" + (" fps (ONNX Runtime CPU, batch 1) |" if ort else ""),
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if ort else ""),
    ]
    for m in report["models"]:
        if m.get("status") != "done":
            why = m.get("status", "?") + (f": {m['error']}" if m.get("error") else "")
            lines.append(f"| {m['key']} | {m.get('attention', '-')} | ({why}) | - | - | - | - |")
            continue
        acc, f = m["accuracy"], main_fps(m)
        fps_text = f"{f['fps']:.1f}" if f else "-"
        ratio = floor_ratio(m, report.get("floor"))
        mark = "" if ratio is None or ratio > 1 else " (**below the floor**)"
        holdout = m.get("holdout")
        lines.append(
            f"| {m['key']} | {m['attention']} | {pct_text(acc['auc_add_s'])}{mark} | "
            f"{pct_text(acc['auc_add_or_add_s'])} | {pct_text(acc.get('accuracy_add_or_add_s_01d'))} | "
            f"{'-' if ratio is None else f'{ratio:.1f}×'} | "
            f"{_add_s_pair(holdout)} | "
            f"{_params_text(m['params'])} | {_flops_text(m['flops']['total'])} | {fps_text} |"
            + (f" {ort_fps_text(m, 1)} |" if ort else "")
        )
    if report.get("floor"):
        fl = report["floor"]
        ho = fl.get("holdout")
        lines.append(
            f"| *mean training pose* | *none (the floor a model must clear)* | {pct_text(fl['auc_add_s'])} | "
            f"{pct_text(fl['auc_add_or_add_s'])} | {pct_text(fl.get('accuracy_add_or_add_s_01d'))} | 1.0× | "
            f"{_add_s_pair(ho)} | - | - | - |" + (" - |" if ort else "")
        )
    lines += ["", "× floor: AUC of ADD-S over the mean-pose floor's. " + holdout_note, ""]
    if ort and onnxruntime_notes(done):
        lines += [f"- {note}" for note in onnxruntime_notes(done)] + [""]
    lines += ranking_lines(done, report.get("floor"), fps_dev)
    if done:
        # ONNX Runtime columns at the PyTorch CPU batches, beside PyTorch's
        ort_batches = (
            [f["batch"] for f in done[0]["fps"] if f["device"] == "cpu" and f["dtype"] == "float32"] if ort else []
        )
        headers = [_fps_header(f) for f in done[0]["fps"]] + [f"fps ONNX Runtime cpu float32 b{b}" for b in ort_batches]
        lines += [
            "## Details",
            "",
            "| model | ADD(-S) < 0.1d | detected | train steps | train min | final loss | "
            + " | ".join(headers)
            + " | impl (CPU auto) |",
            "|---|---|---|---|---|---|" + "---|" * len(headers) + "---|",
        ]
        for m in done:
            acc, tr = m["accuracy"], m["training"]
            fps_cells = " | ".join([f"{f['fps']:.1f}" for f in m["fps"]] + [ort_fps_text(m, b) for b in ort_batches])
            impls = ", ".join(f"{k}={v}" for k, v in m["auto_implementations"]["cpu"].items())
            loss = tr.get("final_loss")
            lines.append(
                f"| {m['key']} | {pct_text(acc['accuracy_add_or_add_s_01d'])} | {pct_text(acc['detected_fraction'])} | "
                f"{tr['steps']} | {tr['minutes']:.2f} | {'-' if loss is None else f'{loss:.3g}'} | "
                f"{fps_cells} | {impls} |"
            )
        lines += [
            "",
            "fps columns: device, dtype, batch; CPU threads as above. Every number with its settings is "
            "in report.json.",
            "",
        ]
        lines += breakdown_lines(done, report.get("floor"))
        lines += [
            "![accuracy vs fps](accuracy_vs_fps.png)",
            "",
            "![FLOPs and parameters](flops_params.png)",
            "",
        ]
        if any(m["training"].get("source") == "trained" for m in done):
            lines += ["![training curves](training_curves.png)", ""]
    for note in s.get("notes") or []:
        lines.append(f"- note: {note}")
    return "\n".join(lines).rstrip() + "\n"


def breakdown_lines(done: list, floor: dict | None) -> list[str]:
    """The table of what each model's error is made of (``EvaluationResult.breakdown_summary``),
    or nothing for records written before it existed."""
    rows = [(m["key"], m["accuracy"]) for m in done] + ([("*mean training pose*", floor)] if floor else [])
    rows = [(k, a) for k, a in rows if a and "auc_add_or_add_s_true_rotation" in a]
    if not rows:
        return []

    def num(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    lines = [
        "## What the error is made of",
        "",
        "AUC ADD(-S) as predicted, then with the ground-truth rotation or translation put in its place; "
        "median errors over the detected instances (rotation: non-symmetric objects only).",
        "",
        "| model | AUC ADD(-S) | with true rotation | with true translation | rotation error (°) | "
        "translation error across / along the axis (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for key, a in rows:
        lines.append(
            f"| {key} | {pct_text(a['auc_add_or_add_s'])} | {pct_text(a.get('auc_add_or_add_s_true_rotation'))} | "
            f"{pct_text(a.get('auc_add_or_add_s_true_translation'))} | {num(a.get('median_rotation_error_deg'))} | "
            f"{num(a.get('median_translation_error_xy_mm'))} / {num(a.get('median_translation_error_z_mm'))} |"
        )
    return lines + [""]


def floor_ratio(entry: dict, floor: dict | None) -> float | None:
    """``entry``'s AUC of ADD-S over the mean-pose floor's, or None."""
    a = (entry.get("accuracy") or {}).get("auc_add_s")
    b = (floor or {}).get("auc_add_s")
    if a is None or not b or not math.isfinite(a):
        return None
    return a / b


def ranking_lines(done: list, floor: dict | None, fps_dev: str) -> list[str]:
    """The measured ranking (accuracy and fps, presets only) beside the paper's."""
    presets = [m for m in done if m["key"] == m["preset"]]
    if len(presets) < 2:
        return []
    by_acc = sorted(presets, key=lambda m: -(m["accuracy"]["auc_add_s"] or 0.0))
    by_fps = sorted(presets, key=lambda m: -((main_fps(m) or {}).get("fps") or 0.0))
    return [
        "**Ranking**, best first:",
        "",
        "| | by AUC of ADD-S | by fps (" + fps_dev + ", batch 1) |",
        "|---|---|---|",
        "| measured here | "
        + " > ".join(m["key"] for m in by_acc)
        + " | "
        + " > ".join(m["key"] for m in by_fps)
        + " |",
        "| the paper (YCB-V) | " + PAPER_RANKING["accuracy"] + " | baseline > model_b |",
        "",
        f"The paper: {PAPER_RANKING['note']}.",
        "",
    ]


def _fps_header(f: dict) -> str:
    return f"fps {f['device']} {f['dtype']} b{f['batch']}"


def write_report(report: dict, out: str) -> dict[str, str]:
    """Write report.json, report.md and the plots into ``out``; returns their paths."""
    os.makedirs(out, exist_ok=True)
    paths = {"json": os.path.join(out, "report.json"), "md": os.path.join(out, "report.md")}
    for key, text in (
        ("json", json.dumps(jsonable(report), indent=1, default=float, allow_nan=False)),
        ("md", format_markdown(report)),
    ):
        tmp = paths[key] + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, paths[key])  # a reader never sees half a file
    done = [m for m in report["models"] if m.get("status") == "done"]
    if done:
        paths.update(plots.write_plots(done, out, main_fps, report.get("floor")))
    return paths
