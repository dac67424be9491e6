"""``posehead report``: the per-operator comparison of the paper, measured on this machine.

For every model — the four presets (baseline, model_a, model_b, model_c), each
``--operator family[:impl]`` named on the command line, and every third-party implementation
of a built-in family found in the ``attnops.operators`` plugin group — the report measures

* **parameters**: ``sum(p.numel() for p in model.parameters())``;
* **FLOPs** of one forward pass of one image at the input size: ``FlopCounterMode``
  (2 × multiply-adds of matmuls, convolutions, attention kernels and custom ops with a
  formula; softmax, norms and elementwise work are not counted), plus, for deformable
  attention run by an implementation ``FlopCounterMode`` cannot see (``grid_sample``,
  ``embedding_bag``), the op-level formula of :mod:`attnops.flops`, so every implementation
  of a model reports the same count;
* **fps** at batch 1 and at a larger batch: images per second of ``model(images, K)`` under
  ``no_grad``, median of many synchronised runs after warm-up (:mod:`attnops.timing`), on the
  CPU (threads recorded) and, when present, on CUDA (bf16 autocast by default);
* **accuracy** after training with a stated budget (``posehead.train``) or from a given
  checkpoint: AUC of ADD-S, AUC of ADD(-S) (0–10 cm) and ADD(-S) < 0.1·diameter
  (``posehead.evaluate``), on the embedded synthetic benchmark or a BOP dataset (``--data``).

It writes ``report.md`` (the paper's table: model | attention | AUC ADD-S | AUC ADD(-S) |
params | FLOPs | fps, then the details), ``report.json`` (every number with its settings:
device, dtype, batch, threads, image size, training budget, dataset, date, torch version) and
PNG plots (``posehead.plots``). Both files are rewritten after every model, so an interrupted
run keeps what it finished; ``--resume`` reuses the finished models of a previous run with
the same settings and continues an interrupted training from its checkpoint.

``--quick`` is the small setting that runs all four presets end to end in about 12 minutes on
a 2-core CPU (see :data:`QUICK`); its numbers show the tooling works and how the operators
compare in cost, not what the models reach with a real training budget.

    posehead report --quick --out benchmarks/results
    posehead report --minutes-per-model 30 --data /data/ycbv --image-size 240x320 --out runs/ycbv
    posehead report --checkpoint model_b=runs/b/last.pt --operator deformable:reference --out runs/r
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

__all__ = [
    "FAMILY_PRESET",
    "PRESET_ORDER",
    "QUICK",
    "ModelSpec",
    "ReportSettings",
    "count_model_flops",
    "measure_fps",
    "model_specs",
    "run_report",
    "write_report",
]

REPORT_FORMAT = "posehead-report-v1"

PRESET_ORDER = ("baseline", "model_a", "model_b", "model_c")

#: Which preset a model built around an operator family starts from.
FAMILY_PRESET = {"global": "baseline", "shifted_window": "model_a", "deformable": "model_b", "early_fusion": "model_c"}

#: ``--quick``: small enough for four models in under 15 minutes on a shared 2-core CPU.
QUICK: dict[str, Any] = {
    "image_size": (96, 128),  # the embedded synthetic benchmark's native size: no resizing
    "model_overrides": dict(d_model=64, n_heads=4, ffn_dim=128, encoder_layers=2, decoder_layers=2,
                            num_objects=10, stem_channels=16, dropout=0.0),
    "minutes_per_model": 2.25,
    "batch_size": 8,
    "lr": 1e-3,  # a few hundred steps: a high peak rate (clipped at norm 0.1) learns most
    "warmup_steps": 50,
    "eval_images": 60,
    "fps_batch": 8,
    "fps_seconds": 1.5,
    "threads": 1,  # one thread: on a CPU shared with other jobs, 2 OpenMP threads stall on each other
}


# ----------------------------------------------------------------------------- what is measured


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """One row of the report.

    Attributes:
        key: unique name (``"model_b"``, ``"model_b[deformable:reference]"``).
        preset: ``posehead.build_model`` preset.
        overrides: model overrides on top of the report's (e.g. ``{"impl": "reference"}``).
        operator: ``"family:impl"`` this row is about, or None for a plain preset.
        checkpoint: evaluate this checkpoint instead of training.
        source: ``"preset"``, ``"--operator"`` or ``"plugin <module>"``.
    """

    key: str
    preset: str
    overrides: dict = dataclasses.field(default_factory=dict)
    operator: str | None = None
    checkpoint: str | None = None
    source: str = "preset"


def _families_in(preset: str, overrides: dict) -> list[str]:
    """The attnops families a model built from ``preset`` calls."""
    import posehead

    return _families_in_config(posehead.get_config(preset, **{k: v for k, v in overrides.items() if k != "impl"}))


def _operator_spec(text: str, base_overrides: dict, source: str = "--operator") -> ModelSpec:
    import attnops

    family, _, impl = text.partition(":")
    impl = impl or "auto"
    if family not in FAMILY_PRESET:
        known = ", ".join(FAMILY_PRESET)
        if family in attnops.list_operators():
            raise ValueError(
                f"--operator {text}: the pose model has no encoder built from operator family {family!r} "
                f"(it builds {known}); a new family needs an encoder in posehead/encoders.py")
        raise ValueError(f"--operator {text}: unknown operator family {family!r}; pose-model families: {known}")
    if impl != "auto":
        attnops.registry.implementation(family, impl)  # unknown names fail here, with the known ones
    preset = FAMILY_PRESET[family]
    missing = [f for f in _families_in(preset, base_overrides)
               if impl != "auto" and impl not in attnops.get(f).implementations]
    if missing:
        # posehead's config has one ``impl`` for every operator of the model
        raise ValueError(
            f"--operator {text}: {preset} also calls {', '.join(missing)}, which have no implementation "
            f"{impl!r}, and PoseHeadConfig.impl applies to every operator of the model; a per-family "
            "impl setting in posehead.model is needed for this")
    key = preset if impl == "auto" else f"{preset}[{family}:{impl}]"
    return ModelSpec(key, preset, {} if impl == "auto" else {"impl": impl}, f"{family}:{impl}", source=source)


def plugin_implementations() -> list[tuple[str, str, str]]:
    """(family, impl, module) of implementations of the pose-model families that come from
    outside the attnops package (third-party plugins of the ``attnops.operators`` group)."""
    import attnops

    found = []
    for family in FAMILY_PRESET:
        for name, impl in attnops.get(family).implementations.items():
            module = getattr(impl.fn, "__module__", "") or ""
            if not (module == "attnops" or module.startswith("attnops.")):
                found.append((family, name, module))
    return found


def model_specs(
    presets: Sequence[str] = PRESET_ORDER,
    operators: Sequence[str] = (),
    checkpoints: dict[str, str] | None = None,
    base_overrides: dict | None = None,
    plugins: bool = True,
) -> tuple[list[ModelSpec], list[str]]:
    """The rows of the report and notes about plugin operators that cannot be measured."""
    import attnops

    checkpoints = dict(checkpoints or {})
    base = dict(base_overrides or {})
    specs: list[ModelSpec] = []
    notes: list[str] = []

    def add(spec: ModelSpec) -> None:
        if all(s.key != spec.key for s in specs):
            specs.append(dataclasses.replace(spec, checkpoint=checkpoints.pop(spec.key, None)))

    for preset in presets:
        add(ModelSpec(preset, preset))
    for text in operators:
        add(_operator_spec(text, base))
    if plugins:
        for family, impl, module in plugin_implementations():
            try:
                add(_operator_spec(f"{family}:{impl}", base, source=f"plugin {module}"))
            except ValueError as e:
                notes.append(f"plugin implementation {family}:{impl} ({module}) not measured: {e}")
        for name in attnops.list_operators():
            op = attnops.get(name)
            if op.source != "builtin" and name not in FAMILY_PRESET:
                notes.append(f"plugin operator {name!r} ({op.source}) not measured: the pose model has no "
                             "encoder built from it")
    if checkpoints:
        raise ValueError(f"--checkpoint for unknown model(s) {sorted(checkpoints)}; models: "
                         f"{', '.join(s.key for s in specs)}")
    return specs, notes


def attention_label(config) -> str:
    """``"deformable (enc + dec)"``-style description of a model's operators."""
    names = {"global": "global", "shifted_window": "shifted window", "deformable": "deformable",
             "early_fusion": "early fusion"}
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
    import attnops
    from attnops.bench import SHAPES, make_case

    out = {}
    for family in _families_in_config(config):
        try:
            case = make_case(family, SHAPES[family]["small"], 1, device, dtype)
            out[family] = attnops.select(family, config.impl, case.kwargs).name
        except Exception as e:  # noqa: BLE001 - a record, not a failure
            out[family] = f"? ({type(e).__name__})"
    return out


