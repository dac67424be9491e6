"""What ``posehead report`` measures on one model: FLOPs, fps, and the operators it runs.

* **FLOPs** of one forward pass: ``FlopCounterMode`` (2 × multiply-adds of matmuls,
  convolutions, attention kernels and custom ops with a formula; softmax, norms and elementwise
  work are not counted), with every deformable-attention core counted once as the op-level
  formula of :mod:`attnops.flops` (added where ``FlopCounterMode`` cannot see the
  implementation), so every implementation of a model reports the same count;
* **fps**: images per second of ``model(images, K)`` under ``no_grad``, median of many
  synchronised runs after warm-up (:mod:`attnops.timing`);
* **ONNX Runtime fps**: the same, timed the same way, of the model exported to ONNX
  (:mod:`posehead.export`, checked against PyTorch first) in an ONNX Runtime CPU session with
  as many intra-op threads as torch uses; a record of why not when onnxruntime is missing or
  the export fails;
* which attnops implementation ``impl="auto"`` picks per family, and the git commit measured.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Sequence
from typing import Any, cast

import torch
from torch import nn

import attnops
from attnops.bench import SHAPES, flop_counter, make_case
from attnops.flops import ms_deform_attn_flops
from attnops.timing import measure

from .export import (
    OPSET,
    OnnxCheckError,
    OnnxUnavailableError,
    check_onnxruntime,
    error_summary,
    onnxruntime_session,
    onnxruntime_version,
    to_onnx,
)
from .models import PoseHeadModel
from .recipe import compile_model

__all__ = [
    "attention_label",
    "auto_choices",
    "count_model_flops",
    "families_in_config",
    "git_commit",
    "measure_fps",
    "measure_onnxruntime_fps",
]


def attention_label(config) -> str:
    """``"deformable (enc + dec)"``-style description of a model's operators."""
    names = {
        "global": "global",
        "shifted_window": "shifted window",
        "deformable": "deformable",
        "early_fusion": "early fusion",
    }
    enc, dec = names[config.encoder], names[config.decoder_cross_attention]
    text = f"{enc} (enc + dec)" if enc == dec else f"{enc} (enc) + {dec} (dec)"
    if config.encoder == "early_fusion":
        text = f"early fusion, {'global' if config.window_size is None else 'window'} patches (enc) + {dec} (dec)"
    if config.impl != "auto":
        text += f", impl={config.impl}"
    return text


def auto_choices(config, device: str, dtype: torch.dtype = torch.float32) -> dict[str, str]:
    """Which implementation ``impl`` resolves to for each family of the model on ``device``
    (decided by the registry for small inputs of that device and dtype)."""
    out = {}
    for family in families_in_config(config):
        try:
            case = make_case(family, SHAPES[family]["small"], 1, device, dtype)
            out[family] = attnops.select(family, config.impl, case.kwargs).name
        except Exception as e:  # noqa: BLE001 - a record, not a failure
            out[family] = f"? ({type(e).__name__})"
    return out


def families_in_config(config) -> list[str]:
    """The attnops families a model of ``config`` calls."""
    families = {config.encoder, config.decoder_cross_attention, "global"}
    if config.encoder == "early_fusion":
        families.add("global" if config.window_size is None else "shifted_window")
    return sorted(families)


