"""Plugins in a fresh interpreter: ``impl="auto"``, a named implementation and ``attnops list``
must agree on a plugin's implementation of a built-in family, whatever is called first.

The plugin (:mod:`plugin_pkg.attnops_test_plugin`) is "installed" by putting
``tests/plugin_pkg`` (its package and its ``.dist-info`` metadata) on ``PYTHONPATH`` of a
child interpreter: the entry point is then found exactly as for a pip-installed package.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

PLUGIN_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "plugin_pkg")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_fresh(code: str) -> subprocess.CompletedProcess:
    """``python -c code`` in a fresh interpreter with the test plugin installed."""
    path = os.pathsep.join([PLUGIN_PATH, ROOT, os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path)
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True, timeout=300
    )


INPUTS = """
    import torch, attnops
    value = torch.randn(1, 12, 2, 4)
    locations, weights = torch.rand(1, 3, 2, 1, 2, 2), torch.rand(1, 3, 2, 1, 2)
    args = (value, [(3, 4)], None, locations, weights)
"""


@pytest.mark.parametrize(
    "first",
    [
        pytest.param("out = attnops.ms_deform_attn(*args)", id="auto-first"),
        pytest.param("out = attnops.ms_deform_attn(*args, impl='test_plugin')", id="named-first"),
        pytest.param("chosen = attnops.select('deformable', 'auto', {'value': value}).name", id="select-first"),
    ],
)
def test_plugin_implementation_of_a_builtin_family_is_used_in_a_fresh_process(first):
    proc = run_fresh(
        INPUTS
        + f"""
    {first}
    import attnops_test_plugin as plugin
    assert attnops.select("deformable", "auto", {{"value": value}}).name == "test_plugin"
    calls = len(plugin.CALLS)
    auto = attnops.ms_deform_attn(*args)
    named = attnops.ms_deform_attn(*args, impl="test_plugin")
    assert len(plugin.CALLS) == calls + 2, plugin.CALLS
    torch.testing.assert_close(auto, attnops.ms_deform_attn(*args, impl="reference"))
    torch.testing.assert_close(named, auto)
    print("OK")
    """
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("OK"), proc.stdout + proc.stderr


def test_attnops_list_shows_the_plugin_in_a_fresh_process():
    path = os.pathsep.join([PLUGIN_PATH, ROOT, os.environ.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-m", "attnops", "list"],
        env=dict(os.environ, PYTHONPATH=path),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    line = next(line for line in proc.stdout.splitlines() if line.strip().startswith("test_plugin"))
    assert "runs here on cpu (auto priority 1000)" in line