def _families_in_config(config) -> list[str]:
    families = {config.encoder, config.decoder_cross_attention, "global"}
    if config.encoder == "early_fusion":
        families.add("global" if config.window_size is None else "shifted_window")
    return sorted(families)


# ----------------------------------------------------------------------------- FLOPs and fps


def count_model_flops(model: nn.Module, images: torch.Tensor, K: torch.Tensor) -> dict[str, Any]:
    """FLOPs of ``model(images, K)`` (see the module doc). Returns ``total``, ``by_op``,
    ``deformable_formula`` (FLOPs added from :mod:`attnops.flops`, 0 if none) and ``method``."""
    import attnops
    from attnops.bench import flop_counter
    from attnops.flops import ms_deform_attn_flops

    formula: list[int] = []

    def on_deformable(module, args, kwargs, output):
        query = args[0] if args else kwargs["query"]
        B, Q = query.shape[:2]
        formula.append(ms_deform_attn_flops(B=B, Q=Q, M=module.n_heads, L=module.n_levels, P=module.n_points,
                                            D=module.d_model // module.n_heads))

    hooks = [m.register_forward_hook(on_deformable, with_kwargs=True)
             for m in model.modules() if isinstance(m, attnops.MSDeformAttn)]
    # FlopCounterMode's module tracker fails on views of parameters taken under no_grad
    # (they require grad but have no grad_fn): freeze the parameters while counting.
    requires = [p.requires_grad for p in model.parameters()]
    was_training = model.training
    try:
        model.eval()
        for p in model.parameters():
            p.requires_grad_(False)
        with torch.no_grad(), flop_counter() as counter:
            model(images, K)
    finally:
        for p, r in zip(model.parameters(), requires):
            p.requires_grad_(r)
        for h in hooks:
            h.remove()
        model.train(was_training)
    by_op = {str(k).replace("aten.", ""): int(v) for k, v in counter.get_flop_counts().get("Global", {}).items()}
    counted_deformable = sum(v for k, v in by_op.items() if "deform" in k)
    total = int(counter.get_total_flops())
    added = 0
    if formula and counted_deformable == 0:
        added = int(sum(formula))
        total += added
        by_op["ms_deform_attn (attnops.flops formula)"] = added
    method = "FlopCounterMode" + (" + attnops.flops formula for ms_deform_attn" if added else "")
    return {"total": total, "by_op": by_op, "deformable_formula": added, "method": method,
            "batch": int(images.shape[0]), "image_size": list(images.shape[-2:])}


def measure_fps(
    model: nn.Module,
    images: torch.Tensor,
    K: torch.Tensor,
    device: str = "cpu",
    dtype: str = "float32",
    max_seconds: float = 1.5,
) -> dict[str, Any]:
    """Images per second of ``model(images, K)`` (eval mode, no_grad) on ``device``.

    ``dtype`` ``"bfloat16"``/``"float16"`` runs under autocast (CUDA), ``"float32"`` plain.
    The model is moved to ``device`` and left there.
    """
    from attnops.timing import measure

    dev = torch.device(device)
    model.to(dev).eval()
    x, k = images.to(dev), K.to(dev)
    amp = {"bfloat16": torch.bfloat16, "float16": torch.float16}.get(dtype)

    def run():
        with torch.no_grad(), torch.autocast(dev.type, dtype=amp, enabled=amp is not None):
            return model(x, k)

    t = measure(run, dev, warmup=2, min_runs=5, max_seconds=max_seconds, memory=True)
    B = int(images.shape[0])
    return {"fps": B / t.median_s, "batch": B, "device": dev.type, "dtype": dtype,
            "autocast": amp is not None, "threads": torch.get_num_threads(),
            "image_size": list(images.shape[-2:]), **t.to_dict()}


# ----------------------------------------------------------------------------- settings


@dataclasses.dataclass
class ReportSettings:
    """Everything the numbers depend on (stored in report.json)."""

    out: str
    data: str | None = None
    presets: tuple[str, ...] = PRESET_ORDER
    operators: tuple[str, ...] = ()
    checkpoints: dict = dataclasses.field(default_factory=dict)
    plugins: bool = True
    quick: bool = False
    image_size: tuple[int, int] | None = None
    model_overrides: dict = dataclasses.field(default_factory=dict)
    minutes_per_model: float | None = None
    steps_per_model: int | None = None
    batch_size: int = 8
    lr: float = 1e-4
    warmup_steps: int = 100
    train_split: str = "auto"
    test_split: str = "test"
    eval_images: int | None = None
    fps_batch: int = 8
    fps_seconds: float = 2.0
    cuda_dtype: str = "bfloat16"
    threads: int | None = None
    device: str = "auto"
    seed: int = 0
    workers: int = 0
    progress: bool = True
    resume: bool = False

    def signature(self) -> dict:
        """What a finished model's numbers depend on; --resume reuses a model only if equal."""
        return {k: _jsonable(getattr(self, k)) for k in (
            "data", "image_size", "model_overrides", "minutes_per_model", "steps_per_model", "batch_size",
            "lr", "warmup_steps", "train_split", "test_split", "eval_images", "fps_batch", "cuda_dtype",
            "threads", "device", "seed")}


def _jsonable(v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _git_commit() -> str | None:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5)
        if out.returncode == 0:
            return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return None


# ----------------------------------------------------------------------------- one model


def _train_device(setting: str) -> torch.device:
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(setting)


def _build_or_train(spec: ModelSpec, s: ReportSettings, root: str, previous: dict | None):
    """(model on CPU, training record, interrupted?)."""
    from .train import TrainConfig, build_model_from_checkpoint, load_checkpoint, train

    if spec.checkpoint:
        ckpt = load_checkpoint(spec.checkpoint)
        model = build_model_from_checkpoint(ckpt)
        record = {"source": "checkpoint", "checkpoint": spec.checkpoint, "steps": int(ckpt["step"]),
                  "epochs": int(ckpt["epoch"]), "minutes": float(ckpt["elapsed_s"]) / 60.0,
                  "preset": ckpt["model_config"]["preset"], "overrides": ckpt["model_config"]["overrides"],
                  "trained_on": ckpt.get("dataset", {}).get("names")}
        return model, record, False
    out = os.path.join(s.out, "checkpoints", _safe(spec.key))
    os.makedirs(out, exist_ok=True)
    ignore = os.path.join(s.out, "checkpoints", ".gitignore")
    if not os.path.exists(ignore):  # checkpoints are large and reproducible: keep them out of git
        with open(ignore, "w") as f:
            f.write("*\n")
    config = TrainConfig(
        out=out, data=root, preset=spec.preset, model_overrides={**s.model_overrides, **spec.overrides},
        train_split=s.train_split, test_split="",  # evaluated by the report, not during training
        image_size=s.image_size, minutes=s.minutes_per_model, max_steps=s.steps_per_model,
        batch_size=s.batch_size, lr=s.lr, warmup_steps=s.warmup_steps, device=s.device, seed=s.seed,
        workers=s.workers, progress=s.progress, log_every=10,
    )
    resume = None
    ckpt_path = os.path.join(out, "last.pt")
    if s.resume and previous is not None and previous.get("status") == "interrupted" and os.path.isfile(ckpt_path):
        resume = ckpt_path
    last: dict = {}

    def on_step(step: int, values: dict) -> None:
        last.update(values)

    result = train(config, resume=resume, on_step=on_step)
    record = {"source": "trained", "checkpoint": result.checkpoint, "steps": result.step, "epochs": result.epoch,
              "minutes": result.elapsed_s / 60.0, "resumed_from": resume,
              "budget": {"minutes": s.minutes_per_model, "max_steps": s.steps_per_model},
              "final_loss": last.get("loss", _last_loss(os.path.join(out, "train_log.jsonl"))),
              "final_loss_terms": {k: v for k, v in last.items() if k.startswith("loss")}}
    return result.model.cpu(), record, result.interrupted


def _last_loss(log_path: str) -> float | None:
    last = None
    try:
        with open(log_path) as f:
            for line in f:
                rec = json.loads(line)
                if "loss" in rec:
                    last = rec["loss"]
    except (OSError, ValueError):
        return None
    return last


def _train_split_name(train_set) -> str:
    parts = getattr(train_set, "datasets", [train_set])
    return ",".join(str(getattr(p, "split", "?")) for p in parts)


def _safe(key: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in key)


def _example_batch(dataset, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    from .data import collate

    images, K, _ = collate([dataset[i % len(dataset)] for i in range(batch)])
    return images, K


def _evaluate(model: nn.Module, test_set, objects, s: ReportSettings) -> dict[str, Any]:
    from .evaluate import evaluate_model

    device = _train_device(s.device)
    model.to(device)
    result = evaluate_model(model, test_set, objects, device=device, batch_size=s.batch_size,
                            max_images=s.eval_images, progress=s.progress)
    model.cpu()
    summary = result.summary()
    return {**{k: _finite_or_none(v) for k, v in summary.items()}, "split": result.split,
            "device": device.type, "seconds_per_image": result.seconds_per_image,
            "per_class": [dataclasses.asdict(r) for r in result.rows]}


def _finite_or_none(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _measure_model(model: nn.Module, s: ReportSettings, test_set) -> dict[str, Any]:
    config = model.config
    images1, K1 = _example_batch(test_set, 1)
    imagesB, KB = _example_batch(test_set, s.fps_batch)
    entry: dict[str, Any] = {
        "attention": attention_label(config),
        "config": _jsonable(dataclasses.asdict(config)),
        "params": sum(p.numel() for p in model.parameters()),
        "trainable_params": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "auto_implementations": {"cpu": auto_choices(config, "cpu")},
    }
    model.cpu()
    entry["flops"] = count_model_flops(model, images1, K1)
    fps = [measure_fps(model, images1, K1, "cpu", "float32", s.fps_seconds),
           measure_fps(model, imagesB, KB, "cpu", "float32", s.fps_seconds)]
    if torch.cuda.is_available():
        entry["auto_implementations"]["cuda"] = auto_choices(config, "cuda")
        for dtype in dict.fromkeys([s.cuda_dtype, "float32"]):
            fps.append(measure_fps(model, images1, K1, "cuda", dtype, s.fps_seconds))
            fps.append(measure_fps(model, imagesB, KB, "cuda", dtype, s.fps_seconds))
        model.cpu()
    entry["fps"] = fps
    return entry


# ----------------------------------------------------------------------------- the run


def _load_previous(path: str) -> dict | None:
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    return data if data.get("format") == REPORT_FORMAT else None


def run_report(s: ReportSettings) -> dict[str, Any]:
    """Measure every model of ``s`` and write the report; returns the report dict.

    Raises ``KeyboardInterrupt`` after writing the partial report if interrupted."""
    from attnops.timing import environment

    from .data import ensure_default_dataset
    from .evaluate import MeanPoseBaseline
    from .train import TrainConfig, open_datasets

    started = time.perf_counter()
    if s.threads is not None:
        torch.set_num_threads(s.threads)
    os.makedirs(s.out, exist_ok=True)
    json_path = os.path.join(s.out, "report.json")
    previous = _load_previous(json_path) if s.resume else None
    prev_models = {}
    if previous and previous.get("settings", {}).get("signature") == s.signature():
        prev_models = {m["key"]: m for m in previous.get("models", [])}
    elif previous and s.progress:
        print("--resume: the previous report's settings differ; measuring every model again", flush=True)

    root = s.data if s.data is not None else ensure_default_dataset(progress=s.progress)
    data_cfg = TrainConfig(out=s.out, data=root, train_split=s.train_split, test_split=s.test_split,
                           image_size=s.image_size, max_steps=1, progress=s.progress)
    train_set, test_set, objects = open_datasets(data_cfg)
    if test_set is None:
        raise FileNotFoundError(f"{root}: no test split {s.test_split!r} to evaluate on")
    specs, notes = model_specs(s.presets, s.operators, s.checkpoints, s.model_overrides, s.plugins)
    synth_path = os.path.join(root, "posehead_synth.json")
    synthetic = json.load(open(synth_path)) if os.path.isfile(synth_path) else None
    first_image = test_set[0][0]
    image_size = list(first_image.shape[-2:])

    report: dict[str, Any] = {
        "format": REPORT_FORMAT,
        "settings": {
            **_jsonable(dataclasses.asdict(s)),
            "signature": s.signature(),
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "git_commit": _git_commit(),
            "environment": environment("cpu"),
            "cuda": environment("cuda") if torch.cuda.is_available() else None,
            "dataset": {"root": os.path.abspath(root), "synthetic": synthetic,
                        "default": s.data is None, "train_split": _train_split_name(train_set),
                        "train_images": len(train_set), "test_split": s.test_split, "test_images": len(test_set),
                        "eval_images": min(len(test_set), s.eval_images or len(test_set)),
                        "classes": list(objects.names), "symmetric": objects.symmetric.tolist(),
                        "image_size": image_size},
            "train_device": _train_device(s.device).type,
            "notes": notes,
        },
        "models": [],
        "floor": None,
        "wall_seconds": None,
    }

    def save() -> None:
        report["wall_seconds"] = time.perf_counter() - started
        try:
            report["load_average_end"] = round(os.getloadavg()[0], 2)
        except OSError:
            pass
        write_report(report, s.out)

    if s.progress:
        print(f"posehead report: {len(specs)} model(s) [{', '.join(sp.key for sp in specs)}] on {root} "
              f"({len(train_set)} train / {report['settings']['dataset']['eval_images']} eval images of "
              f"{image_size[0]}x{image_size[1]}); {torch.get_num_threads()} CPU thread(s); "
              f"training device {report['settings']['train_device']}", flush=True)
    try:
        floor_model = MeanPoseBaseline.fit(train_set, len(objects))
        report["floor"] = {"predictor": "mean training pose (posehead.evaluate.MeanPoseBaseline)",
                           **_evaluate(floor_model, test_set, objects, s)}
        save()
        for i, spec in enumerate(specs, 1):
            prev = prev_models.get(spec.key)
            if prev is not None and prev.get("status") == "done" and prev.get("checkpoint_given") == spec.checkpoint:
                report["models"].append(prev)
                if s.progress:
                    print(f"[{i}/{len(specs)}] {spec.key}: reused from the previous report", flush=True)
                save()
                continue
            if s.progress:
                budget = (f"checkpoint {spec.checkpoint}" if spec.checkpoint else
                          " / ".join(x for x in (f"{s.minutes_per_model:g} min" if s.minutes_per_model else "",
                                                 f"{s.steps_per_model} steps" if s.steps_per_model else "") if x))
                print(f"[{i}/{len(specs)}] {spec.key}: {budget}", flush=True)
            entry: dict[str, Any] = {"key": spec.key, "preset": spec.preset, "operator": spec.operator,
                                     "source": spec.source, "overrides": {**s.model_overrides, **spec.overrides},
                                     "checkpoint_given": spec.checkpoint, "status": "running"}
            report["models"].append(entry)
            t0 = time.perf_counter()
            try:
                model, training, interrupted = _build_or_train(spec, s, root, prev)
                entry["training"] = training
                if interrupted:
                    entry["status"] = "interrupted"
                    save()
                    raise KeyboardInterrupt
                entry.update(_measure_model(model, s, test_set))
                entry["accuracy"] = _evaluate(model, test_set, objects, s)
            except Exception as e:  # one model that breaks (a NaN loss, a kernel) must not stop the others
                entry.update(status="failed", error=f"{type(e).__name__}: {e}")
                save()
                print(f"  {spec.key} FAILED: {entry['error']}", file=sys.stderr, flush=True)
                continue
            entry["status"] = "done"
            entry["seconds"] = time.perf_counter() - t0
            save()
            if s.progress:
                acc = entry["accuracy"]
                print(f"  {spec.key}: AUC ADD-S {_pct(acc['auc_add_s'])}, AUC ADD(-S) {_pct(acc['auc_add_or_add_s'])}, "
                      f"{entry['params'] / 1e6:.2f} M params, {entry['flops']['total'] / 1e9:.3f} GFLOPs, "
                      f"{entry['fps'][0]['fps']:.1f} fps (CPU, batch 1); {entry['seconds']:.0f} s", flush=True)
    except KeyboardInterrupt:
        for m in report["models"]:
            if m.get("status") == "running":
                m["status"] = "interrupted"
        save()
        raise
    save()
    return report


# ----------------------------------------------------------------------------- writing


def _pct(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.1f}"


def _flops_text(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v / 1e9:.3g} G" if v >= 1e9 else f"{v / 1e6:.3g} M"


def _params_text(v: int | None) -> str:
    if v is None:
        return "-"
    return f"{v / 1e6:.3g} M" if v >= 1e6 else f"{v / 1e3:.3g} k"


def main_fps(entry: dict) -> dict | None:
    """The fps figure of the main table: CUDA batch 1 when measured, else CPU batch 1."""
    fps = entry.get("fps") or []
    cuda = [f for f in fps if f["device"] == "cuda" and f["batch"] == 1]
    cpu = [f for f in fps if f["device"] == "cpu" and f["batch"] == 1]
    return (cuda or cpu or [None])[0]


def format_markdown(report: dict) -> str:
    s = report["settings"]
    ds = s["dataset"]
    env = s["environment"]
    done = [m for m in report["models"] if m.get("status") == "done"]
    lines = [f"# posehead report{' (--quick)' if s.get('quick') else ''}", ""]
    budget = " or ".join(x for x in (
        f"{s['minutes_per_model']:g} min (wall clock, evaluation excluded)" if s.get("minutes_per_model") else "",
        f"{s['steps_per_model']} steps" if s.get("steps_per_model") else "") if x) or "none (checkpoints)"
    if ds.get("synthetic"):
        data_name = ("the embedded synthetic benchmark" if ds.get("default") else "a synthetic dataset") + \
            f" (posehead.data.synthetic, `{ds['root']}`)"
    else:
        data_name = f"BOP dataset `{ds['root']}`"
    fps_dev = "CUDA" if any((main_fps(m) or {}).get("device") == "cuda" for m in done) else "CPU"
    lines += [
        f"{s['date']}; torch {env['torch']}; git {s.get('git_commit') or '?'}; "
        f"training on {s['train_device']}; total wall time {report['wall_seconds'] / 60:.1f} min.",
        "",
        f"- **Data**: {data_name}: {ds['train_images']} training images ({ds['train_split']}), accuracy on "
        f"{ds['eval_images']} of {ds['test_images']} `{ds['test_split']}` images, {ds['image_size'][0]}x{ds['image_size'][1]} "
        f"pixels, {len(ds['classes'])} classes.",
        f"- **Training budget**: {budget} per model, batch {s['batch_size']}, "
        f"AdamW lr {s['lr']:g}, warm-up {s['warmup_steps']} steps, seed {s['seed']}; "
        f"model overrides {json.dumps(s['model_overrides']) if s['model_overrides'] else 'none (paper sizes)'}.",
        f"- **CPU**: {env['device_name']}, {env['threads']} torch thread(s) of {env['cpu_count']} cores"
        f"{'; shared with other jobs while measuring (load average ' + str(env.get('load_average_1min')) + ' at the start), so CPU times are noisy' if env.get('load_average_1min', 0) and env.get('load_average_1min', 0) > 0.5 * env['cpu_count'] else ''}.",
    ]
    if s.get("cuda"):
        lines.append(f"- **GPU**: {s['cuda']['device_name']} (CUDA {s['cuda'].get('cuda')}), fps in "
                     f"{s['cuda_dtype']} autocast and float32.")
    if s.get("quick"):
        used = {k: s.get(k, v) for k, v in QUICK.items() if k != "model_overrides"}  # with any overrides
        lines.append(f"- **--quick settings**: {', '.join(f'{k}={v}' for k, v in used.items())}"
                     f"; model {json.dumps(QUICK['model_overrides'])}. Small on purpose: they show the tooling and "
                     "how the operators compare in cost; a few minutes of CPU training is far from the paper's "
                     "accuracy (compare with the mean-pose floor row).")
    end_load = report.get("load_average_end")
    if env.get("nice"):
        lines.append(f"- The run was niced ({env['nice']}) on a CPU shared with other jobs; load average "
                     f"{env.get('load_average_1min')} at the start, {end_load} at the end.")
    lines += [
        f"- **FLOPs**: one forward pass of one {ds['image_size'][0]}x{ds['image_size'][1]} image, 2 x multiply-adds "
        "(FlopCounterMode; deformable sampling by the attnops.flops formula where the implementation is invisible to it).",
        f"- **fps**: images/s of `model(images, K)` in eval mode under no_grad, median of >= 5 timed runs after "
        f"2 warm-up runs; main table: {fps_dev} batch 1{', float32' if fps_dev == 'CPU' else ', ' + s['cuda_dtype']}.",
        "",
        f"| model | attention | AUC ADD-S | AUC ADD(-S) | params | FLOPs | fps ({fps_dev}, batch 1) |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in report["models"]:
        if m.get("status") != "done":
            why = m.get("status", "?") + (f": {m['error']}" if m.get("error") else "")
            lines.append(f"| {m['key']} | {m.get('attention', '-')} | ({why}) | - | - | - | - |")
            continue
        acc, f = m["accuracy"], main_fps(m)
        fps_text = f"{f['fps']:.1f}" if f else "-"
        lines.append(f"| {m['key']} | {m['attention']} | {_pct(acc['auc_add_s'])} | {_pct(acc['auc_add_or_add_s'])} | "
                     f"{_params_text(m['params'])} | {_flops_text(m['flops']['total'])} | {fps_text} |")
    if report.get("floor"):
        fl = report["floor"]
        lines.append(f"| *mean training pose* | *none (the floor a model must clear)* | {_pct(fl['auc_add_s'])} | "
                     f"{_pct(fl['auc_add_or_add_s'])} | - | - | - |")
    lines += ["", "AUC over 0-10 cm thresholds, in %; ADD(-S) uses ADD-S for symmetric classes.", ""]
    if done:
        lines += ["## Details", "",
                  "| model | ADD(-S) < 0.1d | detected | train steps | train min | final loss | "
                  + " | ".join(_fps_header(f) for f in done[0]["fps"]) + " | impl (CPU auto) |",
                  "|---|---|---|---|---|---|" + "---|" * len(done[0]["fps"]) + "---|"]
        for m in done:
            acc, tr = m["accuracy"], m["training"]
            fps_cells = " | ".join(f"{f['fps']:.1f}" for f in m["fps"])
            impls = ", ".join(f"{k}={v}" for k, v in m["auto_implementations"]["cpu"].items())
            loss = tr.get("final_loss")
            lines.append(f"| {m['key']} | {_pct(acc['accuracy_add_or_add_s_01d'])} | {_pct(acc['detected_fraction'])} | "
                         f"{tr['steps']} | {tr['minutes']:.2f} | {'-' if loss is None else f'{loss:.3g}'} | "
                         f"{fps_cells} | {impls} |")
        lines += ["", "fps columns: device, dtype, batch; CPU threads as above. Every number with its settings is "
                  "in report.json.", "",
                  "![accuracy vs fps](accuracy_vs_fps.png)", "", "![FLOPs and parameters](flops_params.png)", ""]
    for note in s.get("notes") or []:
        lines.append(f"- note: {note}")
    return "\n".join(lines).rstrip() + "\n"


def _fps_header(f: dict) -> str:
    return f"fps {f['device']} {f['dtype']} b{f['batch']}"


def write_report(report: dict, out: str) -> dict[str, str]:
    """Write report.json, report.md and the plots into ``out``; returns their paths."""
    from . import plots

    os.makedirs(out, exist_ok=True)
    paths = {"json": os.path.join(out, "report.json"), "md": os.path.join(out, "report.md")}
    for key, text in (("json", json.dumps(_jsonable(report), indent=1, default=float, allow_nan=False)),
                      ("md", format_markdown(report))):
        tmp = paths[key] + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, paths[key])  # a reader never sees half a file
    done = [m for m in report["models"] if m.get("status") == "done"]
    if done:
        paths.update(plots.write_plots(done, out, main_fps, report.get("floor")))
    return paths


# ----------------------------------------------------------------------------- CLI


def _parse_checkpoint(text: str) -> tuple[str, str]:
    from .cli import split_key_value

    return split_key_value(text, "--checkpoint takes MODEL=PATH (e.g. model_b=runs/b/last.pt)")


def add_subparser(subparsers) -> None:
    from .cli import non_negative_int, parse_size, positive_float, positive_int
    from .train import _parse_override

    p = subparsers.add_parser(
        "report",
        help="per-operator report: params, FLOPs, fps and accuracy of every preset (report.md/json, plots)",
        description="Train (or load) every preset and named operator, then measure parameters, FLOPs, fps and "
        "pose accuracy; writes OUT/report.md, OUT/report.json and PNG plots, updated after every model.",
    )
    p.add_argument("--out", default="report", help="output folder (default ./report)")
    p.add_argument("--quick", action="store_true",
                   help="small settings for a 2-core CPU, all four presets in ~12 min: "
                   + ", ".join(f"{k}={v}" for k, v in QUICK.items() if k != "model_overrides")
                   + "; model " + json.dumps(QUICK["model_overrides"]))
    p.add_argument("--data", default=None, help="BOP dataset folder (default: the embedded synthetic benchmark)")
    p.add_argument("--presets", default=",".join(PRESET_ORDER),
                   help="comma-separated presets to include (default all four; '' for none)")
    p.add_argument("--operator", action="append", default=[], metavar="FAMILY[:IMPL]",
                   help="also measure the preset built around FAMILY with implementation IMPL (repeatable), "
                   "e.g. deformable:reference")
    p.add_argument("--no-plugins", action="store_true",
                   help="leave out third-party implementations found in the attnops.operators plugin group")
    p.add_argument("--checkpoint", action="append", default=[], type=_parse_checkpoint, metavar="MODEL=PATH",
                   help="evaluate this checkpoint for MODEL instead of training it (repeatable)")
    p.add_argument("--minutes-per-model", type=positive_float, default=None,
                   help="training budget per model in wall-clock minutes")
    p.add_argument("--steps-per-model", type=positive_int, default=None, help="training budget in optimiser steps")
    p.add_argument("--image-size", type=parse_size, default=None, help="resize images to HEIGHTxWIDTH")
    p.add_argument("--set", dest="overrides", type=_parse_override, action="append", default=[],
                   metavar="KEY=VALUE", help="model override for every model (JSON value; repeatable)")
    p.add_argument("--batch-size", type=positive_int, default=None, help="training / evaluation batch (default 8)")
    p.add_argument("--lr", type=positive_float, default=None, help="peak learning rate (default 1e-4; quick 1e-3)")
    p.add_argument("--warmup-steps", type=non_negative_int, default=None, help="linear warm-up steps")
    p.add_argument("--eval-images", type=positive_int, default=None, help="evaluate on the first N test images")
    p.add_argument("--test-split", default="test", help="split to evaluate (default test)")
    p.add_argument("--train-split", default="auto", help="training split(s) (default: as posehead train)")
    p.add_argument("--fps-batch", type=positive_int, default=None, help="the larger fps batch (default 8)")
    p.add_argument("--fps-seconds", type=positive_float, default=None, help="timed seconds per fps figure (default 2)")
    p.add_argument("--cuda-dtype", choices=("bfloat16", "float16", "float32"), default="bfloat16",
                   help="autocast dtype of the CUDA fps figures (float32 is always measured too)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (quick: 1)")
    p.add_argument("--device", default="auto", help="training / evaluation device: auto (default), cpu, cuda")
    p.add_argument("--seed", type=int, default=0, help="seed of weights and data order (default 0)")
    p.add_argument("--workers", type=non_negative_int, default=0, help="data loader processes (default 0)")
    p.add_argument("--resume", action="store_true",
                   help="reuse finished models of OUT/report.json (same settings) and resume an interrupted one")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_run_report)


def settings_from_args(args: argparse.Namespace) -> ReportSettings:
    q = QUICK if args.quick else {}

    def pick(name: str, default: Any) -> Any:
        v = getattr(args, name, None)
        return v if v is not None else q.get(name, default)

    presets = tuple(p.strip() for p in args.presets.split(",") if p.strip())
    import posehead

    unknown = [p for p in presets if p not in posehead.list_presets()]
    if unknown:
        raise ValueError(f"unknown preset(s) {unknown}; presets: {', '.join(posehead.list_presets())}")
    checkpoints = dict(args.checkpoint)
    minutes = args.minutes_per_model if args.minutes_per_model is not None else (
        None if args.steps_per_model else q.get("minutes_per_model"))
    s = ReportSettings(
        out=args.out, data=args.data, presets=presets, operators=tuple(args.operator), checkpoints=checkpoints,
        plugins=not args.no_plugins, quick=args.quick, image_size=pick("image_size", None),
        model_overrides={**q.get("model_overrides", {}), **dict(args.overrides)},
        minutes_per_model=minutes, steps_per_model=args.steps_per_model,
        batch_size=pick("batch_size", 8), lr=pick("lr", 1e-4), warmup_steps=pick("warmup_steps", 100),
        train_split=args.train_split, test_split=args.test_split, eval_images=pick("eval_images", None),
        fps_batch=pick("fps_batch", 8), fps_seconds=pick("fps_seconds", 2.0), cuda_dtype=args.cuda_dtype,
        threads=pick("threads", None), device=args.device, seed=args.seed, workers=args.workers,
        progress=not args.quiet, resume=args.resume,
    )
    return s


def _needs_budget(s: ReportSettings) -> bool:
    return s.minutes_per_model is None and s.steps_per_model is None


def _run_report(args: argparse.Namespace) -> int:
    from .data import BOPFormatError
    from .train import CheckpointError

    try:
        s = settings_from_args(args)
        specs, _ = model_specs(s.presets, s.operators, s.checkpoints, s.model_overrides, s.plugins)
        if not specs:
            raise ValueError("nothing to measure: give --presets, --operator or plugin implementations")
        untrained = [sp.key for sp in specs if not sp.checkpoint]
        if untrained and _needs_budget(s):
            raise ValueError(f"{', '.join(untrained)} need a training budget: --minutes-per-model or "
                             "--steps-per-model (or --quick, or --checkpoint MODEL=PATH)")
        start = time.perf_counter()
        report = run_report(s)
    except KeyboardInterrupt:
        print(f"\ninterrupted: partial report in {os.path.join(args.out, 'report.md')}; "
              "continue with the same command plus --resume", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, BOPFormatError, CheckpointError) as e:
        print(f"posehead report: error: {e}", file=sys.stderr)
        return 2
    with open(os.path.join(s.out, "report.md")) as f:
        print("\n" + f.read())
    print(f"wrote {os.path.join(s.out, 'report.md')}, report.json and plots in "
          f"{(time.perf_counter() - start) / 60:.1f} min")
    failed = [m["key"] for m in report["models"] if m.get("status") != "done"]
    return 1 if failed else 0