def count_model_flops(model: nn.Module, images: torch.Tensor, K: torch.Tensor) -> dict[str, Any]:
    """FLOPs of ``model(images, K)`` (see the module doc).

    Every deformable-attention core is counted once, as :func:`attnops.flops.ms_deform_attn_flops`,
    whatever implementation runs it: each ``MSDeformAttn`` call's own count (what
    ``FlopCounterMode`` saw inside it, less its projections) is replaced by the formula. The
    built-in implementations count exactly the formula on the CPU (the op's registered formula;
    the reference's ``grid_sample`` and matrix product), so nothing changes for them; an
    implementation ``FlopCounterMode`` cannot see (the ``"torch"`` one on CUDA, a plugin) gets it
    added.

    Returns ``total``, ``by_op``, ``deformable`` (FLOPs of the deformable cores, from the
    formula), ``deformable_formula`` (what was added to ``FlopCounterMode``'s count for them, 0
    if it counted them all), ``method``, ``batch`` and ``image_size``.
    """
    formula: list[int] = []
    counted: list[int] = []
    frames: list[list[int]] = []  # per open MSDeformAttn call: [total at entry, FLOPs of its children]
    child_starts: list[int] = []

    def total_now() -> int:
        return int(counter.get_total_flops())

    def on_enter(module, args):
        frames.append([total_now(), 0])

    def on_exit(module, args, kwargs, output):
        query = args[0] if args else kwargs["query"]
        B, Q = query.shape[:2]
        start, children = frames.pop()
        counted.append(total_now() - start - children)
        formula.append(
            ms_deform_attn_flops(
                B=B, Q=Q, M=module.n_heads, L=module.n_levels, P=module.n_points, D=module.d_model // module.n_heads
            )
        )

    def on_child_enter(module, args):
        child_starts.append(total_now())

    def on_child_exit(module, args, output):
        frames[-1][1] += total_now() - child_starts.pop()

    hooks = []
    for m in model.modules():
        if isinstance(m, attnops.MSDeformAttn):
            hooks.append(m.register_forward_pre_hook(on_enter))
            hooks.append(m.register_forward_hook(on_exit, with_kwargs=True))
            for child in m.children():  # the projections
                hooks.append(child.register_forward_pre_hook(on_child_enter))
                hooks.append(child.register_forward_hook(on_child_exit))
    # FlopCounterMode's module tracker fails on views of parameters taken under no_grad
    # (they require grad but have no grad_fn): freeze the parameters while counting.
    requires = [p.requires_grad for p in model.parameters()]
    was_training = model.training
    counter = flop_counter()
    try:
        model.eval()
        for p in model.parameters():
            p.requires_grad_(False)
        with torch.no_grad(), counter:
            model(images, K)
    finally:
        for p, r in zip(model.parameters(), requires):
            p.requires_grad_(r)
        for h in hooks:
            h.remove()
        model.train(was_training)
    by_op = {str(k).replace("aten.", ""): int(v) for k, v in counter.get_flop_counts().get("Global", {}).items()}
    total = int(counter.get_total_flops())
    added = int(sum(formula) - sum(counted))
    if added:
        total += added
        by_op["ms_deform_attn (attnops.flops formula)"] = added
    method = "FlopCounterMode" + (" + attnops.flops formula for ms_deform_attn" if added else "")
    return {
        "total": total,
        "by_op": by_op,
        "deformable": int(sum(formula)),
        "deformable_formula": added,
        "method": method,
        "batch": int(images.shape[0]),
        "image_size": list(images.shape[-2:]),
    }


def measure_fps(
    model: nn.Module,
    images: torch.Tensor,
    K: torch.Tensor,
    device: str = "cpu",
    dtype: str = "float32",
    max_seconds: float = 1.5,
    compile: str = "off",
) -> dict[str, Any]:
    """Images per second of ``model(images, K)`` (eval mode, no_grad) on ``device``.

    ``dtype`` ``"bfloat16"``/``"float16"`` runs under autocast (CUDA), ``"float32"`` plain.
    ``compile``: a ``torch.compile`` mode (``posehead.recipe.COMPILE_MODES``) the timed calls run
    under, compiled in the warm-up; ``"off"`` runs eagerly. The model is moved to ``device`` and
    left there.
    """
    dev = torch.device(device)
    model.to(dev).eval()
    runner = compile_model(model, compile)
    x, k = images.to(dev), K.to(dev)
    amp = {"bfloat16": torch.bfloat16, "float16": torch.float16}.get(dtype)

    def run():
        with torch.no_grad(), torch.autocast(dev.type, dtype=amp, enabled=amp is not None):
            return runner(x, k)

    t = measure(run, dev, warmup=2, min_runs=5, max_seconds=max_seconds, memory=True)
    B = int(images.shape[0])
    return {
        "fps": B / t.median_s,
        "batch": B,
        "device": dev.type,
        "dtype": dtype,
        "autocast": amp is not None,
        "compile": compile,
        "threads": torch.get_num_threads(),
        "image_size": list(images.shape[-2:]),
        **t.to_dict(),
    }


