"""The rows of a ``posehead report``: which models it measures.

The four presets; each ``--operator family[:impl]`` named on the command line (the preset built
around that family, run by that implementation); and every third-party implementation of a
built-in family found in the ``attnops.operators`` plugin group. Each row trains, loads a
checkpoint, or evaluates its preset's reference weights.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import attnops

from .measure import families_in_config
from .models import FAMILY_PRESET, PRESET_ORDER, get_config

__all__ = ["ModelSpec", "model_specs", "plugin_implementations"]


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
        pretrained: evaluate the preset's reference weights (``build_model(preset,
            pretrained=True)``, with ``overrides`` naming only the implementation) instead of training.
    """

    key: str
    preset: str
    overrides: dict = dataclasses.field(default_factory=dict)
    operator: str | None = None
    checkpoint: str | None = None
    source: str = "preset"
    pretrained: bool = False


def _families_in(preset: str, overrides: dict) -> list[str]:
    """The attnops families a model built from ``preset`` calls."""
    return families_in_config(get_config(preset, **{k: v for k, v in overrides.items() if k != "impl"}))


def _operator_spec(text: str, base_overrides: dict, source: str = "--operator") -> ModelSpec:
    family, _, impl = text.partition(":")
    impl = impl or "auto"
    if family not in FAMILY_PRESET:
        known = ", ".join(FAMILY_PRESET)
        if family in attnops.list_operators():
            raise ValueError(
                f"--operator {text}: the pose model has no encoder built from operator family {family!r} "
                f"(it builds {known}); a new family needs an encoder in posehead/models/encoders.py"
            )
        raise ValueError(f"--operator {text}: unknown operator family {family!r}; pose-model families: {known}")
    if impl != "auto":
        attnops.registry.implementation(family, impl)  # unknown names fail here, with the known ones
    preset = FAMILY_PRESET[family]
    missing = [
        f for f in _families_in(preset, base_overrides) if impl != "auto" and impl not in attnops.get(f).implementations
    ]
    if missing:
        # posehead's config has one ``impl`` for every operator of the model
        raise ValueError(
            f"--operator {text}: {preset} also calls {', '.join(missing)}, which have no implementation "
            f"{impl!r}, and PoseHeadConfig.impl applies to every operator of the model; a per-family "
            "impl setting in posehead.models.config is needed for this"
        )
    key = preset if impl == "auto" else f"{preset}[{family}:{impl}]"
    return ModelSpec(key, preset, {} if impl == "auto" else {"impl": impl}, f"{family}:{impl}", source=source)


def plugin_implementations() -> list[tuple[str, str, str]]:
    """(family, impl, module) of implementations of the pose-model families that come from
    outside the attnops package (third-party plugins of the ``attnops.operators`` group)."""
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
    pretrained: bool = False,
) -> tuple[list[ModelSpec], list[str]]:
    """The rows of the report and notes about plugin operators that cannot be measured.

    ``pretrained``: rows without a ``checkpoints`` entry evaluate their preset's reference weights."""
    checkpoints = dict(checkpoints or {})
    base = dict(base_overrides or {})
    specs: list[ModelSpec] = []
    notes: list[str] = []

    def add(spec: ModelSpec) -> None:
        if all(s.key != spec.key for s in specs):
            checkpoint = checkpoints.pop(spec.key, None)
            specs.append(dataclasses.replace(spec, checkpoint=checkpoint, pretrained=pretrained and not checkpoint))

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
                notes.append(
                    f"plugin operator {name!r} ({op.source}) not measured: the pose model has no encoder built from it"
                )
    if checkpoints:
        raise ValueError(
            f"--checkpoint for unknown model(s) {sorted(checkpoints)}; models: {', '.join(s.key for s in specs)}"
        )
    return specs, notes
