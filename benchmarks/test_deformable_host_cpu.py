"""``python -m benchmarks.deformable_host_cpu`` as a smoke test: it runs (in its own process,
since it replaces the Triton launchers with stubs), times every row and writes them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_host_time_tool_times_every_step_and_writes_json(tmp_path):
    out = tmp_path / "host.json"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.deformable_host_cpu", "--calls", "3", "--rounds", "1", "--json", str(out)],
        env=dict(os.environ, TRITON_INTERPRET="1"),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = json.loads(out.read_text())["us_per_call"]
    assert len(rows) == 12 and all(us > 0 for us in rows.values()), rows
    for name in rows:
        assert f"| {name} |" in proc.stdout
    # the call validated every time includes its validation and selection: it can't cost less
    # than either (a remembered call skips both: attnops.deformable.call_cache)
    validated = rows["the same, validated every call (call_cache(False))"]
    assert validated > rows["validate (MSDeformInputs.validate)"]
    assert validated > rows["select (registry, impl='triton')"]
    assert rows["public ms_deform_attn, forward under no_grad"] > 0


def test_host_time_tool_rejects_a_json_path_in_a_missing_folder(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.deformable_host_cpu", "--json", str(tmp_path / "no" / "x.json")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "does not exist" in proc.stderr
