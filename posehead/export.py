"""ONNX export of the pose models, checked in ONNX Runtime: ``posehead export``.

    from posehead.export import export_onnx
    result = export_onnx(build_model("model_b", pretrained=True), "model_b.onnx")
    result.check.max_abs_diff          # ONNX Runtime vs PyTorch on random batches

**Operators.** The model is rebuilt with the implementations of :data:`EXPORT_IMPL` (same
parameters, loaded from its ``state_dict``): deformable attention as the ``reference``
``F.grid_sample`` formulation (ONNX ``GridSample``, opset >= 16; the ``torch`` implementation's
``embedding_bag`` gather has no ONNX form), the dense families as ``sdpa``, which the exporter
decomposes into ``MatMul`` / ``Softmax`` (it exports as the references do, and pinning it keeps
a plugin that ``impl="auto"`` might pick out of the graph).

**Exporter.** ``torch.onnx.export(..., dynamo=True)`` (``torch.export`` → ONNX, opset
:data:`OPSET`). The TorchScript exporter (``dynamo=False``) traces too, but with a dynamic
batch its graphs are wrong at other batch sizes (torch 2.13: model_b's head ``Concat`` keeps
the traced batch, model_a's window index maps take a modulo by zero in ONNX Runtime) and about
2.5 times larger (baseline: 1182 nodes against 452).

**Graph.** Inputs ``images (batch, 3, H, W)`` float32 in [0, 1] and ``K (batch, 3, 3)``; the
batch is dynamic, the image size is fixed at export (token-map sizes, padding masks and
positional encodings are computed from Python ints). Outputs: the forward's dict flattened in
its order and named by their path (:func:`flatten_outputs`): ``pred_logits``, ``pred_boxes``,
``pred_keypoints``, ``pred_rotation``, ``pred_translation``, then ``aux_outputs.0.pred_logits``,
... per earlier decoder layer; :func:`nest_outputs` rebuilds the dict from ONNX Runtime's list.

**Check.** :func:`check_onnxruntime` runs the graph in ONNX Runtime (CPUExecutionProvider) on
random batches of 1 and 3 images (neither the traced batch of 2, so the dynamic axis is tested)
and compares every output with the PyTorch model's, in float32, with ``|ort - torch| <= ATOL +
RTOL * |torch|`` (see :data:`ATOL`). :func:`export_onnx` writes the file only when it passes.

onnx, onnxruntime and onnxscript (the dynamo exporter's) are the optional ``onnx`` extra,
imported only here, on use (:func:`require_onnx`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor, nn
from torch.export import Dim

from .checkpoint import atomic_write
from .models import PoseHeadConfig, PoseHeadModel, build_from_config

__all__ = [
    "ATOL",
    "EXPORT_IMPL",
    "INPUT_NAMES",
    "OPSET",
    "RTOL",
    "ExportResult",
    "OnnxCheck",
    "OnnxCheckError",
    "OnnxExportError",
    "OnnxUnavailableError",
    "check_onnxruntime",
    "error_summary",
    "export_onnx",
    "exportable_model",
    "flatten_outputs",
    "nest_outputs",
    "onnxruntime_session",
    "onnxruntime_version",
    "require_onnx",
    "to_onnx",
]

#: The opset: 16 brings GridSample (4-D, ``bilinear``), 17 LayerNormalization; 18 is read by
#: every ONNX Runtime the ``onnx`` extra allows (>= 1.17 reads up to 20).
OPSET = 18

#: The implementation of each attnops family in the exported graph (see the module doc).
EXPORT_IMPL: dict[str, str] = {
    "global": "sdpa",
    "shifted_window": "sdpa",
    "early_fusion": "sdpa",
    "deformable": "reference",
}

INPUT_NAMES = ("images", "K")

#: The check's tolerance, ``|ort - torch| <= ATOL + RTOL * |torch|`` in float32. Every output is
#: O(1) (boxes and keypoints normalised, rotation entries in [-1, 1], translations in metres,
#: logits a few units), so this is a 5e-4 bar on them. ONNX Runtime and PyTorch round each
#: GEMM, LayerNorm and GridSample differently (other kernels, other summation orders: a few
#: float32 ulps, ~1e-7 relative, per op), and a trained model amplifies that: the benchmark's
#: model_b, whose image readout samples the pixels at predicted box positions across sharp
#: edges, moves its rotation by 8.6e-5 in PyTorch alone when its input moves by 1e-7, and ONNX
#: Runtime differs from PyTorch by 1.7e-4 (2026-12-22 reference weights; 1e-5 before the
#: readout); a wrong graph (a mask, a padding, a baked-in batch) is off by 1e-2 to 1. RTOL
#: keeps the bar relative for outputs far from 1 (deep translations, large logits).
ATOL = 5e-4
RTOL = 5e-4

#: A trained model can be ill-conditioned: its rotation (6D → Gram–Schmidt), read through the
#: image readout's samples at sharp pixel edges, moves by 2e-3 on some instances when the input
#: pixels move by 1e-6 (16 float32 ulps at 0.5; the reference weights of 2026-12-25: model_b
#: 2.0e-3, where ONNX Runtime differed from PyTorch by 2.2e-3 and from float64 by 2.1e-3, so its
#: rounding was the cause, not the graph). Each output may therefore differ by
#: SENSITIVITY_FACTOR times PyTorch's own change on it when the input moves by INPUT_NUDGE,
#: where that is above ATOL. The well-conditioned outputs (logits, boxes, keypoints,
#: translations: changes of 1e-7 to 8e-5) keep the ATOL bar, and a wrong graph is off by 1e-2 to 1
#: on them.
SENSITIVITY_FACTOR = 4.0
INPUT_NUDGE = 1e-6

#: Batch sizes of the check's random inputs (the export traces batch 2).
CHECK_BATCHES = (1, 3)
_TRACE_BATCH = 2

_EXTRA_HINT = "pip install 'attnops-posehead[onnx]'"


class OnnxUnavailableError(ImportError):
    """onnx, onnxruntime or onnxscript is not installed; the message names the ``onnx`` extra."""


class OnnxExportError(RuntimeError):
    """The exporter could not turn the model into an ONNX graph."""


class OnnxCheckError(RuntimeError):
    """ONNX Runtime's outputs differ from PyTorch's beyond the tolerance; ``check`` says where."""

    def __init__(self, message: str, check: OnnxCheck) -> None:
        super().__init__(message)
        self.check = check


def require_onnx() -> tuple[Any, Any]:
    """``(onnx, onnxruntime)``, imported; raises :class:`OnnxUnavailableError` naming the
    ``onnx`` extra when one of them (or onnxscript, which the exporter needs) is missing."""
    missing = []
    modules = {}
    for name in ("onnx", "onnxruntime", "onnxscript"):
        try:
            modules[name] = __import__(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise OnnxUnavailableError(
            f"ONNX export needs the optional 'onnx' extra ({', '.join(missing)} not installed): {_EXTRA_HINT}"
        )
    return modules["onnx"], modules["onnxruntime"]


def onnxruntime_version() -> str | None:
    """The installed onnxruntime's version, or None when it is not installed."""
    try:
        import onnxruntime
    except ImportError:
        return None
    return str(onnxruntime.__version__)


