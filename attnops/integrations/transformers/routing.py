"""``use_attnops``: route transformers' deformable attention cores to attnops, and undo it.

What is patched (every change is recorded and put back by :meth:`AttnopsRoute.remove`):

=================  ==========================================  =====================================
family convention  one model (``use_attnops(model)``)          globally (``use_attnops()``)
=================  ==========================================  =====================================
``"layer"``        each core module's ``forward`` (bound to    the core class's ``forward``
                   the instance, as ``kernels.kernelize``
                   does)
``"v1"``/``"v2"``  each attention module's ``forward``, to     the module-level function
by module name     run with this route's implementation in     (a dispatcher that calls attnops)
                   scope; the module-level function becomes a
                   dispatcher while any route needs it
``"v2"`` on        each attention module's                     a descriptor on the attention class
``self``           ``ms_deformable_attn_core``                 that reads every instance's function
                                                               through attnops
=================  ==========================================  =====================================

A model's own route wins over the global one. One object is routed once at a time: routing it
again raises until the earlier route is removed. If something else replaces a patched attribute
afterwards (``kernels.kernelize``, ``model.set_use_kernels``), removing the route leaves that
replacement alone and warns. A ``copy.deepcopy`` of a routed model is routed too, by nothing that
undoes it; remove the route before pickling the whole model (``state_dict`` is unaffected).
"""

from __future__ import annotations

import importlib
import threading
import types
import warnings
from collections.abc import Callable
from contextvars import ContextVar
from typing import Any

import torch
from torch import nn

from ...registry import registry
from .cores import ATTNOPS_IMPL, layer_class, routed_function, routed_impl
from .families import FAMILIES, Family, deformable_modules

__all__ = ["AttnopsRoute", "restore_transformers", "use_attnops"]

_MISSING = object()
_LOCK = threading.RLock()
#: The routes not yet removed, oldest first.
_ACTIVE: list[AttnopsRoute] = []
#: The implementation of the model route whose attention module is running (module-name functions).
_SCOPED_IMPL: ContextVar[str | None] = ContextVar("attnops_transformers_impl", default=None)


class _Swap:
    """One attribute of an instance, class or module replaced; :meth:`undo` puts it back."""

    def __init__(self, owner: Any, name: str, new: Any, where: str) -> None:
        self.owner, self.name, self.new, self.where = owner, name, new, where
        self.previous = vars(owner).get(name, _MISSING)
        setattr(owner, name, new)

    def undo(self) -> None:
        if vars(self.owner).get(self.name, _MISSING) is not self.new:
            warnings.warn(
                f"{self.where}.{self.name} was replaced after use_attnops() routed it (by kernels' kernelize "
                "or another patch); removing the route left that replacement as it is",
                RuntimeWarning,
                stacklevel=4,
            )
            return
        if self.previous is _MISSING:
            delattr(self.owner, self.name)
        else:
            setattr(self.owner, self.name, self.previous)


class _Dispatcher:
    """Stands in for a family's module-level core function while a route needs it.

    Calls attnops with the implementation of the model route in scope, else the global route's,
    else transformers' own function.
    """

    def __init__(self, family: Family, module: types.ModuleType, original: Callable[..., torch.Tensor]) -> None:
        self.family, self.module, self.original = family, module, original
        self.global_impl: str | None = None
        self.users = 0
        self._routed: dict[str, Callable[..., torch.Tensor]] = {}

    def __call__(self, *args: Any, **kwargs: Any) -> torch.Tensor:
        impl = _SCOPED_IMPL.get() or self.global_impl
        if impl is None:
            return self.original(*args, **kwargs)
        fn = self._routed.get(impl)
        if fn is None:
            fn = self._routed[impl] = routed_function(self.family.convention, impl, self.original)
        return fn(*args, **kwargs)


#: (modeling module, function name) -> its dispatcher, while installed.
_DISPATCHERS: dict[tuple[str, str], _Dispatcher] = {}


def _acquire(family: Family) -> _Dispatcher:
    assert family.function is not None
    key = (family.module, family.function)
    dispatcher = _DISPATCHERS.get(key)
    if dispatcher is None:
        module = importlib.import_module(family.module)
        dispatcher = _Dispatcher(family, module, getattr(module, family.function))
        setattr(module, family.function, dispatcher)
        _DISPATCHERS[key] = dispatcher
    dispatcher.users += 1
    return dispatcher


class _Release:
    """Undo of :func:`_acquire`: the last user puts transformers' function back."""

    def __init__(self, dispatcher: _Dispatcher) -> None:
        self.dispatcher = dispatcher

    def undo(self) -> None:
        d = self.dispatcher
        d.users -= 1
        if d.users:
            return
        name = d.family.function
        assert name is not None
        del _DISPATCHERS[(d.family.module, name)]
        if getattr(d.module, name) is d:
            setattr(d.module, name, d.original)
        else:
            warnings.warn(
                f"{d.family.module}.{name} was replaced after use_attnops() routed it; removing the route "
                "left that replacement as it is",
                RuntimeWarning,
                stacklevel=4,
            )


