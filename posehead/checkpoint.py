"""Checkpoints of ``posehead train``: format, atomic save, load, code fingerprint, the model of one.

A checkpoint holds only tensors and primitive containers, so it loads with
``torch.load(weights_only=True)``: model, optimiser, AMP scaler, position (epoch, step in epoch,
global step, elapsed seconds), the configuration, the dataset's classes, and every rank's RNG
states (torch, CUDA, numpy, python; :func:`rng_state`) — what ``--resume`` needs to continue
bit for bit. ``model_code`` records :func:`model_code_fingerprint`, and loading warns when the
code that would run the weights changed.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import os
import random
import warnings
from collections.abc import Callable, Collection, Sequence
from typing import BinaryIO, cast

import numpy as np
import torch
from torch import nn

import attnops

from .models import build_model
from .models.pretrained import grown_keys, load_pretrained

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "atomic_save",
    "atomic_write",
    "build_model_from_checkpoint",
    "load_checkpoint",
    "load_initial_weights",
    "load_weights",
    "model_code_fingerprint",
    "rng_state",
    "set_rng_state",
    "warm_start_totals",
    "warn_if_code_changed",
]

CHECKPOINT_FORMAT = "posehead-checkpoint-v1"


class CheckpointError(ValueError):
    """A file that is not a readable posehead checkpoint; the message names the file."""


def load_checkpoint(path: str | os.PathLike) -> dict:
    """A checkpoint written by ``train`` (``weights_only=True``: tensors and primitives only)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: checkpoint file missing")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated file, pickle with arbitrary objects, not a torch file
        raise CheckpointError(
            f"{path}: cannot load as a weights-only torch checkpoint ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a posehead checkpoint (no format={CHECKPOINT_FORMAT!r} entry)")
    return ckpt


def model_code_fingerprint(model: nn.Module) -> str:
    """A short hash of the source the model runs: the files of its posehead/attnops module
    classes plus the whole attnops package (the kernels). Same weights + other code = other
    outputs, so checkpoints record it and loading warns when it changed."""
    files = set()
    for m in model.modules():
        if type(m).__module__.split(".")[0] in ("posehead", "attnops"):
            files.add(inspect.getsourcefile(type(m)))
    root = os.path.dirname(attnops.__file__)
    for dirpath, _, names in os.walk(root):
        files.update(os.path.join(dirpath, n) for n in names if n.endswith(".py"))
    h = hashlib.sha256()
    for f in sorted(x for x in files if x):
        h.update(os.path.basename(f).encode())
        with open(f, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:16]


def warn_if_code_changed(ckpt: dict, model: nn.Module, what: str) -> None:
    saved = ckpt.get("model_code")
    if saved and saved != model_code_fingerprint(model):
        warnings.warn(
            f"{what}: the model code changed since this checkpoint was written (fingerprint {saved} -> "
            f"{model_code_fingerprint(model)}); the same weights may now give different outputs",
            stacklevel=3,
        )


def build_model_from_checkpoint(ckpt: dict, what: str = "checkpoint") -> nn.Module:
    """The model of a checkpoint, weights loaded, in eval mode, on the CPU. Warns when the model
    code differs from the code that wrote the checkpoint; ``what`` (its path) begins errors."""
    mc = ckpt["model_config"]
    model = build_model(mc["preset"], num_classes=mc["num_classes"], **dict(mc["overrides"]))
    load_weights(
        model,
        ckpt["model"],
        f"{what} (model_config: preset {mc['preset']!r}, overrides {dict(mc['overrides'])})",
        "its model_config is not the one the weights were trained with: restore the training run's "
        "preset and overrides (its config.json), or train a model with these settings",
    )
    warn_if_code_changed(ckpt, model, what)
    return model.eval()


def load_weights(model: nn.Module, state: dict, what: str, fix: str, optional: Collection[str] = ()) -> list[str]:
    """``model.load_state_dict(state)``, but weights that do not fit the model are a short
    ``CheckpointError`` naming the first few missing, unexpected and misshapen keys (instead of
    ``load_state_dict``'s line per key): ``what`` says where weights and settings came from,
    ``fix`` what to do. Keys in ``optional`` may be missing from ``state`` (they keep the model's
    values); returns those that were."""
    own = model.state_dict()
    kept = [k for k in own if k not in state and k in optional]
    missing = [k for k in own if k not in state and k not in optional]
    unexpected = [k for k in state if k not in own]
    misshapen = [
        f"{k} {list(state[k].shape)} vs {list(v.shape)}"
        for k, v in own.items()
        if k in state and isinstance(state[k], torch.Tensor) and state[k].shape != v.shape
    ]
    if not (missing or unexpected or misshapen):
        model.load_state_dict({**{k: own[k] for k in kept}, **state})
        return kept
    parts = [
        f"{name}: {', '.join(keys[:3])}{f' (+{len(keys) - 3} more)' if len(keys) > 3 else ''}"
        for name, keys in (("missing", missing), ("unexpected", unexpected), ("shape saved vs model", misshapen))
        if keys
    ]
    raise CheckpointError(f"{what}: the weights do not fit the model these settings build ({'; '.join(parts)}); {fix}")


def atomic_save(obj: dict, path: str) -> None:
    """``torch.save`` to a temporary file renamed over ``path``: a reader never sees half a file,
    and a crash or power cut after the rename leaves the new file (see :func:`atomic_write`)."""
    atomic_write(path, lambda f: torch.save(obj, f))


