"""The GPU benchmark tool, smoke-tested on a CPU (``BENCH_DRY_RUN=1``: Triton interpreter,
tiny shapes): every code path they take on the GPU runs, and their own checks pass."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def dry_run(module: str) -> str:
    """stdout of ``python -m module`` run from the repository root as a dry run."""
    env = dict(os.environ, BENCH_DRY_RUN="1", TRITON_INTERPRET="1", OUT="")
    proc = subprocess.run(
        [sys.executable, "-m", module], env=env, cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.slow
def test_gpu_deformable_dry_run_checks_every_variant():
    out = dry_run("benchmarks.gpu_deformable")
    found = re.search(r"correctness: (\d+)/(\d+) variants ok", out)
    assert found, out[-2000:]
    assert found.group(1) == found.group(2) and int(found.group(2)) >= 20
    assert "FAILED" not in out


def test_gpu_models_dry_run_measures_every_preset():
    out = dry_run("benchmarks.gpu_models")
    rows = re.findall(r"^\| tiny \| (\w+) \| eager \| ([\d.]+) \| ([\d.]+) \|$", out, re.M)
    assert sorted(r[0] for r in rows) == ["baseline", "model_a", "model_b", "model_c"], out[-2000:]
    assert all(float(r[1]) > 0 and float(r[2]) > 0 for r in rows)


def test_gpu_deformable_host_dry_run_times_every_variant():
    out = dry_run("benchmarks.gpu_deformable_host")
    rows = re.findall(r"^\| (ycbv-\w+ b8 \w+) \| ([\w ]+) \| [\d.]+ \| [\d.]+ \| [\d.]+ \| [\d.]+ \|$", out, re.M)
    assert len(rows) == 8, out[-2000:]
    assert "FAILED" not in out and "attnops::ms_deform_attn_backward" in out
