"""The attnops layer as a ``kernels`` layer mapping, for models managed with the kernels library.

transformers marks its ``MultiScaleDeformableAttention`` layers for the kernel hub; the
``kernels`` library replaces such a layer's ``forward`` with one from a layer repository when
``kernelize`` runs. :func:`kernels_mapping` gives a mapping whose repository is attnops itself
(nothing is downloaded)::

    from kernels import Mode, kernelize, use_kernel_mapping
    with use_kernel_mapping(kernels_mapping("auto")):
        kernelize(model, mode=Mode.TRAINING, device="cpu")

Only the ``"layer"`` families have this hook; Mask2Former, OneFormer, RT-DETR v2, D-FINE and
DEIMv2 call a function instead, which only :func:`~.routing.use_attnops` routes. This module
does not import ``kernels``.
"""

from __future__ import annotations

from torch import nn

from ...registry import registry
from .cores import layer_class
from .families import LAYER_NAME

__all__ = ["AttnopsLayerRepository", "kernels_mapping"]


class AttnopsLayerRepository:
    """A ``kernels`` layer repository (its ``RepositoryProtocol``: ``load()``) serving the attnops layer."""

    def __init__(self, impl: str = "auto") -> None:
        if impl != "auto":
            registry.implementation("deformable", impl)
        self.impl = impl
        self.layer_name = LAYER_NAME

    def load(self) -> type[nn.Module]:
        return layer_class(self.impl)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, AttnopsLayerRepository) and other.impl == self.impl

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.impl))

    def __str__(self) -> str:
        return f"attnops (impl={self.impl!r})"


def kernels_mapping(impl: str = "auto", devices: tuple[str, ...] = ("cpu", "cuda")) -> dict:
    """``{"MultiScaleDeformableAttention": {device: repository}}`` for ``kernels.use_kernel_mapping``."""
    repository = AttnopsLayerRepository(impl)
    return {LAYER_NAME: dict.fromkeys(devices, repository)}
