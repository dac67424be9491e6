"""Every item of a pose dataset decoded once and kept in memory: ``train --cache-images``.

A :class:`~posehead.data.bop.BOPDataset` item costs 0.88 ms on a 2-core AMD EPYC (96×128 synthetic
images): reading and decoding the PNG 0.38 ms, building the target dict 0.31 ms. At batch 256
three DataLoader workers then feed only a few steps a second, about the rate of a model_b job on an
H100 once its forward and backward run in CUDA graphs (``benchmarks/RESULTS.md``). This class pays that
once, before training, and then hands out the same items, bit for bit, from one image tensor
(``uint8`` where the images are exactly ``k / 255``, as decoded PNGs at their own size are, else
``float32``) and the target dicts. DataLoader workers forked afterwards share the memory.
"""

from __future__ import annotations

import os

import torch
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from .bop import collate

__all__ = ["InMemoryDataset", "physical_memory_bytes"]

_FILL_BATCH = 64


def physical_memory_bytes() -> int | None:
    """The machine's RAM in bytes, or None where the OS does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _as_uint8(images: torch.Tensor) -> torch.Tensor | None:
    """``images`` (float, in [0, 1]) as uint8 if ``uint8 / 255`` gives them back exactly, else None."""
    u8 = images.mul(255.0).round_().clamp_(0, 255).to(torch.uint8)
    return u8 if torch.equal(u8.float().div_(255.0), images) else None


class InMemoryDataset(Dataset):
    """``dataset``'s items ``(image (3, H, W) float32, K (3, 3), target dict)``, all decoded now.

    Args:
        dataset: a map-style dataset of such items, every image the same size (give a
            ``BOPDataset`` an ``image_size`` otherwise).
        workers: processes decoding the items (0 = this one).
        progress: a progress bar while filling.
        max_fraction: refuse (ValueError) if the images would take more than this share of the
            machine's RAM (checked per process: side-by-side jobs each hold their own cache).

    ``self[i]`` equals ``dataset[i]`` exactly: the same image values, ``K`` and target tensors.
    """

    def __init__(self, dataset, workers: int = 0, progress: bool = True, max_fraction: float = 0.5) -> None:
        n = len(dataset)
        if n == 0:
            raise ValueError("expected a dataset with at least one item to cache, got an empty one")
        if not 0 < max_fraction <= 1:
            raise ValueError(f"max_fraction must be in (0, 1], got {max_fraction!r}")
        first, _, _ = dataset[0]
        if not isinstance(first, torch.Tensor) or first.dim() != 3:
            got = tuple(first.shape) if isinstance(first, torch.Tensor) else type(first).__name__
            raise ValueError(f"items must start with an image tensor (3, H, W), got {got}")
        shape = tuple(first.shape)
        ram = physical_memory_bytes()
        need = n * first.numel()  # uint8; float32 would be 4x
        if ram is not None and need > max_fraction * ram:
            raise ValueError(
                f"caching {n} images of {shape} needs at least {need / 2**30:.1f} GiB, more than "
                f"{max_fraction:.0%} of this machine's {ram / 2**30:.1f} GiB: train without --cache-images"
            )
        self.images: torch.Tensor = torch.empty((n, *shape), dtype=torch.uint8)
        self.K = torch.empty((n, 3, 3), dtype=torch.float32)
        self.targets: list[dict] = []
        loader = DataLoader(dataset, batch_size=_FILL_BATCH, num_workers=workers, collate_fn=collate)
        done = 0
        for images, K, targets in tqdm(
            loader, desc="cache images", total=len(loader), disable=not progress, leave=False, dynamic_ncols=True
        ):
            b = len(images)
            if self.images.dtype == torch.uint8:
                u8 = _as_uint8(images)
                if u8 is None:  # not exactly k/255 (resized): keep floats, the earlier images too
                    self.images = self.images.float().div_(255.0)
                else:
                    images = u8
            self.images[done : done + b] = images
            self.K[done : done + b] = K
            self.targets.extend(targets)
            done += b

    def __len__(self) -> int:
        return len(self.targets)

    def __getitem__(self, index: int):
        image = self.images[index]
        if image.dtype == torch.uint8:
            image = image.float().div_(255.0)
        else:
            image = image.clone()
        return image, self.K[index].clone(), dict(self.targets[index])

    @property
    def nbytes(self) -> int:
        """Bytes of the cached images."""
        return self.images.numel() * self.images.element_size()
