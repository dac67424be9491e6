"""Operator families, their implementations, dispatch and third-party plugins.

An :class:`Operator` is a family with one functional signature (``"deformable"``,
``"shifted_window"``, ...). An :class:`Implementation` is one way of computing it
(``"reference"``, ``"sdpa"``, ``"torch"``, ``"triton"``) and *declares* what it can run:
devices, dtypes, whether it is differentiable, and any further limits as a function that
returns readable reasons. Dispatch is then data-driven:

* ``impl="auto"`` takes the implementation with the highest priority for the inputs'
  device among those with no reasons;
* a named implementation that cannot run the inputs raises ``ValueError`` with its reasons;
* an unknown name raises :class:`UnknownImplementationError` (a ``KeyError`` *and* a
  ``ValueError``) naming the known ones.

An implementation is declared where it is defined, with the :func:`implementation`
decorator (timm's ``@register_model``)::

    @implementation("deformable", "torch", priority={"cpu": 10, "cuda": 5}, tolerances=TOLERANCES)
    def ms_deform_attn_torch(value, spatial_shapes, level_start_index, sampling_locations,
                             attention_weights): ...

It is called with the family's validated inputs as keyword arguments (``fn(**inputs.kwargs())``).

Third-party packages add operators or implementations through the entry-point group
``attnops.operators``: each entry point is a ``register(registry)`` callable; it declares its
functions with ``implementation(..., registry=registry)``. Plugins are
loaded once, before the first lookup of any kind (``get``, ``select``, ``implementation``,
``list_*``; afterwards a boolean test), so ``impl="auto"``, a named implementation and
``attnops list`` see the same implementations whatever is called first. One that fails is
reported (``attnops list``, a warning and :attr:`Registry.plugin_errors`), never fatal.
Nothing can replace a built-in.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import threading
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch

__all__ = [
    "ENTRY_POINT_GROUP",
    "Implementation",
    "Operator",
    "Registry",
    "UnknownImplementationError",
    "UnknownOperatorError",
    "implementation",
    "operator_module",
    "registry",
]

ENTRY_POINT_GROUP = "attnops.operators"

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


class UnknownOperatorError(KeyError, ValueError):
    """An operator name that is not registered. Both a ``KeyError`` and a ``ValueError``."""

    def __str__(self) -> str:  # KeyError would print the message with quotes around it
        return str(self.args[0])


class UnknownImplementationError(KeyError, ValueError):
    """An implementation name that is not registered for the operator."""

    def __str__(self) -> str:
        return str(self.args[0])


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


@dataclasses.dataclass(frozen=True)
class Implementation:
    """One way of computing an operator, with its capabilities declared as data.

    Attributes:
        operator: the family name this implements.
        name: short name used for ``impl=...`` (``"reference"``, ``"sdpa"``, ``"triton"``).
        fn: the functional core; called with the family's validated inputs as keyword
            arguments, ``fn(**inputs.kwargs())`` (it trusts them: no second validation).
        devices: device types it can run on (``"cpu"``, ``"cuda"``).
        dtypes: floating dtypes of the main input it accepts.
        priority: ``{device_type: priority}`` for ``impl="auto"``: the highest wins; a device
            that is runnable but missing here is never auto-chosen (e.g. Triton under the CPU
            interpreter).
        differentiable: whether autograd through ``fn`` is supported.
        check: optional ``check(inputs) -> list[str]`` for further limits (shapes, options);
            ``inputs`` is the family's Inputs object (or a dict of the same names).
            It must read only tensor metadata: it runs on every call.
        available: optional ``available() -> str | None``; a string says why the
            implementation cannot run on this machine at all (a missing package).
        tolerances: ``{dtype: (atol, rtol)}`` the tests use against the reference.
        description: one line for ``attnops list``.
    """

    operator: str
    name: str
    fn: Callable[..., Any]
    devices: tuple[str, ...] = ("cpu", "cuda")
    dtypes: tuple[torch.dtype, ...] = FLOAT_DTYPES
    priority: Mapping[str, int] = dataclasses.field(default_factory=dict)
    differentiable: bool = True
    check: Callable[[Mapping[str, Any]], list[str]] | None = None
    available: Callable[[], str | None] | None = None
    tolerances: Mapping[torch.dtype, tuple[float, float]] = dataclasses.field(
        default_factory=lambda: {
            torch.float64: (1e-10, 1e-8),
            torch.float32: (1e-5, 1e-4),
            torch.float16: (2e-3, 2e-2),
            torch.bfloat16: (2e-2, 5e-2),
        }
    )
    description: str = ""

    def unavailable_reason(self) -> str | None:
        """Why this implementation can't run on this machine at all, or None."""
        return self.available() if self.available is not None else None

    def not_supported_reasons(self, inputs: Mapping[str, Any]) -> list[str]:
        """Readable reasons why this implementation can't run ``inputs``; empty = it can.

        ``inputs`` maps argument names to values (a family's Inputs object or a dict); the
        first tensor among them decides the device and dtype checked against the declared
        capabilities.
        """
        reasons: list[str] = []
        missing = self.unavailable_reason()
        if missing:
            reasons.append(missing)
        tensors = [v for v in inputs.values() if isinstance(v, torch.Tensor)]
        if tensors:
            main = tensors[0]
            if main.device.type not in self.devices:
                reasons.append(f"device {main.device.type!r} not supported (supports {', '.join(self.devices)})")
            if main.dtype not in self.dtypes:
                reasons.append(
                    f"dtype {_dtype_name(main.dtype)} not supported "
                    f"(supports {', '.join(_dtype_name(d) for d in self.dtypes)})"
                )
            if not self.differentiable and torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
                reasons.append("inputs require grad but this implementation has no backward")
        if self.check is not None and not missing:
            reasons.extend(self.check(inputs))
        return reasons

    def supports(self, inputs: Mapping[str, Any]) -> bool:
        return not self.not_supported_reasons(inputs)