def atomic_write(path: str, write: Callable[[BinaryIO], object]) -> None:
    """``write(f)`` into a temporary file beside ``path``, flushed and fsynced, then renamed over
    ``path`` and the folder fsynced (where the OS allows it), so the rename itself is durable.
    On any failure the temporary file is removed and ``path`` keeps its old content."""
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # KeyboardInterrupt mid-save too: never leave the temp file behind
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_folder(os.path.dirname(os.path.abspath(path)))


def _fsync_folder(folder: str) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # Windows cannot open a folder
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse to fsync a folder; the file itself is on disk
        pass
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- RNG state as tensors


def rng_state(device: torch.device) -> dict:
    """This process's RNG states (torch, CUDA, numpy, python) as tensors and primitives."""
    # the legacy (default) form is a tuple; numpy's stubs give the first overload, the dict form
    np_state = cast("tuple[str, np.ndarray, int, int, float]", np.random.get_state())
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]),
        "numpy_has_gauss": int(np_state[3]),
        "numpy_gauss": float(np_state[4]),
        "python": torch.tensor(py_internal, dtype=torch.int64),
        "python_version": int(py_version),
        "python_gauss": py_gauss,
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device) -> None:
    """Restore what :func:`rng_state` recorded."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(
        (
            "MT19937",
            state["numpy_keys"].numpy().astype(np.uint32),
            state["numpy_pos"],
            state["numpy_has_gauss"],
            state["numpy_gauss"],
        )
    )
    random.setstate((state["python_version"], tuple(state["python"].tolist()), state["python_gauss"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def warm_start_totals(steps: int, minutes: float, init: dict | None) -> tuple[int, float]:
    """(steps, minutes) of a run plus those of the warm start it began from: ``init`` as
    :func:`load_initial_weights` returns it (which counts its own chain), None from scratch."""
    init = init or {}
    return steps + int(init.get("steps") or 0), minutes + float(init.get("minutes") or 0.0)


def load_initial_weights(model: nn.Module, source: str, preset: str, class_names: Sequence[str] | None = None) -> dict:
    """Warm start: load ``source`` into ``model`` before a new run (fresh optimiser, schedule
    and step count); returns what the weights came from, for the run's records.

    ``source`` is a reference-weights folder (``PRESET.pt`` + ``PRESET.json``, as
    ``posehead/weights`` or ``posehead report --export-weights DIR`` writes) or a ``last.pt`` of
    ``posehead train``. Either must have been trained at ``model``'s configuration and, when
    ``class_names`` (the new run's classes) is given, on those classes in that order: class ``i``
    of the classification head must mean the same object. The one exception: ``model`` may turn
    on a :data:`~posehead.models.pretrained.GROWABLE` field (``box_readout``) the weights were
    trained without; the modules it adds start at their zero-output initialisation, so the
    warm-started model first computes what the weights computed (the record's ``"grown"``); and
    it may switch on a :data:`~posehead.models.pretrained.SWITCHABLE` field (``readout_class``),
    which adds no parameters (the record's ``"switched"``).

    Raises:
        FileNotFoundError: ``source`` is neither a folder nor a file.
        ValueError / CheckpointError: the weights were trained at another configuration or on
            other classes.
    """
    if os.path.isdir(source):
        record = load_pretrained(model, preset, source, grow=True)
        _check_init_classes(source, (record.get("dataset") or {}).get("classes"), class_names)
        training = record.get("training") or {}
        return {
            **{k: record[k] for k in ("grown", "switched") if k in record},
            "source": source,
            "kind": "reference weights",
            "command": record.get("command"),
            "commit": record.get("commit"),
            "train_images": (record.get("dataset") or {}).get("train_images"),
            "steps": training.get("total_steps", training.get("steps")),
            "minutes": training.get("total_minutes", training.get("minutes")),
            "initialised_from": training.get("initialised_from"),  # the whole chain of warm starts
        }
    if os.path.isfile(source):
        ckpt = load_checkpoint(source)
        _check_init_classes(source, (ckpt.get("dataset") or {}).get("names"), class_names)
        kept = load_weights(
            model,
            ckpt["model"],
            f"--init-weights {source}",
            f"start from a checkpoint of preset {preset!r} with the same --set options",
            optional=grown_keys(model),
        )
        steps, minutes = warm_start_totals(int(ckpt["step"]), float(ckpt["elapsed_s"]) / 60.0, ckpt.get("init"))
        return {
            **({"grown": {"initialised modules": sorted({k.rsplit(".", 1)[0] for k in kept})}} if kept else {}),
            "source": source,
            "kind": "checkpoint",
            "steps": steps,
            "minutes": minutes,
            "initialised_from": ckpt.get("init"),  # the whole chain, as for reference weights
        }
    raise FileNotFoundError(
        f"--init-weights {source}: no such folder or file (give a reference-weights folder such as "
        "posehead/weights, or a last.pt of posehead train)"
    )


def _check_init_classes(source: str, trained: Sequence[str] | None, names: Sequence[str] | None) -> None:
    """Raise ``ValueError`` when a warm start's weights were trained on other classes than ``names``
    (nothing to check when either list is unknown)."""
    if names is None or trained is None or list(trained) == list(names):
        return
    raise ValueError(
        f"--init-weights {source}: these weights were trained on the classes {list(trained)}, but this run's "
        f"data has {list(names)}; a warm start needs the same classes in the same order (class i of the "
        "head is one object), so train this data from scratch (leave out --init-weights)"
    )