class _GlobalImpl:
    """The global route of a dispatcher; undo ends it."""

    def __init__(self, dispatcher: _Dispatcher, impl: str) -> None:
        self.dispatcher = dispatcher
        dispatcher.global_impl = impl

    def undo(self) -> None:
        self.dispatcher.global_impl = None


class _RoutedAttribute:
    """Data descriptor on an attention class (a global route of D-FINE, DEIMv2): reading an
    instance's core function gives it routed to attnops.

    A data descriptor wins over the instance dict, so instances built before the route are
    routed too; each ``__init__`` still stores transformers' function in its instance dict
    (``__set__``), which is what every instance reads again once the descriptor is gone. A
    function a model route stored there is returned as it is (the model's route wins).
    """

    def __init__(self, family: Family, impl: str) -> None:
        assert family.attribute is not None
        self.name, self.convention, self.impl = family.attribute, family.convention, impl
        self._routed: dict[Any, Callable[..., torch.Tensor]] = {}
        setattr(self, ATTNOPS_IMPL, impl)

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        try:
            stored = vars(obj)[self.name]
        except KeyError:
            raise AttributeError(f"{type(obj).__name__!r} object has no attribute {self.name!r}") from None
        if routed_impl(stored) is not None:
            return stored
        fn = self._routed.get(stored)
        if fn is None:
            fn = self._routed[stored] = routed_function(self.convention, self.impl, stored)
        return fn

    def __set__(self, obj: Any, value: Any) -> None:
        vars(obj)[self.name] = value

    def __delete__(self, obj: Any) -> None:
        del vars(obj)[self.name]