# ----------------------------------------------------------------------------- outputs


def flatten_outputs(outputs: object, prefix: str = "") -> list[tuple[str, Tensor]]:
    """The tensors of a nested dict / list output in order, each named by its path:
    ``{"pred_boxes": t, "aux_outputs": [{"pred_boxes": u}]}`` → ``[("pred_boxes", t),
    ("aux_outputs.0.pred_boxes", u)]``."""
    if isinstance(outputs, Tensor):
        return [(prefix, outputs)]
    if isinstance(outputs, Mapping):
        items: Iterator[tuple[Any, Any]] = iter(outputs.items())
    elif isinstance(outputs, (list, tuple)):
        items = enumerate(outputs)
    else:
        raise TypeError(f"{prefix or 'the output'}: expected tensors in dicts and lists, got {type(outputs).__name__}")
    flat: list[tuple[str, Tensor]] = []
    for key, value in items:
        flat += flatten_outputs(value, f"{prefix}.{key}" if prefix else str(key))
    return flat


def nest_outputs(names: Sequence[str], values: Sequence[Any]) -> dict[str, Any]:
    """Inverse of :func:`flatten_outputs`: ONNX Runtime's output list (in ``names`` order) as
    the model's dict, ``aux_outputs`` a list of dicts again."""
    root: dict[str, Any] = {}
    for name, value in zip(names, values, strict=True):
        *parents, leaf = name.split(".")
        node = root
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value

    def lists(node: Any) -> Any:  # {"0": a, "1": b} → [a, b]
        if not isinstance(node, dict):
            return node
        if node and all(k.isdigit() for k in node):
            return [lists(node[str(i)]) for i in range(len(node))]
        return {k: lists(v) for k, v in node.items()}

    return lists(root)