@dataclasses.dataclass
class Operator:
    """An operator family: one functional signature, several implementations.

    Attributes:
        name: registry key (``"global"``, ``"shifted_window"``, ``"deformable"``, ...).
        description: one line for ``attnops list``.
        function: the public functional entry point (takes ``impl=``), if any.
        module: the ``nn.Module`` class that owns the projections, if any.
        implementations: name → :class:`Implementation`.
        source: ``"builtin"`` or the plugin's entry-point name.
    """

    name: str
    description: str = ""
    function: Callable[..., Any] | None = None
    module: type | None = None
    implementations: dict[str, Implementation] = dataclasses.field(default_factory=dict)
    source: str = "builtin"


class Registry:
    """Holds operator families and implementations; see the module docstring."""

    def __init__(self, entry_point_group: str | None = ENTRY_POINT_GROUP) -> None:
        self._operators: dict[str, Operator] = {}
        self._entry_point_group = entry_point_group
        self._plugins_loaded = entry_point_group is None
        self._lock = threading.RLock()
        self._loading_source: str | None = None
        #: ``(entry point name, error message)`` for each plugin that failed.
        self.plugin_errors: list[tuple[str, str]] = []
        #: bumped by every change to the families or their implementations, so that what a
        #: caller remembers of a :meth:`select` (``attnops.deformable.call_cache``) can tell
        #: it is stale
        self.generation = 0

    # ----------------------------------------------------------------- registration
    def register_operator(self, operator: Operator) -> Operator:
        """Add a family. Raises ``ValueError`` if the name is taken (nothing is replaced)."""
        with self._lock:
            if operator.name in self._operators:
                raise ValueError(
                    f"operator {operator.name!r} is already registered "
                    f"(by {self._operators[operator.name].source}); pick another name"
                )
            if self._loading_source is not None:
                operator.source = self._loading_source
            self._operators[operator.name] = operator
            self.generation += 1
            return operator

    def register_implementation(self, impl: Implementation) -> Implementation:
        """Add an implementation to an existing family. A taken name raises ``ValueError``."""
        with self._lock:
            op = self._operators.get(impl.operator)
            if op is None:
                raise UnknownOperatorError(
                    f"cannot add implementation {impl.name!r}: unknown operator "
                    f"{impl.operator!r}; known: {', '.join(sorted(self._operators)) or 'none'}"
                )
            if impl.name == "auto":
                raise ValueError("'auto' is reserved for automatic dispatch")
            if impl.name in op.implementations:
                raise ValueError(
                    f"implementation {impl.name!r} of operator {impl.operator!r} is already "
                    "registered; built-ins cannot be replaced, pick another name"
                )
            op.implementations[impl.name] = impl
            self.generation += 1
            return impl

    # ----------------------------------------------------------------- plugins
    def load_plugins(self) -> None:
        """Load the entry-point plugins once. Failures are recorded and warned, never raised.

        Not while ``torch.compile`` traces (TorchDynamo can trace neither the lock nor the
        imports): a process whose first call is compiled sees the built-in implementations
        there, and the first eager call loads the plugins."""
        if self._plugins_loaded or torch.compiler.is_compiling():
            return
        with self._lock:
            if self._plugins_loaded:
                return
            self._plugins_loaded = True
            from importlib.metadata import entry_points

            group = self._entry_point_group
            assert group is not None  # a registry without a group starts with _plugins_loaded set
            try:
                eps = list(entry_points(group=group))
            except Exception as exc:  # a broken metadata file must not break import
                self._plugin_failed("<entry points>", exc)
                return
            for ep in eps:
                self._load_one(ep)

    def _load_one(self, ep: Any) -> None:
        before = {name: dict(op.implementations) for name, op in self._operators.items()}
        self._loading_source = f"plugin {ep.name!r}"
        try:
            register = ep.load()
            register(self)
        except Exception as exc:
            # roll back whatever the plugin managed to add before failing
            for name in list(self._operators):
                if name not in before:
                    del self._operators[name]
                else:
                    self._operators[name].implementations = before[name]
            self.generation += 1
            self._plugin_failed(ep.name, exc)
        finally:
            self._loading_source = None

    def _plugin_failed(self, name: str, exc: BaseException) -> None:
        message = f"{type(exc).__name__}: {exc}"
        self.plugin_errors.append((name, message))
        warnings.warn(
            f"attnops plugin {name!r} (entry point group {self._entry_point_group!r}) "
            f"failed to load and was skipped: {message}",
            RuntimeWarning,
            stacklevel=3,
        )

    # ----------------------------------------------------------------- lookup
    def get(self, name: str) -> Operator:
        """The family called ``name``; unknown names raise :class:`UnknownOperatorError`."""
        if not self._plugins_loaded:  # every lookup goes through here: plugins first
            self.load_plugins()
        op = self._operators.get(name)
        if op is None:
            raise UnknownOperatorError(
                f"unknown operator {name!r}; known operators: {', '.join(self.list_operators())}"
            )
        return op

    def list_operators(self, pattern: str = "*") -> list[str]:
        """Sorted operator names matching the shell-style ``pattern`` (plugins included)."""
        self.load_plugins()
        return sorted(n for n in self._operators if fnmatch.fnmatchcase(n, pattern))

    def list_implementations(self, name: str) -> list[str]:
        """Implementation names of operator ``name``, highest CUDA-then-CPU priority first."""
        op = self.get(name)

        def key(impl: Implementation) -> tuple[int, int, str]:
            return (-impl.priority.get("cuda", -1), -impl.priority.get("cpu", -1), impl.name)

        return [impl.name for impl in sorted(op.implementations.values(), key=key)]

    def implementation(self, name: str, impl: str) -> Implementation:
        """The implementation ``impl`` of operator ``name``."""
        op = self.get(name)
        found = op.implementations.get(impl) if isinstance(impl, str) else None  # a list is unhashable
        if found is None:
            raise UnknownImplementationError(
                f"unknown implementation {impl!r} for operator {name!r}; "
                f"known: 'auto', {', '.join(repr(n) for n in self.list_implementations(name))}"
            )
        return found

    # ----------------------------------------------------------------- dispatch
    def select(self, name: str, impl: str, inputs: Mapping[str, Any]) -> Implementation:
        """Choose the implementation that runs ``inputs``.

        Args:
            name: operator family.
            impl: ``"auto"`` or an implementation name.
            inputs: argument name → value (tensors first: the first tensor decides device
                and dtype).

        Raises:
            ValueError: the named implementation (or, for ``"auto"``, every one) cannot run
                the inputs; the message lists every reason.
            UnknownImplementationError: ``impl`` is not registered.
        """
        if impl != "auto":
            chosen = self.implementation(name, impl)
            reasons = chosen.not_supported_reasons(inputs)
            if reasons:
                raise ValueError(
                    f"{name} implementation {impl!r} cannot run these inputs: "
                    + "; ".join(reasons)
                    + ". Use impl='auto' or one of: "
                    + ", ".join(self.list_implementations(name))
                )
            return chosen
        op = self.get(name)
        device = next((v.device.type for v in inputs.values() if isinstance(v, torch.Tensor)), "cpu")
        candidates = sorted(
            (i for i in op.implementations.values() if device in i.priority),
            key=lambda i: -i.priority[device],
        )
        all_reasons: list[str] = []
        for candidate in candidates:
            reasons = candidate.not_supported_reasons(inputs)
            if not reasons:
                return candidate
            all_reasons.append(f"{candidate.name}: {'; '.join(reasons)}")
        raise ValueError(
            f"no {name} implementation can run these inputs on {device!r}: "
            + (" | ".join(all_reasons) if all_reasons else "none is registered for this device")
        )