def _scoped_forward(impl: str, previous: Callable[..., Any] | None) -> Callable[..., Any]:
    """An attention module's ``forward`` that runs with ``impl`` in scope for the dispatcher.

    ``previous``: an instance-level forward to call (a hook's wrapper); None calls the class's.
    """

    def forward(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
        token = _SCOPED_IMPL.set(impl)
        try:
            if previous is None:
                return type(self).forward(self, *args, **kwargs)
            return previous(*args, **kwargs)
        finally:
            _SCOPED_IMPL.reset(token)

    setattr(forward, ATTNOPS_IMPL, impl)
    return forward


def _refuse_twice(where: str, current: Any) -> None:
    impl = routed_impl(current)
    if impl is not None:
        raise ValueError(
            f"{where} is already routed to attnops (impl={impl!r}) by an earlier use_attnops(); "
            "call .remove() on that route (or restore_transformers()) first"
        )


class AttnopsRoute:
    """What one :func:`use_attnops` call changed. ``remove()`` (or leaving ``with``) undoes it.

    Attributes:
        impl: the attnops implementation the cores run (``"auto"``: chosen per call).
        model: the routed model, or None for a global route.
        families: titles of the routed families (``"Deformable DETR"``, ...).
        modules: a model route's patched module names (``model.named_modules()`` names).
        skipped: a global route's families that were not routed, each with the reason (a
            modeling module this transformers lacks, or shaped otherwise).
    """

    def __init__(
        self,
        impl: str,
        model: nn.Module | None,
        changes: list[Any],
        families: list[str],
        modules: list[str],
        skipped: list[str],
    ) -> None:
        self.impl, self.model = impl, model
        self.families = tuple(dict.fromkeys(families))
        self.modules, self.skipped = tuple(modules), tuple(skipped)
        self._changes = changes

    @property
    def active(self) -> bool:
        return bool(self._changes)

    def remove(self) -> None:
        """Put back everything this route changed (once; later calls do nothing)."""
        with _LOCK:
            changes, self._changes = self._changes, []
            for change in reversed(changes):
                change.undo()
            if changes:
                _ACTIVE.remove(self)

    def __enter__(self) -> AttnopsRoute:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def __repr__(self) -> str:
        target = "all models" if self.model is None else type(self.model).__name__
        what = f"{len(self.modules)} modules" if self.model is not None else f"{len(self.families)} families"
        state = "active" if self.active else "removed"
        return f"AttnopsRoute(impl={self.impl!r}, {target}, {what}: {', '.join(self.families)}; {state})"


def _route_model(model: nn.Module, impl: str, changes: list[Any]) -> tuple[list[str], list[str]]:
    found = list(deformable_modules(model))
    if not found:
        known = ", ".join(f.title for f in FAMILIES)
        raise ValueError(
            f"{type(model).__name__} has no deformable attention core that attnops can route: none of its "
            f"{sum(1 for _ in model.modules())} modules is a transformers MultiScaleDeformableAttention layer or a "
            f"deformable attention module of a known family ({known}). Pass a model of one of those families "
            "(or call use_attnops() without a model to route every family globally)"
        )
    families, modules = [], []
    for name, module, family in found:
        where = f"{type(model).__name__}.{name}" if name else type(model).__name__
        if family.convention == "layer":
            _refuse_twice(where, vars(module).get("forward"))
            new = types.MethodType(layer_class(impl).forward, module)
            changes.append(_Swap(module, "forward", new, where))
        elif family.attribute is not None:
            current = vars(module).get(family.attribute)
            _refuse_twice(where, current)
            if current is None:
                raise ValueError(f"{where} ({type(module).__name__}) has no {family.attribute!r} to route")
            changes.append(_Swap(module, family.attribute, routed_function(family.convention, impl, current), where))
        else:
            previous = vars(module).get("forward")
            _refuse_twice(where, previous)
            changes.append(_Release(_acquire(family)))
            new = types.MethodType(_scoped_forward(impl, previous), module)
            changes.append(_Swap(module, "forward", new, where))
        families.append(family.title)
        modules.append(name)
    return families, modules


def _route_globally(impl: str, changes: list[Any]) -> tuple[list[str], list[str]]:
    families, skipped = [], []
    for family in FAMILIES:
        try:
            module = importlib.import_module(family.module)
        except ImportError as exc:
            skipped.append(f"{family.title}: {family.module} does not import ({exc})")
            continue
        name = family.owner if family.function is None or family.attribute is not None else family.function
        if not hasattr(module, name):
            skipped.append(f"{family.title}: {family.module} has no {name} (another transformers version)")
            continue
        where = f"{family.module}.{name}"
        if family.convention == "layer":
            cls = getattr(module, family.owner)
            _refuse_twice(where, vars(cls).get("forward"))
            changes.append(_Swap(cls, "forward", layer_class(impl).forward, where))
        elif family.attribute is not None:
            cls = getattr(module, family.owner)
            _refuse_twice(where, vars(cls).get(family.attribute))
            changes.append(_Swap(cls, family.attribute, _RoutedAttribute(family, impl), where))
        else:
            dispatcher = _acquire(family)
            changes.append(_Release(dispatcher))
            if dispatcher.global_impl is not None:
                raise ValueError(
                    f"{where} is already routed to attnops globally (impl={dispatcher.global_impl!r}) by an "
                    "earlier use_attnops(); call .remove() on that route (or restore_transformers()) first"
                )
            changes.append(_GlobalImpl(dispatcher, impl))
        families.append(family.title)
    if not families:
        raise ValueError("use_attnops() found no family to route in this transformers: " + "; ".join(skipped))
    return families, skipped


def use_attnops(model: nn.Module | None = None, impl: str = "auto") -> AttnopsRoute:
    """Run the deformable attention core of transformers models on :func:`attnops.ms_deform_attn`.

    Args:
        model: a transformers model (any ``nn.Module`` holding one): only its modules are
            routed. None: every family's core is routed globally (its classes and functions),
            for models built before and after the call.
        impl: the attnops implementation (``"auto"``: the fastest that runs the inputs, chosen
            per call; or a name from ``attnops.list_implementations("deformable")``).

    Returns:
        An :class:`AttnopsRoute`; ``.remove()`` (or ``with use_attnops(model): ...``) undoes the
        patch, and :func:`restore_transformers` undoes every route.

    Raises:
        TypeError: ``model`` is not an ``nn.Module``.
        ValueError: ``model`` holds no deformable attention core of a known family (the message
            lists them), or it (or, globally, a family) is already routed.
        UnknownImplementationError: ``impl`` is not a deformable implementation.

    The result has the dtype transformers' core returns (under bf16 autocast: float32); see
    :mod:`~attnops.integrations.transformers.cores` for how every argument is mapped.
    """
    if model is not None and not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module (a transformers model) or None, got {type(model).__name__}")
    if impl != "auto":
        registry.implementation("deformable", impl)  # unknown names fail here, not at the first forward
    changes: list[Any] = []
    with _LOCK:
        try:
            if model is None:
                families, skipped = _route_globally(impl, changes)
                modules: list[str] = []
            else:
                (families, modules), skipped = _route_model(model, impl, changes), []
        except BaseException:
            for change in reversed(changes):
                change.undo()
            raise
        route = AttnopsRoute(impl, model, changes, families, modules, skipped)
        _ACTIVE.append(route)
    return route


def restore_transformers() -> int:
    """Remove every route still active, newest first; returns how many there were."""
    with _LOCK:
        routes = list(reversed(_ACTIVE))
        for route in routes:
            route.remove()
    return len(routes)
