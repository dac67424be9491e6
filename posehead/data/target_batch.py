"""A batch's targets as one list of per-image dicts that crosses process boundaries as a few tensors.

A DataLoader worker hands each tensor of a batch to the main process through its own shared-memory
file descriptor and socket handshake. A batch of 64 images carries 640 small target tensors (ten
fields per image), and that hand-over, not the model, bounded GPU training at about 4 steps/s
(cProfile on an H100 host: 52 002 ``rebuild_storage_fd`` calls, 79 s, in 80 steps). A
:class:`TargetBatch` is a plain ``list`` of the same dicts to every consumer, but it pickles each
field of all images as one flat tensor (ten hand-overs a batch), and :meth:`TargetBatch.to` moves
those flat tensors to a device in ten copies instead of 640, then splits them there into views.
"""

from __future__ import annotations

import math

import torch

__all__ = ["TargetBatch"]


def _pack(targets: list[dict]) -> tuple[list[str], list[torch.Tensor], list[list[torch.Size]]]:
    """(keys, one flat tensor a key, every image's shape of that key)."""
    keys = list(targets[0]) if targets else []
    for i, t in enumerate(targets):
        if list(t) != keys:
            raise ValueError(
                f"target {i} has keys {sorted(t)}, target 0 has {sorted(keys)}: one batch, one set of fields"
            )
    flats, shapes = [], []
    for k in keys:
        values = [t[k] for t in targets]
        flats.append(torch.cat([v.reshape(-1) for v in values]))
        shapes.append([v.shape for v in values])
    return keys, flats, shapes


def _unpack(keys: list[str], flats: list[torch.Tensor], shapes: list[list[torch.Size]]) -> list[dict]:
    n = len(shapes[0]) if shapes else 0
    out: list[dict] = [{} for _ in range(n)]
    for k, flat, sh in zip(keys, flats, shapes):
        for d, part, s in zip(out, torch.split(flat, [math.prod(s) for s in sh]), sh):
            d[k] = part.view(s)
    return out


def _rebuild(keys, flats, shapes) -> TargetBatch:
    batch = TargetBatch(_unpack(keys, flats, shapes))
    batch._packed = (keys, flats, shapes)
    batch._views = [tuple(d.values()) for d in batch]
    return batch


class TargetBatch(list):
    """``list[dict[str, Tensor]]``: the targets of one batch, every dict with the same keys.

    Pickled (DataLoader workers, ``torch.multiprocessing``) as one flat tensor a key; unpickled into
    per-image views of those tensors, so the dicts hold the same values, dtypes and shapes."""

    _packed: tuple[list[str], list[torch.Tensor], list[list[torch.Size]]] | None = None
    _views: list[tuple] | None = None

    def __reduce__(self):
        return _rebuild, self._packing()

    def _packing(self):
        """The flat tensors: those this batch was rebuilt from while its dicts still hold exactly
        their views (nothing replaced, added or removed since), else packed afresh."""
        views = self._views
        if self._packed is not None and views is not None and len(views) == len(self):
            keys = self._packed[0]
            if all(list(d) == keys and all(a is b for a, b in zip(d.values(), v)) for d, v in zip(self, views)):
                return self._packed
        return _pack(list(self))

    def to(self, device: torch.device | str, non_blocking: bool = False) -> TargetBatch:
        """The same targets on ``device``: one copy a field (the packed tensors), split there;
        ``self`` when every tensor is there already (as ``Tensor.to`` returns itself)."""
        dev = torch.device(device)
        if all(v.device == dev for d in self for v in d.values()):
            return self
        keys, flats, shapes = self._packing()
        return _rebuild(keys, [f.to(device, non_blocking=non_blocking) for f in flats], shapes)

    def pin_memory(self) -> TargetBatch:
        """The same targets in page-locked memory (what ``DataLoader(pin_memory=True)`` calls)."""
        keys, flats, shapes = self._packing()
        return _rebuild(keys, [f.pin_memory() for f in flats], shapes)
