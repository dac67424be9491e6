"""Reference weights: ``build_model(preset, pretrained=True)`` (timm's ``pretrained=True``).

The weights of each preset at the :data:`~posehead.models.presets.BENCHMARK` configuration live
in ``posehead/weights/<preset>.pt`` (a ``state_dict`` loaded with ``weights_only=True``; its
floating tensors stored as float16, or with ``storage="int8"`` its matrices and kernels as int8
with one float32 scale per output channel, half the bytes), each beside ``<preset>.json``, its
provenance: the exact command, commit, device, training steps and minutes, the metrics it
reached, the config it was trained at and the storage.
Both are written by ``posehead report --export-weights DIR`` (see the README) and can be
reproduced by anyone with that command.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from typing import Any, cast

import torch
from torch import nn

from .box_readout import BoxReadout
from .config import PoseHeadConfig
from .embedding import StemBlock

__all__ = [
    "ARCHITECTURE_FREE",
    "GROWABLE",
    "SWITCHABLE",
    "WEIGHTS_DIR",
    "WEIGHTS_FORMAT",
    "WEIGHT_STORAGES",
    "check_classes",
    "list_pretrained",
    "load_pretrained",
    "pretrained_provenance",
    "save_pretrained",
    "weights_path",
]

#: Where the reference weights ship: the ``posehead/weights`` package folder.
WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "weights")
WEIGHTS_FORMAT = "posehead-weights-v1"
#: How ``save_pretrained`` may store the floating tensors (the record's ``"storage"``; a record
#: without one is float16).
WEIGHT_STORAGES = ("float16", "int8")
#: the suffix of an int8 tensor's per-output-channel scales in the stored ``state_dict``
_SCALE_SUFFIX = ".__int8_scale__"

#: Config fields that do not change the parameters: a pretrained model may set these.
ARCHITECTURE_FREE = ("impl",)

#: Config fields a warm start may turn on, with their "off" value: weights trained with the field
#: off load into a model with it on, and the modules it adds output zeros until trained (their
#: last projection is zero-initialised), so the model starts out computing what the weights did.
#: ``box_readout_source`` only matters once ``box_readout`` is on, so it may differ with it.
GROWABLE = {"box_readout": 0, "box_readout_source": "memory", "stem_blocks": 0}

#: Config fields a warm start may switch on that add no parameters but change what a head reads,
#: with their "off" value: the weights load as they are and training adapts them (unlike a
#: GROWABLE field, the warm-started model does not start out computing what the weights did).
SWITCHABLE = {"readout_class": False}


def grown_keys(model: nn.Module) -> set[str]:
    """The ``state_dict`` keys of the modules a :data:`GROWABLE` field adds to ``model``."""
    return {
        f"{name}.{key}"
        for name, module in model.named_modules()
        if isinstance(module, (BoxReadout, StemBlock))
        for key in module.state_dict()
    }


def _paths(preset: str, weights_dir: str | None = None) -> tuple[str, str]:
    root = weights_dir or WEIGHTS_DIR
    return os.path.join(root, f"{preset}.pt"), os.path.join(root, f"{preset}.json")


def weights_path(preset: str, weights_dir: str | None = None) -> str:
    """The ``.pt`` file that holds (or would hold) ``preset``'s reference weights."""
    return _paths(preset, weights_dir)[0]


def check_classes(record: dict[str, Any], names: Sequence[str], where: str) -> None:
    """Raise ``ValueError`` unless the weights of provenance ``record`` were trained on the object
    classes ``names`` (of the dataset ``where``), in that order: class ``i`` means the same object."""
    trained = list(record.get("dataset", {}).get("classes", []))
    if trained != list(names):
        raise ValueError(
            f"the {record.get('preset')} reference weights were trained on the classes {trained}, but {where} has "
            f"{list(names)}; evaluate them on the embedded synthetic benchmark (the default data), or train a model"
        )


