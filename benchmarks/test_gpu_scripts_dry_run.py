"""The GPU benchmark scripts, smoke-tested on a CPU (``BENCH_DRY_RUN=1``: Triton interpreter,
tiny shapes): every code path they take on the GPU runs, and their own checks pass."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def dry_run(script: str) -> str:
    env = dict(os.environ, BENCH_DRY_RUN="1", TRITON_INTERPRET="1", OUT="")
    proc = subprocess.run([sys.executable, str(HERE / script)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc.stdout


def table_rows(out: str, *prefixes: str) -> list[list[str]]:
    """The cells of the markdown table rows of ``out`` that start with one of ``prefixes``."""
    return [[c.strip() for c in line.strip("|").split("|")] for line in out.splitlines() if line.startswith(prefixes)]


@pytest.mark.slow
def test_gpu_deformable_dry_run_checks_every_variant():
    out = dry_run("gpu_deformable.py")
    found = re.search(r"correctness: (\d+)/(\d+) variants ok", out)
    assert found, out[-2000:]
    assert found.group(1) == found.group(2) and int(found.group(2)) >= 20
    assert "FAILED" not in out


@pytest.mark.slow
def test_deformable_limits_probes_do_the_production_work():
    out = dry_run("deformable_limits.py")
    backward_rows, forward_rows = table_rows(out, "| ycbv", "| coco"), table_rows(out, "| forward")
    assert len(backward_rows) == 3 and len(forward_rows) == 3, out
    for cells in backward_rows + forward_rows:
        # the scatter-only probe's grad_value is the kernel's; the gather probes read their tables' rows
        assert float(cells[-1]) < 1e-6, cells
        assert 0 < float(cells[-2].rstrip("%")) <= 100, cells


@pytest.mark.slow
def test_deformable_sass_counts_a_loop_body():
    proc = subprocess.run(
        [sys.executable, str(HERE / "deformable_sass.py"), "--block", "bwd:fp32:8x4:4"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = table_rows(proc.stdout, "| bwd")
    assert len(rows) == 1, proc.stdout
    cells = rows[0]
    regs, body, per_sample = int(cells[4]), int(cells[5]), float(cells[6])
    assert 0 < regs <= 255 and body > 50 and per_sample == pytest.approx(body * 4 / 32, abs=0.05)


@pytest.mark.parametrize("block, reason", [("fwd:fp32:32", "expected 4"), ("fwd:fp64:16x2:4", "not 'fp64'"),
                                           ("fwd:fp32:12x2:4", "power of two, got 12")])
def test_deformable_sass_rejects_a_bad_block(block, reason):
    proc = subprocess.run([sys.executable, str(HERE / "deformable_sass.py"), "--block", block],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2 and "expects KIND:DTYPE:QxP:WARPS" in proc.stderr and reason in proc.stderr


@pytest.mark.slow
def test_deformable_prereduce_kernel_sums_like_index_add():
    out = dry_run("deformable_prereduce.py")
    rows = table_rows(out, "| 128 ", "| 512 ")
    assert len(rows) == 2, out
    for cells in rows:
        assert float(cells[1]) < 1e-5, cells  # equals index_add_
        assert int(cells[3]) > 100, cells  # a real compiled kernel


@pytest.mark.slow
def test_deformable_host_times_every_step():
    out = dry_run("deformable_host.py")
    rows = {cells[0]: float(cells[1]) for cells in table_rows(out, "| ") if cells[0] not in ("step", "---")}
    assert set(rows) == {"validate", "select", "launch forward", "launch backward", "op forward", "op backward",
                         "public forward", "public forward+backward"}, out
    assert all(t > 0 for t in rows.values()), rows
    assert "attnops::ms_deform_attn" in out  # the profiler table saw the op


@pytest.mark.slow
def test_deformable_scratch_forward_matches_the_production_forward():
    out = dry_run("deformable_scratch.py")
    found = re.search(r"worst relative error ([0-9.e+-]+)", out)
    assert found and float(found.group(1)) < 1e-6, out