class FlatOutputs(nn.Module):
    """``model(images, K)`` with its output dict flattened to a tuple (:func:`flatten_outputs`
    order): what the exporter traces."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: Tensor, K: Tensor) -> tuple[Tensor, ...]:
        """images ``(B, 3, H, W)``, K ``(B, 3, 3)`` → the model's output tensors."""
        return tuple(t for _, t in flatten_outputs(self.model(images, K)))


# ----------------------------------------------------------------------------- export


def exportable_model(model: PoseHeadModel) -> PoseHeadModel:
    """A float32 CPU copy of ``model`` in eval mode whose operators use :data:`EXPORT_IMPL`
    (built from its config, its ``state_dict`` loaded: same parameters, same outputs)."""
    config = dataclasses.replace(cast(PoseHeadConfig, model.config), impl=dict(EXPORT_IMPL))
    twin = build_from_config(config)
    twin.load_state_dict({k: v.detach().to("cpu", torch.float32) for k, v in model.state_dict().items()})
    return twin.eval()


def example_inputs(model: PoseHeadModel, batch: int, image_size: tuple[int, int], seed: int) -> tuple[Tensor, Tensor]:
    """Random ``images (batch, 3, H, W)`` in [0, 1] from ``seed`` and YCB-V's camera ``K (batch, 3, 3)``
    scaled to ``image_size``; the global RNG is left as it was."""
    H, W = image_size
    h0, w0 = cast(PoseHeadConfig, model.config).image_size
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        _, K = model.example_inputs(batch, device="cpu")
        images = torch.rand(batch, 3, H, W)
    scale = torch.tensor([W / w0, H / h0, 1.0])[:, None]  # rows (fx, cx), (fy, cy), (0, 0, 1)
    return images, (K * scale).contiguous()


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence what the exporter says on every healthy export (deprecations inside torch,
    a log line per skipped torchvision op, onnx_ir's attribute note); errors still raise."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx._internal.exporter._registration", "onnx_ir")]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def to_onnx(model: PoseHeadModel, image_size: tuple[int, int] | None = None) -> tuple[Any, list[str]]:
    """Export ``model`` (see the module doc) at ``image_size`` (default ``model.config.image_size``).

    Returns:
        ``(onnx.ModelProto, output names)``.

    Raises:
        OnnxUnavailableError: the ``onnx`` extra is missing.
        OnnxExportError: the exporter failed (the message keeps its first line).
    """
    require_onnx()
    size = tuple(image_size or cast(PoseHeadConfig, model.config).image_size)
    twin = exportable_model(model)
    images, K = example_inputs(twin, _TRACE_BATCH, (size[0], size[1]), seed=0)
    with torch.no_grad():
        names = [name for name, _ in flatten_outputs(twin(images, K))]
    batch = Dim("batch")
    try:
        with _quiet_exporter(), torch.no_grad():
            program = torch.onnx.export(
                FlatOutputs(twin),
                (images, K),
                dynamo=True,
                input_names=list(INPUT_NAMES),
                output_names=names,
                dynamic_shapes={"images": {0: batch}, "K": {0: batch}},
                opset_version=OPSET,
                optimize=True,
                verbose=False,
            )
    except Exception as e:  # the exporter raises many types; one readable error for the caller
        raise OnnxExportError(f"torch.onnx.export failed: {error_summary(e)}") from e
    assert program is not None  # dynamo=True always returns the program
    return program.model_proto, names


def error_summary(e: BaseException) -> str:
    """``"Type: the line that says what went wrong"``: for the exporter's long errors the first
    line of their "Exception summary" (the cause), else the first line; without colour codes."""
    lines = [ln.strip() for ln in re.sub(r"\x1b\[[0-9;]*m", "", str(e)).splitlines() if ln.strip()]
    if "## Exception summary" in lines and lines.index("## Exception summary") + 1 < len(lines):
        return lines[lines.index("## Exception summary") + 1]
    return f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__


def onnxruntime_session(model_bytes: bytes, threads: int | None = None) -> Any:
    """An ONNX Runtime session on the CPU (CPUExecutionProvider) with ``threads`` intra-op threads
    (default: torch's, ``torch.get_num_threads()``) and one inter-op thread, sequential."""
    _, ort = require_onnx()
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or torch.get_num_threads()
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3  # errors only: ORT warns about shapes it cannot infer statically
    return ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])


