"""Model-level micro-benchmark: inference speed of every posehead preset at a tiny size.

One ``model(images, K)`` call (eval mode, no_grad) per round, batch 1 and batch 4, on a
96x128 image (the embedded synthetic benchmark's size) with a small width (d_model 64,
2 + 2 layers), on the CPU in float32 and, when present, on CUDA in bf16 autocast. Parameters
and FLOPs (``posehead.measure.count_model_flops``) go into ``extra_info``; fps is
``batch / mean`` of the benchmark's statistics. ``posehead report`` measures the same thing
for trained models, at any size::

    pytest benchmarks/test_bench_models.py --benchmark-group-by=group --benchmark-columns=median,iqr,rounds
"""

from __future__ import annotations

import pytest
import torch

import posehead
from posehead.measure import count_model_flops
from posehead.models import PRESET_ORDER

TINY = dict(
    d_model=64,
    n_heads=4,
    ffn_dim=128,
    encoder_layers=2,
    decoder_layers=2,
    num_objects=10,
    stem_channels=16,
    dropout=0.0,
    num_classes=8,
)
IMAGE_SIZE = (96, 128)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _inputs(batch: int, device: str):
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(batch, 3, *IMAGE_SIZE, generator=gen)
    H, W = IMAGE_SIZE
    K = torch.tensor([[1.07 * W, 0.0, W / 2], [0.0, 1.07 * W, H / 2], [0.0, 0.0, 1.0]]).expand(batch, 3, 3)
    return images.to(device), K.contiguous().to(device)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("preset", PRESET_ORDER)
def test_model_forward(benchmark, preset, batch, device):
    torch.manual_seed(0)
    model = posehead.build_model(preset, image_size=IMAGE_SIZE, **TINY).eval()
    images, K = _inputs(batch, device)
    flops = count_model_flops(model, images[:1].cpu(), K[:1].cpu())
    model.to(device)
    amp = torch.bfloat16 if device == "cuda" else None

    def forward():
        with torch.no_grad(), torch.autocast(device, dtype=amp, enabled=amp is not None):
            out = model(images, K)
        if device == "cuda":
            torch.cuda.synchronize()
        return out

    benchmark.group = f"models tiny {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]} {device} batch {batch}"
    benchmark.extra_info.update(
        preset=preset,
        batch=batch,
        device=device,
        dtype="bfloat16 autocast" if amp else "float32",
        image_size=list(IMAGE_SIZE),
        params=sum(p.numel() for p in model.parameters()),
        flops_per_image=flops["total"],
        flops_method=flops["method"],
        threads=torch.get_num_threads(),
        attention=model.config.encoder + " enc / " + model.config.decoder_cross_attention + " dec",
    )
    out = benchmark(forward)
    assert out["pred_rotation"].shape == (batch, TINY["num_objects"], 3, 3)
    assert torch.isfinite(out["pred_translation"].float()).all()