#: The process-wide registry the built-in operators register into.
registry = _BUILTIN = Registry()


def implementation(
    operator: str,
    name: str,
    *,
    devices: tuple[str, ...] = ("cpu", "cuda"),
    dtypes: tuple[torch.dtype, ...] = FLOAT_DTYPES,
    priority: Mapping[str, int] | None = None,
    differentiable: bool = True,
    check: Callable[[Mapping[str, Any]], list[str]] | None = None,
    available: Callable[[], str | None] | None = None,
    tolerances: Mapping[torch.dtype, tuple[float, float]] | None = None,
    description: str = "",
    registry: Registry | None = None,
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Declare the decorated function as implementation ``name`` of family ``operator``.

    The keywords are the :class:`Implementation` fields (capabilities as data); the record
    is added to ``registry`` (the process-wide one by default; a plugin passes the registry
    its ``register(registry)`` receives) and the function is returned unchanged.
    """
    fields: dict[str, Any] = dict(
        devices=devices,
        dtypes=dtypes,
        priority=dict(priority or {}),
        differentiable=differentiable,
        check=check,
        available=available,
        description=description,
    )
    if tolerances is not None:
        fields["tolerances"] = tolerances
    target = _BUILTIN if registry is None else registry

    def declare(fn: Callable[..., Any]) -> Callable[..., Any]:
        target.register_implementation(Implementation(operator, name, fn, **fields))
        return fn

    return declare


def operator_module(operator: str, registry: Registry | None = None) -> Callable[[type], type]:
    """Class decorator: the ``nn.Module`` of family ``operator`` (its :attr:`Operator.module`).

    The module calls the family's functional core, so it is defined after the operator is
    registered (in ``functional.py``) and attaches itself here.
    """

    def attach(cls: type) -> type:
        # runs while attnops is imported: no lookup, which would load the plugins too early
        (_BUILTIN if registry is None else registry)._operators[operator].module = cls
        return cls

    return attach


def register_operator(operator: Operator) -> Operator:
    return registry.register_operator(operator)


def register_implementation(impl: Implementation) -> Implementation:
    return registry.register_implementation(impl)


def list_operators(pattern: str = "*") -> list[str]:
    return registry.list_operators(pattern)


def list_implementations(name: str) -> list[str]:
    return registry.list_implementations(name)


def get(name: str) -> Operator:
    return registry.get(name)


def select(name: str, impl: str, inputs: Mapping[str, Any]) -> Implementation:
    return registry.select(name, impl, inputs)
