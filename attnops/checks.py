"""Input checks shared by every operator family, and the base of each family's Inputs.

Each check reads tensor metadata only (never values, so no GPU→CPU sync) and raises
``ValueError`` naming the argument, what was expected and what was given.

Each family validates its public call's arguments once, into one small frozen
:class:`Inputs` object (xformers' ``Inputs.validate_inputs()``); ``select()`` reads the
capabilities it needs from that object, and the implementation is called with its fields
(``fn(**inputs.kwargs())``) and trusts them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from typing import Any, TypeVar

import torch
from typing_extensions import dataclass_transform

__all__ = [
    "Inputs",
    "inputs_dataclass",
    "check_channels",
    "check_floating",
    "check_heads",
    "check_ndim",
    "check_same_device",
    "check_shape",
    "check_positive_int",
    "is_tracing",
]


_I = TypeVar("_I", bound="Inputs")


class Inputs:
    """Base of a family's validated inputs: subclasses are frozen dataclasses whose fields are
    the functional core's arguments, in its order (the first tensor decides device and dtype).

    Read like a read-only mapping of argument name to value (``inputs["value"]``,
    ``inputs.values()``, ``fn(**inputs)``), so ``select()``, implementation checks and the
    implementations take it where they took a dict of the same names. Declare subclasses with
    :func:`inputs_dataclass`.
    """

    __slots__ = ()
    #: the field names in order, set by :func:`inputs_dataclass`
    FIELDS: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        # every subclass starts without field names of its own, so that a subclass of a
        # decorated class made a plain dataclass reads its own fields, not its parent's
        super().__init_subclass__(**kwargs)
        cls.FIELDS = ()

    def keys(self) -> tuple[str, ...]:
        return _field_names(self)

    def values(self) -> tuple[Any, ...]:
        return tuple(getattr(self, name) for name in _field_names(self))

    def items(self) -> tuple[tuple[str, Any], ...]:
        return tuple((name, getattr(self, name)) for name in _field_names(self))

    def kwargs(self) -> dict[str, Any]:
        """The fields as a plain dict, for ``fn(**inputs.kwargs())``: TorchDynamo (torch 2.11)
        unpacks ``**inputs`` of a mapping that is not a dict as a sequence of pairs and fails."""
        return {name: getattr(self, name) for name in _field_names(self)}

    def get(self, name: str, default: Any = None) -> Any:
        return getattr(self, name) if name in _field_names(self) else default

    def __getitem__(self, name: str) -> Any:
        if name not in _field_names(self):
            raise KeyError(name)
        return getattr(self, name)

    def __contains__(self, name: object) -> bool:
        return name in _field_names(self)

    def __iter__(self) -> Iterator[str]:
        return iter(_field_names(self))

    def __len__(self) -> int:
        return len(_field_names(self))


@dataclass_transform(frozen_default=True, eq_default=False)
def inputs_dataclass(cls: type[_I]) -> type[_I]:
    """Make an :class:`Inputs` subclass a frozen dataclass and store its field names, in order,
    on the class (``FIELDS``): a constant that ``torch.compile`` reads without a guard on a
    cache, and that ``fn(**inputs.kwargs())`` reads without building a tuple per call.
    ``dataclass_transform`` tells type checkers that the class gets a dataclass ``__init__``."""
    cls = dataclasses.dataclass(frozen=True, eq=False)(cls)
    cls.FIELDS = tuple(f.name for f in dataclasses.fields(cls))  # type: ignore[arg-type, attr-defined]
    return cls


def _field_names(inputs: Inputs) -> tuple[str, ...]:
    # a subclass made a dataclass without inputs_dataclass has no FIELDS of its own: read them
    return type(inputs).FIELDS or tuple(f.name for f in dataclasses.fields(inputs))  # type: ignore[arg-type]


def is_tracing() -> bool:
    """True while ``torch.jit.trace``, ``torch.export`` (and so the ONNX exporters) or
    ``torch.compile`` record the call: tensor values are then symbolic (or baked into the graph
    as the example's), so a check that reads them on the host cannot run, or would check the
    example instead of every future input. Shape checks still run: they read metadata only."""
    return torch.jit.is_tracing() or torch.compiler.is_compiling()


def check_ndim(name: str, t: object, ndim: int, layout: str) -> torch.Tensor:
    """``t`` is a tensor with ``ndim`` dims; ``layout`` names them, e.g. ``"(B, heads, N, d)"``."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a tensor of shape {layout}, got {type(t).__name__}")
    if t.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dims {layout}, got {t.dim()} dims with shape {tuple(t.shape)}")
    return t


def check_floating(name: str, t: torch.Tensor) -> None:
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor (float16/bfloat16/float32/float64), got {t.dtype}")


def check_same_device(**tensors: torch.Tensor | None) -> None:
    """All given tensors live on one device."""
    given = {k: v for k, v in tensors.items() if isinstance(v, torch.Tensor)}
    devices = {v.device for v in given.values()}
    if len(devices) > 1:
        detail = ", ".join(f"{k} on {v.device}" for k, v in given.items())
        raise ValueError(f"all inputs must be on one device, got {detail}")


def check_shape(name: str, t: torch.Tensor, expected: Sequence[int | None], layout: str) -> None:
    """``t.shape`` equals ``expected`` where an entry is not None."""
    ok = t.dim() == len(expected) and all(e is None or e == s for e, s in zip(expected, t.shape))
    if not ok:
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} must have shape {layout} = {want}, got {tuple(t.shape)}")


def check_positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def check_heads(d_model: int, n_heads: int) -> None:
    """``d_model`` and ``n_heads`` are positive ints and ``n_heads`` divides ``d_model``: the
    head split of an attention layer's constructor."""
    check_positive_int("d_model", d_model)
    check_positive_int("n_heads", n_heads)
    if d_model % n_heads:
        raise ValueError(f"n_heads must divide d_model={d_model}, got n_heads={n_heads}")


def check_channels(name: str, t: torch.Tensor, d_model: int) -> None:
    """``t`` has ``d_model`` channels in its last dimension (an attention layer's input)."""
    if t.shape[-1] != d_model:
        raise ValueError(f"{name} must have C = d_model = {d_model} channels, got shape {tuple(t.shape)}")
