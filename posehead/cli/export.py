"""``posehead export``: a pose model as an ONNX graph, checked in ONNX Runtime (``posehead.export``).

posehead export --preset model_b --pretrained --onnx model_b.onnx
posehead export --checkpoint runs/b/last.pt --onnx runs/b/model.onnx
"""

from __future__ import annotations

import argparse
import sys
from typing import cast

from ..checkpoint import CheckpointError, build_model_from_checkpoint, load_checkpoint
from ..export import OnnxCheckError, OnnxExportError, OnnxUnavailableError, export_onnx
from ..measure import git_commit
from ..models import BENCHMARK, PoseHeadModel, build_model, list_presets, weights_path
from . import args as shared

__all__ = ["DESCRIPTION", "HELP", "add_arguments", "run"]


HELP = "export a model to ONNX (batch dynamic), checked against PyTorch in ONNX Runtime"
DESCRIPTION = (
    "Export a preset at the benchmark configuration (random weights, --pretrained: the reference weights) "
    "or a posehead train checkpoint to an ONNX file (opset 18; deformable attention as GridSample). The "
    "graph takes images (batch, 3, H, W) in [0, 1] and K (batch, 3, 3) at one image size, and returns the "
    "model's outputs by name (pred_logits, ..., aux_outputs.0.pred_logits, ...). Before the file is written, "
    "ONNX Runtime's outputs are compared with PyTorch's on random batches; the max abs difference is printed. "
    "Needs the optional extra: pip install 'attnops-posehead[onnx]'."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preset",
        choices=list_presets(),
        default=None,
        help="the model, built at the benchmark configuration (required unless --checkpoint)",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--pretrained", action="store_true", help="load the preset's reference weights (posehead/weights)")
    src.add_argument("--checkpoint", metavar="CKPT", help="a last.pt written by posehead train (its own config)")
    p.add_argument("--onnx", required=True, metavar="PATH", help="the .onnx file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing PATH (refused without it)")
    shared.add_image_size_argument(
        p,
        help="the graph's image HEIGHTxWIDTH (fixed in the graph; default: 96x128 for a preset; for a "
        "checkpoint the --image-size it was trained at, else its model config's image_size)",
    )


def _model(args: argparse.Namespace) -> tuple[PoseHeadModel, tuple[int, int] | None, dict[str, str]]:
    """The model to export, its image size (None: its config's) and its provenance."""
    if args.checkpoint:
        ckpt = load_checkpoint(args.checkpoint)
        preset = ckpt["model_config"]["preset"]
        if args.preset and args.preset != preset:
            raise ValueError(f"{args.checkpoint} holds a {preset} model, not {args.preset}; drop --preset")
        model = cast(PoseHeadModel, build_model_from_checkpoint(ckpt, args.checkpoint))
        trained = ckpt.get("config", {}).get("image_size")  # the size it was trained at
        size = (int(trained[0]), int(trained[1])) if trained else None
        return (
            model,
            size,
            {"posehead.preset": preset, "posehead.weights": f"checkpoint {args.checkpoint} (step {ckpt['step']})"},
        )
    if not args.preset:
        raise ValueError(
            "name the model: --preset PRESET (with --pretrained for its reference weights) or --checkpoint"
        )
    if args.pretrained:
        model = build_model(args.preset, pretrained=True)
        weights = f"reference weights {weights_path(args.preset)}"
    else:
        model = build_model(args.preset, **BENCHMARK)
        weights = "random (no --pretrained or --checkpoint)"
    return model, None, {"posehead.preset": args.preset, "posehead.weights": weights}


def run(args: argparse.Namespace) -> int:
    try:
        model, size, provenance = _model(args)
        if args.image_size:
            size = args.image_size
        provenance["posehead.command"] = getattr(args, "command_line", "posehead export")
        provenance["posehead.commit"] = git_commit() or "?"
        result = export_onnx(model, args.onnx, image_size=size, overwrite=args.overwrite, metadata=provenance)
    except (ValueError, FileNotFoundError, FileExistsError, CheckpointError, OnnxUnavailableError) as e:
        print(f"posehead export: error: {e}", file=sys.stderr)
        return 2
    except (OnnxExportError, OnnxCheckError) as e:
        print(f"posehead export: failed: {e}", file=sys.stderr)
        return 1
    h, w = result.image_size
    print(
        f"wrote {result.path}: {provenance['posehead.preset']}, {provenance['posehead.weights']}; "
        f"{result.size_bytes / 1e6:.1f} MB, {result.nodes} nodes, opset {result.opset}, "
        f"images (batch, 3, {h}, {w}), exported in {result.export_seconds:.0f} s"
    )
    print(f"outputs: {', '.join(result.output_names)}")
    print(result.check.summary())
    return 0
