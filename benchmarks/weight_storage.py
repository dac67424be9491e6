"""The reference weights stored two ways, float16 and int8, scored side by side on this CPU.

Each preset's weights in ``posehead/weights`` are written again with
``save_pretrained(..., storage="int8")`` (int8 matrices and kernels, a float32 scale per output
channel) into a temporary folder, both are loaded with ``load_pretrained`` and evaluated on the
embedded benchmark's test split; the table gives AUC ADD-S / AUC ADD(-S) / ADD(-S) < 0.1d and
each file's bytes::

    python -m benchmarks.weight_storage
    python -m benchmarks.weight_storage --presets model_b --max-images 20
"""

from __future__ import annotations

import argparse
import os
import tempfile

import torch

from attnops.timing import environment
from posehead import BENCHMARK, list_presets
from posehead.data import BOPDataset, ensure_default_dataset
from posehead.evaluation import evaluate_model
from posehead.models import build_model, load_pretrained, pretrained_provenance, save_pretrained, weights_path

#: the provenance keys save_pretrained writes itself
_OWN_KEYS = ("format", "preset", "config", "storage")


def _score(preset: str, weights_dir: str | None, dataset: BOPDataset, max_images: int | None) -> str:
    model = build_model(preset, **BENCHMARK)
    load_pretrained(model, preset, weights_dir)
    s = evaluate_model(model.eval(), dataset, max_images=max_images, progress=False).summary()
    return (
        f"{100 * s['auc_add_s']:.1f} / {100 * s['auc_add_or_add_s']:.1f} / {100 * s['accuracy_add_or_add_s_01d']:.1f}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default=",".join(list_presets()), help="comma-separated (default: all four)")
    p.add_argument("--max-images", type=int, default=None, help="evaluate on the first N test images (default all)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    env = environment()
    print(f"reference weights, float16 against int8 storage · {env['device_name']} · torch {env['torch']} · 1 thread")
    dataset = BOPDataset(ensure_default_dataset(progress=False), "test")
    print("| preset | float16 | int8 | bytes float16 | bytes int8 |\n|---|---|---|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets.split(","):
            model = build_model(preset, pretrained=True)
            record = {k: v for k, v in pretrained_provenance(preset).items() if k not in _OWN_KEYS}
            int8_pt, _ = save_pretrained(model, preset, record, tmp, storage="int8")
            half, int8 = _score(preset, None, dataset, args.max_images), _score(preset, tmp, dataset, args.max_images)
            sizes = os.path.getsize(weights_path(preset)), os.path.getsize(int8_pt)
            print(f"| {preset} | {half} | {int8} | {sizes[0]} | {sizes[1]} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
