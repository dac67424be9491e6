"""A whole Hugging Face Deformable DETR: transformers' deformable core against attnops, side by side.

One random-init ``DeformableDetrForObjectDetection`` (a ResNet backbone from its config, nothing
downloaded) and a copy of it routed with ``attnops.integrations.transformers.use_attnops``; the
two are timed interleaved in one process (one transformers run, one attnops run, ...), so a
change in machine load hits both alike, for the forward (eval, no_grad) and the forward +
backward (eval mode: no dropout, frozen batch norm; the loss sums logits and boxes). The ratio
is of the medians::

    python -m benchmarks.hf_deformable                                 # CPU, 2 threads, 320x320
    python -m benchmarks.hf_deformable --image 480 640 --backbone resnet50 --rounds 3
    python -m benchmarks.hf_deformable --device cuda --batch 4 --amp   # bf16 autocast

The model is built from its config, so transformers runs its own PyTorch core (``grid_sample``
per level): ``from_pretrained`` would also try the kernel hub's CUDA kernel on a GPU.
"""

from __future__ import annotations

import argparse
import copy
from contextlib import nullcontext
from typing import Any

import torch
import transformers

from attnops.integrations.transformers import deformable_modules, use_attnops
from attnops.timing import environment

from .common import interleaved_medians, positive_int, rel_err

__all__ = ["BACKBONES", "deformable_detr", "model_calls", "main"]

#: ResNet backbones by name: (layer type, widths, depths, stem width); "tiny" is the smoke test's
BACKBONES = {
    "tiny": ("basic", [8, 16, 16, 16], [1, 1, 1, 1], 8),
    "resnet18": ("basic", [64, 128, 256, 512], [2, 2, 2, 2], 64),
    "resnet50": ("bottleneck", [256, 512, 1024, 2048], [3, 4, 6, 3], 64),
}


#: transformers 4.x defaults to a pretrained timm ResNet-50; 5.x ignores these once a backbone_config is given
_NO_TIMM: dict[str, Any] = {"use_timm_backbone": False, "use_pretrained_backbone": False, "backbone": None}


def deformable_detr(
    backbone: str = "resnet18",
    d_model: int = 256,
    layers: int = 6,
    heads: int = 8,
    points: int = 4,
    levels: int = 4,
    queries: int = 300,
    ffn: int = 1024,
    seed: int = 0,
):
    """A random-init Deformable DETR (transformers' defaults unless given), in eval mode."""
    layer_type, widths, depths, stem = BACKBONES[backbone]
    stages: dict[str, Any] = {"out_features": ["stage2", "stage3", "stage4"]}  # strides 8, 16, 32
    resnet = transformers.ResNetConfig(
        layer_type=layer_type, hidden_sizes=widths, depths=depths, embedding_size=stem, **stages
    )
    config = transformers.DeformableDetrConfig(
        backbone_config=resnet,  # built from its config: random init, nothing downloaded
        **_NO_TIMM,
        d_model=d_model,
        encoder_layers=layers,
        decoder_layers=layers,
        encoder_attention_heads=heads,
        decoder_attention_heads=heads,
        encoder_ffn_dim=ffn,
        decoder_ffn_dim=ffn,
        encoder_n_points=points,
        decoder_n_points=points,
        num_feature_levels=levels,
        num_queries=queries,
        dropout=0.0,
    )
    torch.manual_seed(seed)
    return transformers.DeformableDetrForObjectDetection(config).eval()


