"""The GPU benchmark tools, smoke-tested on a CPU (``BENCH_DRY_RUN=1`` or ``--dry-run``: Triton
interpreter, tiny shapes): every code path they take on the GPU runs, and their own checks pass."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import gpu_models

ROOT = Path(__file__).resolve().parent.parent


def dry_run(module: str, *args: str) -> str:
    """stdout of ``python -m module *args`` run from the repository root as a dry run."""
    env = dict(os.environ, BENCH_DRY_RUN="1", TRITON_INTERPRET="1", OUT="")
    proc = subprocess.run(
        [sys.executable, "-m", module, *args], env=env, cwd=ROOT, capture_output=True, text=True, timeout=600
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
    rows = re.findall(r"^\| (ycbv-\w+ b8 \w+) \| ([\w ,]+)( \| [\d.]+){5} \|$", out, re.M)
    assert len(rows) == 8, out[-2000:]  # every variant at the decoder shape, two at the encoder's
    assert {r[1] for r in rows} >= {"attnops list shapes, validated every call", "reference"}
    assert "FAILED" not in out and "profile, self CPU us per forward+backward call" in out
    chained = re.findall(r"^\| (attnops list shapes|x \* 2) \| (on|off)( \| -?[\d.]+){4} \|$", out, re.M)
    assert len(chained) == 4, out[-2000:]  # both ops, device threads on and off


@pytest.mark.slow
def test_gpu_shifted_window_dry_run_checks_times_and_writes_json(tmp_path):
    path = tmp_path / "swin.json"
    out = dry_run("benchmarks.gpu_shifted_window", "--dry-run", "--json", str(path))
    found = re.search(r"correctness: (\d+)/(\d+) variants ok", out)
    assert found, out[-2000:]
    assert found.group(1) == found.group(2) and int(found.group(2)) >= 8
    assert "FAILED" not in out and "bitwise reproducible (3 runs): True" in out
    results = json.loads(path.read_text())
    assert not results["errors"]
    # every timed shape x implementation, the sweep and both model runs, and the table last
    assert {(r["shape"], r["impl"]) for r in results["timings"]} >= {
        (shape, impl)
        for shape in ("swin-t stage1 (dry)", "model_a s0 (dry)")
        for impl in ("sdpa", "triton", "triton-plain", "reference")
    }
    # sdpa and triton also without autograd's device threads (the graph rows need CUDA)
    assert {r["impl"] for r in results["timings"] if r.get("fwd_bwd_threads_off_ms", 0) > 0} == {"sdpa", "triton"}
    assert "| f+b threads off ms |" in out
    assert results["sweep"] and [r["impl"] for r in results["model_fps"]] == ["sdpa", "triton", "triton-plain"]
    assert results["model_logits_rel_diff"] < 1e-5
    host = results["host_breakdown"]
    for threads in (True, False):  # the launch rows timed inside a backward, on each thread
        inside = [v for k, v in host.items() if k.endswith(f"inside a backward, device threads {threads}")]
        assert len(inside) >= 5 and all(v > 0 for v in inside)
    assert out.rstrip().splitlines()[-1].startswith("total ")


def test_gpu_shifted_window_launches_each_kernel_once_for_ncu():
    out = dry_run("benchmarks.gpu_shifted_window", "--dry-run", "--parts", "once")
    assert "FAILED" not in out and "forward and backward kernels launched" in out, out[-2000:]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--presets", "model_x"], "--presets: expected names of"),
        (["--configs", "papr"], "--configs: expected names of"),
        (["--modes", "fast"], "--modes: expected eager and/or graphs"),
    ],
)
def test_gpu_models_rejects_unknown_names(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        gpu_models.main(["--dry-run", *argv])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
