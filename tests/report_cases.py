"""Arguments shared by the tests that run ``posehead report`` end to end: a tiny model and the
settings that make one report take seconds (fps over 0.05 s, one thread, no plugins)."""

from __future__ import annotations

import json

# model overrides on top of a preset (or of the benchmark configuration)
TINY_MODEL = {
    "d_model": 32,
    "n_heads": 2,
    "ffn_dim": 32,
    "encoder_layers": 1,
    "decoder_layers": 1,
    "num_objects": 4,
    "stem_channels": 8,
}

FAST_REPORT = [
    "--batch-size",
    "2",
    "--fps-batch",
    "2",
    "--fps-seconds",
    "0.05",
    "--threads",
    "1",
    "--quiet",
    "--no-plugins",
]


def set_args(overrides: dict) -> list[str]:
    """``{"d_model": 32}`` -> ``["--set", "d_model=32"]`` (values as JSON, as ``--set`` reads them)."""
    return [a for k, v in overrides.items() for a in ("--set", f"{k}={json.dumps(v)}")]