@dataclasses.dataclass(frozen=True)
class OnnxCheck:
    """ONNX Runtime against PyTorch on random inputs.

    Attributes:
        max_abs_diff: the largest ``|ort - torch|`` over every output and batch.
        worst_output: the output it occurs in.
        max_excess: the largest ``|ort - torch| / (atol_o + rtol * |torch|)``: passes when <= 1,
            where ``atol_o = max(atol, sensitivity_factor * sensitivity[o])``.
        per_output: output name → its largest ``|ort - torch|``.
        batches: the batch sizes compared.
        atol, rtol: the tolerance.
        sensitivity: output name → PyTorch's own largest change on it when every input pixel
            moves by ``INPUT_NUDGE`` (times a standard normal draw).
        sensitivity_factor: see ``max_excess``.
    """

    max_abs_diff: float
    worst_output: str
    max_excess: float
    per_output: dict[str, float]
    batches: tuple[int, ...]
    atol: float
    rtol: float
    sensitivity: dict[str, float] = dataclasses.field(default_factory=dict)
    sensitivity_factor: float = SENSITIVITY_FACTOR

    @property
    def passed(self) -> bool:
        return self.max_excess <= 1.0

    def summary(self) -> str:
        sens = self.sensitivity.get(self.worst_output)
        sens_text = (
            ""
            if sens is None
            else f", or {self.sensitivity_factor:g}x PyTorch's own change there for inputs moved by {INPUT_NUDGE:g} "
            f"({sens:.1e})"
        )
        return (
            f"ONNX Runtime (CPUExecutionProvider) vs PyTorch, float32, random batches of "
            f"{' and '.join(map(str, self.batches))}: max abs difference {self.max_abs_diff:.2e} "
            f"({self.worst_output}); tolerance |diff| <= {self.atol:g} + {self.rtol:g}·|torch|{sens_text} "
            f"{'met' if self.passed else f'EXCEEDED {self.max_excess:.1f}x'}"
        )


def check_onnxruntime(
    session: Any,
    model: PoseHeadModel,
    output_names: Sequence[str],
    image_size: tuple[int, int],
    batches: Sequence[int] = CHECK_BATCHES,
    atol: float = ATOL,
    rtol: float = RTOL,
    sensitivity_factor: float = SENSITIVITY_FACTOR,
) -> OnnxCheck:
    """Run ``session`` and ``model`` (eval mode, no_grad, on its own device) on random batches
    of ``image_size`` images and compare every output (see the module doc and
    :data:`SENSITIVITY_FACTOR`; 0 keeps the fixed bar alone)."""
    per_output: dict[str, float] = {}
    sensitivity: dict[str, float] = {}
    excess = 0.0
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        for i, batch in enumerate(batches):
            images, K = example_inputs(model, batch, image_size, seed=1 + i)
            nudge = INPUT_NUDGE * torch.randn(images.shape, generator=torch.Generator().manual_seed(100 + i))
            with torch.no_grad():
                expected = flatten_outputs(model(images.to(device), K.to(device)))
                nudged = dict(flatten_outputs(model((images + nudge).to(device), K.to(device))))
            got = session.run(list(output_names), {"images": images.numpy(), "K": K.numpy()})
            for (name, want), have in zip(expected, got, strict=True):
                want_np = want.detach().float().cpu().numpy()
                if have.shape != want_np.shape:
                    raise OnnxCheckError(
                        f"ONNX Runtime's {name} has shape {have.shape} at batch {batch}, PyTorch's {want_np.shape}",
                        OnnxCheck(float("inf"), name, float("inf"), {}, tuple(batches), atol, rtol),
                    )
                diff = np.abs(have.astype(np.float64) - want_np)
                per_output[name] = max(per_output.get(name, 0.0), float(diff.max(initial=0.0)))
                moved = float(np.abs(nudged[name].float().cpu().numpy() - want_np).max(initial=0.0))
                sensitivity[name] = max(sensitivity.get(name, 0.0), moved)
                atol_o = max(atol, sensitivity_factor * moved)
                ratio = diff / (atol_o + rtol * np.abs(want_np))
                excess = max(excess, float(np.nan_to_num(ratio, nan=np.inf).max(initial=0.0)))
    finally:
        model.train(was_training)
    worst = max(per_output, key=lambda k: per_output[k])
    return OnnxCheck(
        per_output[worst], worst, excess, per_output, tuple(batches), atol, rtol, sensitivity, sensitivity_factor
    )


