"""Shared test settings: hypothesis profiles, a fixed thread count, and the one ``gpu`` skip.

Cases generated from the registry (every implementation, plugins included) are built by
:mod:`registry_cases`.
"""

import os

import pytest
import torch
from hypothesis import HealthCheck, settings

# CI and developers get the same, reproducible examples; `HYPOTHESIS_PROFILE=dev` explores more.
settings.register_profile(
    "ci",
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    print_blob=True,
)
settings.register_profile("dev", max_examples=200, deadline=None)
# the child pytests that rerun registry-generated cases under the (slow) Triton interpreter
settings.register_profile("interpreter", settings.get_profile("ci"), max_examples=10)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

torch.set_num_threads(min(2, torch.get_num_threads()))


def pytest_collection_modifyitems(config, items):
    """``@pytest.mark.gpu`` tests are skipped, here and only here, without a CUDA device."""
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if item.get_closest_marker("gpu") is not None:
            item.add_marker(skip)