def list_pretrained(weights_dir: str | None = None) -> list[str]:
    """Presets that have reference weights (both the ``.pt`` and its provenance ``.json``)."""
    root = weights_dir or WEIGHTS_DIR
    if not os.path.isdir(root):
        return []
    return sorted(
        n[:-3] for n in os.listdir(root) if n.endswith(".pt") and os.path.isfile(os.path.join(root, n[:-3] + ".json"))
    )


def architecture(config: PoseHeadConfig) -> dict[str, Any]:
    """The config fields that decide the parameters, JSON-ready (tuples as lists)."""
    fields = dataclasses.asdict(config)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items() if k not in ARCHITECTURE_FREE}


def pretrained_provenance(preset: str, weights_dir: str | None = None) -> dict[str, Any]:
    """The provenance record of ``preset``'s reference weights.

    Raises:
        FileNotFoundError: no reference weights for ``preset`` (the message lists those there are).
    """
    pt, meta = _paths(preset, weights_dir)
    if not (os.path.isfile(pt) and os.path.isfile(meta)):
        have = ", ".join(list_pretrained(weights_dir)) or "none"
        raise FileNotFoundError(
            f"no reference weights for preset {preset!r} in {os.path.dirname(pt)} "
            f"(weights there: {have}); train them with 'posehead report --export-weights DIR'"
        )
    with open(meta) as f:
        record = json.load(f)
    if record.get("format") != WEIGHTS_FORMAT or record.get("preset") != preset:
        raise ValueError(
            f"{meta}: not the provenance of {preset!r} weights in format {WEIGHTS_FORMAT} "
            f"(format {record.get('format')!r}, preset {record.get('preset')!r})"
        )
    return record


def load_pretrained(
    model: nn.Module, preset: str, weights_dir: str | None = None, *, grow: bool = False
) -> dict[str, Any]:
    """Load ``preset``'s reference weights into ``model`` (built at the config they were trained
    at); returns the provenance record.

    ``grow=True`` (a warm start) also accepts a ``model`` that turns on :data:`GROWABLE` fields the
    weights were trained without; the modules they add keep their initial (zero-output) weights
    and the returned record names them under ``"grown"``. It accepts :data:`SWITCHABLE` fields
    switched on too (the record's ``"switched"``).

    Raises:
        FileNotFoundError: no weights for ``preset``.
        ValueError: ``model``'s architecture differs from the one the weights were trained at
            (the message names every differing field), or the file does not fit the model.
    """
    record = pretrained_provenance(preset, weights_dir)
    trained = record["config"]
    given = architecture(cast(PoseHeadConfig, model.config))
    # a field the record does not name was added to the config later: the weights had its default
    defaults = {f.name: f.default for f in dataclasses.fields(PoseHeadConfig) if f.default is not dataclasses.MISSING}
    defaults = {k: list(v) if isinstance(v, tuple) else v for k, v in defaults.items()}
    diff = {k: (trained.get(k, defaults.get(k)), v) for k, v in given.items() if trained.get(k, defaults.get(k)) != v}
    grown = {k: d for k, d in diff.items() if grow and k in GROWABLE and d[0] == GROWABLE[k]}
    switched = {k: d for k, d in diff.items() if grow and k in SWITCHABLE and d[0] == SWITCHABLE[k]}
    diff = {k: d for k, d in diff.items() if k not in grown and k not in switched}
    if diff:
        text = ", ".join(f"{k}: weights {a!r}, model {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ValueError(
            f"the {preset} reference weights were trained at another configuration ({text}); "
            f"build the model with posehead.build_model({preset!r}, pretrained=True)"
        )
    state = torch.load(weights_path(preset, weights_dir), map_location="cpu", weights_only=True)
    state = dequantised(state, record.get("storage", "float16"), weights_path(preset, weights_dir))
    reference = model.state_dict()
    state = {k: v.to(reference[k].dtype) if k in reference else v for k, v in state.items()}
    if grown:  # the added modules keep their own initial weights
        state = {**{k: reference[k] for k in grown_keys(model) if k not in state}, **state}
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise ValueError(
            f"the {preset} reference weights do not fit this model's code: {first} "
            "(the model code changed since they were trained; retrain them)"
        ) from None
    if grown:
        record = {**record, "grown": {k: {"weights": a, "model": b} for k, (a, b) in grown.items()}}
    if switched:
        record = {**record, "switched": {k: {"weights": a, "model": b} for k, (a, b) in switched.items()}}
    return record


