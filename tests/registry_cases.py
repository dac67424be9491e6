"""Test cases generated from the registry: every registered implementation of a family
(plugins included) is tested by the same suite, with its own declared tolerances, and
skipped with its own ``not_supported_reasons`` where it cannot run the inputs."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pytest
import torch

import attnops


def implementations(family: str, *, exclude: tuple[str, ...] = ()) -> list[Any]:
    """One ``pytest.param`` per implementation of ``family``, id'd by its name."""
    return [pytest.param(name, id=name) for name in attnops.list_implementations(family) if name not in exclude]


def optimised(family: str) -> list[Any]:
    """Every implementation but the reference (the ground truth it is compared with)."""
    return implementations(family, exclude=("reference",))


def require(family: str, impl: str, inputs: Mapping[str, Any]) -> None:
    """Skip unless ``impl`` can run ``inputs``, giving the implementation's own reasons."""
    reasons = attnops.registry.implementation(family, impl).not_supported_reasons(inputs)
    if reasons:
        pytest.skip(f"{family}:{impl} cannot run these inputs: {'; '.join(reasons)}")


def tolerance(family: str, impl: str, dtype: torch.dtype) -> dict[str, float]:
    """``assert_close`` keywords from the implementation's declared tolerances."""
    atol, rtol = attnops.registry.implementation(family, impl).tolerances[dtype]
    return {"atol": atol, "rtol": rtol}
