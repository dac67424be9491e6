"""Registry: listing, auto dispatch, forced-implementation errors and entry-point plugins."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import warnings

import pytest
import torch

import attnops
from attnops.registry import (
    Implementation,
    Operator,
    Registry,
    UnknownImplementationError,
    UnknownOperatorError,
)

BUILTIN_FAMILIES = ["deformable", "early_fusion", "global", "shifted_window"]


def _toy_registry() -> Registry:
    reg = Registry(entry_point_group=None)
    reg.register_operator(Operator("toy", description="x + 1"))
    reg.register_implementation(Implementation("toy", "reference", fn=lambda x: x + 1, priority={"cpu": 0, "cuda": 0}))
    reg.register_implementation(
        Implementation(
            "toy",
            "fast",
            fn=lambda x: x + 1,
            dtypes=(torch.float32,),
            priority={"cpu": 10},
            check=lambda inputs: ["x must have 2 dims"] if inputs["x"].dim() != 2 else [],
        )
    )
    reg.register_implementation(
        Implementation("toy", "gpu_only", fn=lambda x: x + 1, devices=("cuda",), priority={"cuda": 50})
    )
    reg.register_implementation(
        Implementation("toy", "missing", fn=lambda x: x, priority={"cpu": 99}, available=lambda: "pkg is not installed")
    )
    return reg


def test_builtin_families_are_listed_sorted():
    names = attnops.list_operators()
    assert names == sorted(names)
    for family in BUILTIN_FAMILIES:
        assert family in names
        impls = attnops.list_implementations(family)
        assert "reference" in impls and len(impls) >= 2, (family, impls)


def test_wildcard_listing():
    reg = _toy_registry()
    reg.register_operator(Operator("toy_two"))
    assert reg.list_operators("toy*") == ["toy", "toy_two"]
    assert reg.list_operators("nothing*") == []


def test_auto_picks_highest_priority_runnable():
    reg = _toy_registry()
    x32 = torch.randn(3, 4)
    # 'missing' has the top CPU priority but is unavailable; 'fast' wins on fp32 2-D input
    assert reg.select("toy", "auto", {"x": x32}).name == "fast"
    # fp64 is not declared by 'fast': falls through to the reference
    assert reg.select("toy", "auto", {"x": x32.double()}).name == "reference"
    # the shape check of 'fast' rejects 3-D input
    assert reg.select("toy", "auto", {"x": torch.randn(2, 3, 4)}).name == "reference"


def test_forced_implementation_lists_reasons():
    reg = _toy_registry()
    with pytest.raises(ValueError, match=r"'fast' cannot run.*dtype float64 not supported.*2 dims"):
        reg.select("toy", "fast", {"x": torch.randn(2, 3, 4, dtype=torch.float64)})
    with pytest.raises(ValueError, match=r"device 'cpu' not supported \(supports cuda\)"):
        reg.select("toy", "gpu_only", {"x": torch.randn(2, 2)})
    with pytest.raises(ValueError, match="pkg is not installed"):
        reg.select("toy", "missing", {"x": torch.randn(2, 2)})


def test_auto_with_nothing_runnable_lists_every_reason():
    reg = Registry(entry_point_group=None)
    reg.register_operator(Operator("narrow"))
    reg.register_implementation(
        Implementation("narrow", "a", fn=lambda x: x, dtypes=(torch.float16,), priority={"cpu": 1})
    )
    with pytest.raises(ValueError, match=r"no narrow implementation.*a: dtype float32 not supported"):
        reg.select("narrow", "auto", {"x": torch.randn(2)})


def test_non_differentiable_implementation_refuses_grad_inputs():
    reg = Registry(entry_point_group=None)
    reg.register_operator(Operator("fwd"))
    reg.register_implementation(
        Implementation("fwd", "fwd_only", fn=lambda x: x, differentiable=False, priority={"cpu": 1})
    )
    x = torch.randn(2, requires_grad=True)
    with pytest.raises(ValueError, match="no backward"):
        reg.select("fwd", "fwd_only", {"x": x})
    with torch.no_grad():
        assert reg.select("fwd", "fwd_only", {"x": x}).name == "fwd_only"


def test_unknown_names_say_what_is_known():
    reg = _toy_registry()
    with pytest.raises(UnknownOperatorError, match=r"unknown operator 'nope'; known operators: toy"):
        reg.get("nope")
    with pytest.raises(UnknownImplementationError, match=r"unknown implementation 'nope'.*'reference'"):
        reg.select("toy", "nope", {"x": torch.randn(2)})
    # both KeyError and ValueError, so either idiom catches it
    assert issubclass(UnknownImplementationError, KeyError)
    assert issubclass(UnknownImplementationError, ValueError)


def test_builtins_cannot_be_replaced():
    reg = _toy_registry()
    with pytest.raises(ValueError, match="already registered"):
        reg.register_operator(Operator("toy"))
    with pytest.raises(ValueError, match="already registered"):
        reg.register_implementation(Implementation("toy", "reference", fn=lambda x: x))
    with pytest.raises(ValueError, match="reserved"):
        reg.register_implementation(Implementation("toy", "auto", fn=lambda x: x))
    with pytest.raises(UnknownOperatorError):
        reg.register_implementation(Implementation("absent", "x", fn=lambda x: x))


class _FakeEntryPoint:
    def __init__(self, name, register):
        self.name = name
        self._register = register
        self.loads = 0

    def load(self):
        self.loads += 1
        if isinstance(self._register, Exception):
            raise self._register
        return self._register


def _plugin_registry(monkeypatch, *eps):
    calls = []

    def fake_entry_points(group=None):
        calls.append(group)
        return list(eps)

    monkeypatch.setattr(importlib.metadata, "entry_points", fake_entry_points)
    reg = Registry()
    reg.register_operator(Operator("builtin_op"))
    reg.register_implementation(Implementation("builtin_op", "reference", fn=lambda x: x, priority={"cpu": 0}))
    return reg, calls


def test_good_plugin_adds_operator_and_implementation_lazily_once(monkeypatch):
    def register(reg):
        reg.register_operator(Operator("plugged", description="from a plugin"))
        reg.register_implementation(Implementation("plugged", "reference", fn=lambda x: 2 * x, priority={"cpu": 0}))
        reg.register_implementation(Implementation("builtin_op", "extra", fn=lambda x: x, priority={"cpu": 5}))

    ep = _FakeEntryPoint("goodplugin", register)
    reg, calls = _plugin_registry(monkeypatch, ep)
    assert calls == []  # lazy: nothing loaded at construction
    assert reg.list_operators() == ["builtin_op", "plugged"]
    assert reg.get("plugged").source == "plugin 'goodplugin'"
    assert reg.select("builtin_op", "auto", {"x": torch.randn(2)}).name == "extra"
    reg.list_operators()
    reg.get("plugged")
    assert calls == ["attnops.operators"] and ep.loads == 1  # once


@pytest.mark.parametrize(
    "broken",
    [ImportError("No module named 'plugin_dep'"), "register_raises", "replaces_builtin"],
)
def test_broken_plugin_is_reported_not_fatal(monkeypatch, broken):
    def register_raises(reg):
        reg.register_operator(Operator("half_done"))
        raise RuntimeError("boom during register")

    def replaces_builtin(reg):
        reg.register_implementation(Implementation("builtin_op", "reference", fn=lambda x: -x))

    register = {"register_raises": register_raises, "replaces_builtin": replaces_builtin}.get(broken, broken)
    reg, _ = _plugin_registry(monkeypatch, _FakeEntryPoint("badplugin", register))
    with pytest.warns(RuntimeWarning, match="plugin 'badplugin'.*skipped"):
        names = reg.list_operators()
    assert names == ["builtin_op"]  # a half-registered plugin is rolled back
    assert reg.plugin_errors and reg.plugin_errors[0][0] == "badplugin"
    impl = reg.select("builtin_op", "reference", {"x": torch.ones(1)})
    assert impl.fn(torch.ones(1)).item() == 1.0  # the built-in was not replaced


def test_cli_list_shows_every_family_and_plugin_failures(monkeypatch, capsys):
    from attnops.cli import format_listing

    reg, _ = _plugin_registry(monkeypatch, _FakeEntryPoint("badplugin", ImportError("gone")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        text = format_listing(reg)
    assert "builtin_op" in text and "runs here on cpu (auto priority 0)" in text
    assert "plugin 'badplugin' FAILED to load: ImportError: gone" in text


def test_attnops_list_command_on_this_machine():
    out = subprocess.run([sys.executable, "-m", "attnops", "list"], capture_output=True, text=True, check=True).stdout
    for family in BUILTIN_FAMILIES:
        assert f"\n{family}:" in out or out.startswith(f"{family}:"), out
    assert "reference" in out


def test_inputs_read_as_a_mapping_of_their_own_fields_per_class():
    # the field names are stored per class: two subclasses must not see each other's; a plain
    # dataclass subclass (no inputs_dataclass) reads its fields too
    import dataclasses

    from attnops.checks import Inputs, inputs_dataclass

    @inputs_dataclass
    class Two(Inputs):
        x: torch.Tensor
        y: int

    @dataclasses.dataclass(frozen=True)
    class Three(Inputs):
        a: torch.Tensor
        b: str
        c: float

    x = torch.randn(2)
    two, three = Two(x, 5), Three(x, "s", 1.5)
    for _ in range(2):  # the second round reads the cache
        assert two.keys() == ("x", "y") and three.keys() == ("a", "b", "c")
        assert list(two) == ["x", "y"] and len(three) == 3
        assert two.values()[0] is x and three.items() == (("a", x), ("b", "s"), ("c", 1.5))
        assert two["y"] == 5 and two.get("a", "none") == "none" and three.get("c") == 1.5
        assert "y" in two and "y" not in three
        with pytest.raises(KeyError):
            three["x"]
        assert (lambda **kw: kw)(**three) == {"a": x, "b": "s", "c": 1.5}
        assert three.kwargs() == {"a": x, "b": "s", "c": 1.5} and two.kwargs() == {"x": x, "y": 5}

    @dataclasses.dataclass(frozen=True)
    class TwoAndMore(Two):  # a plain dataclass below a decorated one: its own fields, not Two's
        z: float = 0.5

    assert TwoAndMore(x, 5).keys() == ("x", "y", "z") and TwoAndMore(x, 5).kwargs()["z"] == 0.5
    assert Two.FIELDS == ("x", "y")


@pytest.mark.parametrize("impl", [["torch"], {"impl": "torch"}])
def test_an_implementation_name_that_is_not_a_string_says_what_is_known(impl):
    # an unhashable name raised TypeError "unhashable type: 'list'" from the registry's dict (and,
    # for the deformable family, from its call cache's) instead of naming the known implementations
    with pytest.raises(UnknownImplementationError, match=r"unknown implementation .*known: 'auto'"):
        attnops.registry.implementation("global", impl)
    value = torch.randn(1, 4, 1, 2)
    with pytest.raises(UnknownImplementationError, match=r"unknown implementation .*known: 'auto'"):
        attnops.ms_deform_attn(
            value, [(2, 2)], None, torch.rand(1, 1, 1, 1, 1, 2), torch.rand(1, 1, 1, 1, 1), impl=impl
        )
    with pytest.raises(UnknownImplementationError, match=r"unknown implementation .*known: 'auto'"):
        attnops.MSDeformAttn(8, 1, 2, 1, impl=impl)