def stored(state: dict[str, torch.Tensor], storage: str = "float16") -> dict[str, torch.Tensor]:
    """``state`` as ``save_pretrained`` writes it: floating tensors as float16; with
    ``storage="int8"``, each floating tensor of two or more dimensions (linear and convolution
    weights, embeddings) as int8 ``round(w / scale)`` instead, with its float32 scales
    ``(C_out,)``, ``max |w| / 127`` over each output channel (dim 0), under
    ``key + ".__int8_scale__"``. Each such weight is then within half its channel's scale of the
    original (:func:`dequantised` reverses it)."""
    if storage not in WEIGHT_STORAGES:
        raise ValueError(f"storage must be one of {', '.join(WEIGHT_STORAGES)}, got {storage!r}")
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        v = v.detach().cpu()
        if not v.is_floating_point():
            out[k] = v.contiguous()
        elif storage == "float16" or v.dim() < 2:
            out[k] = v.half().contiguous()
        else:
            flat = v.float().reshape(v.shape[0], -1)
            scale = flat.abs().amax(dim=1) / 127.0
            scale = torch.where(scale > 0, scale, torch.ones_like(scale))  # an all-zero channel stays zero
            out[k] = torch.round(flat / scale[:, None]).clamp(-127, 127).to(torch.int8).reshape(v.shape)
            out[k + _SCALE_SUFFIX] = scale
    return out


def dequantised(state: dict[str, torch.Tensor], storage: str, where: str) -> dict[str, torch.Tensor]:
    """The floating ``state_dict`` of weights stored as ``storage`` (:data:`WEIGHT_STORAGES`):
    int8 tensors times their channel scales (float32); float16 tensors as they are."""
    if storage not in WEIGHT_STORAGES:
        raise ValueError(f"{where}: unknown weight storage {storage!r} (expected one of {', '.join(WEIGHT_STORAGES)})")
    if storage == "float16":
        return state
    out = {}
    for k, v in state.items():
        if k.endswith(_SCALE_SUFFIX):
            continue
        scale = state.get(k + _SCALE_SUFFIX)
        if v.dtype == torch.int8:
            if scale is None or scale.shape != v.shape[:1]:
                raise ValueError(f"{where}: int8 tensor {k!r} has no per-channel scales of shape {tuple(v.shape[:1])}")
            v = v.float() * scale.float().reshape(-1, *([1] * (v.dim() - 1)))
        out[k] = v
    return out


def save_pretrained(
    model: nn.Module, preset: str, provenance: dict[str, Any], weights_dir: str, *, storage: str = "float16"
) -> tuple[str, str]:
    """Write ``model``'s weights and ``provenance`` as ``preset``'s reference weights in
    ``weights_dir``, the floating tensors as float16 or, with ``storage="int8"``, the matrices
    and kernels as int8 with per-channel scales (:func:`stored`). Each file is written to a
    temporary name first and renamed into place, so an interrupted export never leaves half a
    file. Returns both paths."""
    state = stored(model.state_dict(), storage)  # checks storage before anything is written
    os.makedirs(weights_dir, exist_ok=True)
    pt, meta = _paths(preset, weights_dir)
    record = {
        "format": WEIGHTS_FORMAT,
        "preset": preset,
        "config": architecture(cast(PoseHeadConfig, model.config)),
        "storage": storage,
        **provenance,
    }
    for path, write in (
        (pt, lambda f: torch.save(state, f)),
        (meta, lambda f: f.write(json.dumps(record, indent=1).encode())),
    ):
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    return pt, meta
