"""The training loader with and without ``--cache-images``, side by side on this CPU.

The embedded benchmark's training split (``posehead.BENCHMARK``'s 96x128 images) as
``BOPDataset`` decodes it, against ``posehead.data.memory_cache.InMemoryDataset`` (what
``posehead train --cache-images`` trains from), alternating in each round: milliseconds an item
in this process, and shuffled batches a second through a ``DataLoader`` with 1 and 2 workers::

    python -m benchmarks.loader_cpu
    python -m benchmarks.loader_cpu --images 4000 --batch-size 256 --batches 12 --rounds 2

The dataset is rendered (or found in the cache) by ``posehead.data.ensure_default_dataset``.
The table is headed by the CPU model and load.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from torch.utils.data import DataLoader

from attnops.timing import environment
from posehead.data import BOPDataset, collate, ensure_default_dataset
from posehead.data.memory_cache import InMemoryDataset
from posehead.data.synthetic import DEFAULT_CONFIG


def ms_per_item(dataset, items: int) -> float:
    t0 = time.perf_counter()
    for i in range(items):
        dataset[i % len(dataset)]
    return (time.perf_counter() - t0) / items * 1e3


def batches_per_second(dataset, workers: int, batch_size: int, batches: int) -> float:
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(0),
    )
    it = iter(loader)
    next(it)  # the workers' start and first batch are not timed
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=4000, help="training images of the embedded benchmark")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--batches", type=int, default=12, help="timed batches per loader")
    p.add_argument("--items", type=int, default=1000, help="timed in-process items")
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args(argv)
    if args.images < args.batch_size * (args.batches + 1):
        p.error(f"--images must be at least batch size x (batches + 1) = {args.batch_size * (args.batches + 1)}")
    torch.set_num_threads(1)
    root = ensure_default_dataset(config=dataclasses.replace(DEFAULT_CONFIG, train_images=args.images))
    decoded = BOPDataset(root, "train_synt", image_size=DEFAULT_CONFIG.size, skip_empty=True)
    t0 = time.perf_counter()
    cached = InMemoryDataset(decoded, workers=2, progress=False)
    env = environment("cpu")
    print(
        f"CPU {env['device_name']}, {env['cpu_count']} cores, load {env.get('load_average_1min')}, torch {env['torch']}, "
        f"1 torch thread; {len(decoded)} images of {tuple(cached.images.shape[1:])}; cache filled in "
        f"{time.perf_counter() - t0:.1f} s by 2 workers, {cached.nbytes / 2**20:.0f} MiB of {cached.images.dtype}"
    )
    print("\n| round | | decoded | cached | ratio |\n|---|---|---:|---:|---:|")
    for r in range(args.rounds):
        a, b = ms_per_item(decoded, args.items), ms_per_item(cached, args.items)
        print(f"| {r} | ms an item, in-process | {a:.3f} | {b:.3f} | {a / b:.1f}× |")
        for w in (1, 2):
            a = batches_per_second(decoded, w, args.batch_size, args.batches)
            b = batches_per_second(cached, w, args.batch_size, args.batches)
            print(f"| {r} | batches of {args.batch_size} a second, {w} worker(s) | {a:.2f} | {b:.2f} | {b / a:.1f}× |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