def model_calls(model, pixel_values: torch.Tensor, amp: bool = False):
    """``(forward, forward_backward)`` closures of one model; both return ``(logits, boxes)``."""
    device = pixel_values.device.type
    autocast = torch.autocast(device, dtype=torch.bfloat16) if amp else nullcontext()

    def forward():
        with torch.no_grad(), autocast:
            out = model(pixel_values=pixel_values)
        return out.logits, out.pred_boxes

    def forward_backward():
        model.zero_grad(set_to_none=True)
        with autocast:
            out = model(pixel_values=pixel_values)
        (out.logits.float().sum() + out.pred_boxes.float().sum()).backward()
        return out.logits, out.pred_boxes

    return forward, forward_backward


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    parser.add_argument("--threads", type=positive_int, default=2, help="CPU threads (default 2)")
    parser.add_argument("--image", type=positive_int, nargs="+", default=[320], metavar="SIDE", help="H [W]")
    parser.add_argument("--batch", type=positive_int, default=1)
    parser.add_argument("--backbone", choices=list(BACKBONES), default="resnet18")
    parser.add_argument("--layers", type=positive_int, default=6, help="encoder and decoder layers each")
    parser.add_argument("--queries", type=positive_int, default=300)
    parser.add_argument("--points", type=positive_int, default=4)
    parser.add_argument("--impl", default="auto", help="attnops implementation (default auto)")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast")
    parser.add_argument("--rounds", type=positive_int, default=5)
    args = parser.parse_args(argv)
    if args.layers < 2:
        parser.error("--layers must be 2 or more: transformers 5.27 cannot tie one decoder layer's box head")
    if len(args.image) > 2:
        parser.error(f"--image takes H or H W, got {len(args.image)} numbers")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    height, width = (args.image * 2)[:2]
    torch.set_num_threads(args.threads)

    hf = deformable_detr(args.backbone, layers=args.layers, queries=args.queries, points=args.points)
    routed = copy.deepcopy(hf)
    use_attnops(routed, impl=args.impl)  # the route lives as long as the process
    hf.to(args.device)
    routed.to(args.device)
    pixel_values = torch.randn(args.batch, 3, height, width, generator=torch.Generator().manual_seed(0))
    pixel_values = pixel_values.to(args.device)
    calls = {
        "transformers": model_calls(hf, pixel_values, args.amp),
        "attnops": model_calls(routed, pixel_values, args.amp),
    }

    # the two agree; the first core's call tells the levels' sizes
    _, first_core, _ = next(deformable_modules(hf))
    shapes: list = []
    hook = first_core.register_forward_pre_hook(lambda _m, args: shapes.extend(args[2]) if not shapes else None)
    errors = [rel_err(a, b) for a, b in zip(calls["attnops"][0](), calls["transformers"][0]())]
    hook.remove()
    cores = sum(1 for _ in deformable_modules(routed))
    tokens = sum(h * w for h, w in shapes)

    env = environment(args.device)
    print(
        f"{env['device_name']}, torch {env['torch']}, transformers {transformers.__version__}, "
        + (
            f"{env['threads']} thread{'s' if env['threads'] != 1 else ''} (cpu_count {env['cpu_count']}, load {env.get('load_average_1min', '?')})"
            if args.device == "cpu"
            else f"CUDA {env.get('cuda')}"
        )
    )
    print(
        f"Deformable DETR, {args.backbone} backbone, {args.layers}+{args.layers} layers, d_model {hf.config.d_model}, "
        f"{hf.config.encoder_attention_heads} heads, {len(shapes)} levels, {args.points} points, "
        f"{args.queries} queries; {args.batch}x3x{height}x{width} ({tokens} encoder tokens), "
        + ("bf16 autocast" if args.amp else "fp32")
        + f", {cores} deformable cores; attnops impl={args.impl!r}; "
        f"outputs agree to rel. err. {max(errors):.1e}; median of {args.rounds} interleaved rounds"
    )
    print()
    print("| pass | transformers ms | attnops ms | attnops/transformers | speed-up |")
    print("|---|---:|---:|---:|---:|")
    for pass_, label in enumerate(("forward", "forward+backward")):
        med = interleaved_medians(
            {name: pair[pass_] for name, pair in calls.items()}, args.rounds, warmup=1, device=args.device
        )
        ratio = med["attnops"] / med["transformers"]
        print(
            f"| {label} | {med['transformers'] * 1e3:.1f} | {med['attnops'] * 1e3:.1f} | {ratio:.3f} | {1 / ratio:.2f}x |"
        )


if __name__ == "__main__":
    main()