@dataclasses.dataclass(frozen=True)
class ExportResult:
    """What :func:`export_onnx` wrote.

    Attributes:
        path: the ``.onnx`` file.
        size_bytes: its size.
        nodes: nodes of the graph; ``ops``: node count per ONNX op type.
        opset: the ONNX opset.
        image_size: ``(H, W)`` the graph takes (fixed; the batch is dynamic).
        output_names: the graph's outputs, in order.
        check: ONNX Runtime against PyTorch.
        export_seconds: the exporter's wall time.
    """

    path: str
    size_bytes: int
    nodes: int
    ops: dict[str, int]
    opset: int
    image_size: tuple[int, int]
    output_names: tuple[str, ...]
    check: OnnxCheck
    export_seconds: float


def export_onnx(
    model: PoseHeadModel,
    path: str | os.PathLike,
    *,
    image_size: tuple[int, int] | None = None,
    overwrite: bool = False,
    metadata: Mapping[str, Any] | None = None,
) -> ExportResult:
    """Export ``model`` to ``path``, check it in ONNX Runtime, and write it (atomically) if it passes.

    Args:
        model: a float32 :class:`PoseHeadModel` (any implementations: the graph gets
            :data:`EXPORT_IMPL`; the check compares against ``model`` itself).
        path: the ``.onnx`` file to write.
        image_size: ``(H, W)`` of the graph's images (default ``model.config.image_size``).
        overwrite: replace an existing ``path`` (refused otherwise).
        metadata: extra string-valued entries of the model's ``metadata_props`` (provenance);
            ``posehead.config`` (the config as JSON), ``posehead.image_size`` and
            ``posehead.outputs`` are always written.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is False (checked before exporting).
        ValueError: not a float32 model.
        OnnxUnavailableError, OnnxExportError: see :func:`to_onnx`.
        OnnxCheckError: ONNX Runtime's outputs differ beyond the tolerance (nothing written).
    """
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} already exists; replace it with --overwrite (overwrite=True)")
    dtypes = {p.dtype for p in model.parameters()}
    if dtypes != {torch.float32}:
        raise ValueError(f"ONNX export takes a float32 model, got parameters in {sorted(map(str, dtypes))}")
    onnx, _ = require_onnx()
    size = tuple(image_size or cast(PoseHeadConfig, model.config).image_size)
    hw = (int(size[0]), int(size[1]))
    t0 = time.perf_counter()
    proto, names = to_onnx(model, hw)
    seconds = time.perf_counter() - t0
    props = {
        "posehead.config": json.dumps(
            {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(model.config).items()}
        ),
        "posehead.image_size": f"{hw[0]}x{hw[1]}",
        "posehead.outputs": ",".join(names),
        "posehead.operators": json.dumps(EXPORT_IMPL),
        **{str(k): str(v) for k, v in (metadata or {}).items()},
    }
    onnx.helper.set_model_props(proto, props)
    data = proto.SerializeToString()
    check = check_onnxruntime(onnxruntime_session(data), model, names, hw)
    if not check.passed:
        raise OnnxCheckError(f"{path} not written: {check.summary()}", check)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    atomic_write(path, lambda f: f.write(data))
    ops: dict[str, int] = {}
    for node in proto.graph.node:
        ops[node.op_type] = ops.get(node.op_type, 0) + 1
    return ExportResult(
        path=path,
        size_bytes=len(data),
        nodes=len(proto.graph.node),
        ops=dict(sorted(ops.items(), key=lambda kv: -kv[1])),
        opset=OPSET,
        image_size=hw,
        output_names=tuple(names),
        check=check,
        export_seconds=seconds,
    )