def measure_onnxruntime_fps(
    model: nn.Module,
    batches: Sequence[tuple[torch.Tensor, torch.Tensor]],
    max_seconds: float = 1.5,
) -> dict[str, Any]:
    """Images per second of ``model`` exported to ONNX, in ONNX Runtime on the CPU, for each
    ``(images, K)`` of ``batches`` (one image size).

    The model is exported once in memory at that size (:func:`posehead.export.to_onnx`, batch
    dynamic) and checked against PyTorch (:func:`posehead.export.check_onnxruntime`); each batch
    is then timed as :func:`measure_fps` times PyTorch (2 warm-up runs, the median of >= 5 runs
    and as many as fit in ``max_seconds``) in a session with ``torch.get_num_threads()`` intra-op
    threads. ``model`` is left in eval mode on the CPU.

    Returns:
        ``status "done"`` with ``fps`` (one record per batch, as :func:`measure_fps`'s plus
        ``runtime``, ``provider``), ``version``, ``threads`` and ``export`` (seconds, nodes,
        opset, the check's max abs difference); or ``status "unavailable"`` (onnxruntime is not
        installed) / ``"failed"`` (the export or the check failed) with the ``reason``: a
        record, never an exception, so a model that does not export still gets its PyTorch row.
    """
    pose = cast(PoseHeadModel, model.cpu().eval())
    size = tuple(int(v) for v in batches[0][0].shape[-2:])
    threads = torch.get_num_threads()
    try:
        started = time.perf_counter()
        proto, names = to_onnx(pose, (size[0], size[1]))
        seconds = time.perf_counter() - started
        session = onnxruntime_session(proto.SerializeToString(), threads)
        check = check_onnxruntime(session, pose, names, (size[0], size[1]))
        if not check.passed:
            raise OnnxCheckError(check.summary(), check)
    except OnnxUnavailableError as e:
        return {"status": "unavailable", "reason": str(e)}
    except Exception as e:  # noqa: BLE001 - a record for the report, not a failure of the model
        return {"status": "failed", "reason": f"ONNX export or check failed: {error_summary(e)}"}
    fps = []
    for images, K in batches:
        feed = {"images": images.float().numpy(), "K": K.float().numpy()}

        def run(feed: dict[str, Any] = feed) -> Any:
            return session.run(None, feed)

        t = measure(run, "cpu", warmup=2, min_runs=5, max_seconds=max_seconds, memory=True)
        B = int(images.shape[0])
        fps.append(
            {
                "fps": B / t.median_s,
                "batch": B,
                "device": "cpu",
                "dtype": "float32",
                "runtime": "onnxruntime",
                "provider": "CPUExecutionProvider",
                "threads": threads,
                "image_size": list(size),
                **t.to_dict(),
            }
        )
    return {
        "status": "done",
        "version": onnxruntime_version(),
        "threads": threads,
        "export": {
            "seconds": seconds,
            "nodes": len(proto.graph.node),
            "opset": OPSET,
            "max_abs_diff": check.max_abs_diff,
            "worst_output": check.worst_output,
            "check_batches": list(check.batches),
        },
        "fps": fps,
    }


def git_commit() -> str | None:
    """The short commit of the code that runs (``+dirty`` with local changes); outside a git checkout
    (a copied tree) ``$POSEHEAD_COMMIT`` if set, else None."""
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
        )
        if out.returncode == 0:
            return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return os.environ.get("POSEHEAD_COMMIT") or None
