"""A test plugin: one more implementation of the built-in ``deformable`` family.

Found through its installed metadata (``attnops_test_plugin-0.1.dist-info/entry_points.txt``,
group ``attnops.operators``) when ``tests/plugin_pkg`` is on ``sys.path``; nothing is
pip-installed. It computes the reference in float64 and declares a higher CPU priority
than every built-in, so ``impl="auto"`` must choose it once plugins are loaded.
"""

from __future__ import annotations

import torch

NAME = "test_plugin"
CALLS = []  # one entry per call: the tests check that it really ran


def register(registry) -> None:
    from attnops.deformable.reference import ms_deform_attn_reference
    from attnops.registry import implementation

    @implementation(
        "deformable",
        NAME,
        priority={"cpu": 1000},
        description="test plugin: the reference computed in float64",
        registry=registry,
    )
    def ms_deform_attn_test_plugin(value, spatial_shapes, level_start_index, sampling_locations, attention_weights):
        CALLS.append(tuple(value.shape))
        wide = [t.to(torch.float64) for t in (value, sampling_locations, attention_weights)]
        out = ms_deform_attn_reference(wide[0], spatial_shapes, level_start_index, wide[1], wide[2])
        return out.to(value.dtype)
