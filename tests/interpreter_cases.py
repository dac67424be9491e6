"""Running the Triton kernels' tests on CPU tensors, under the interpreter.

``@triton.jit`` chooses compiled or interpreted when a module is *imported*, so
``TRITON_INTERPRET=1`` must be set before ``triton.language`` and a family's kernel modules are
first imported. A Triton test file therefore calls :func:`use_interpreter_if_possible` before
its other imports:

* run on its own, the variable is set and every test runs in-process;
* collected after something imported triton (``import attnops`` does, through
  ``torch.compiler``), the environment is left alone, the interpreter tests skip, and the file's
  ``test_interpreter_tests_in_a_fresh_process`` runs them in one child pytest
  (:func:`run_in_fresh_process`) that sets the variable first;
* with a GPU present the variable is never set (tests/gpu needs compiled kernels in the same
  session); the fresh-process test still covers the interpreter.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Sequence

import pytest

#: This process is the child pytest of :func:`run_in_fresh_process`.
CHILD = os.environ.get("_ATTNOPS_INTERPRETER_CHILD") == "1"

#: The skip reason of tests that need the interpreter where this process can't have it.
NOT_USABLE = (
    "the Triton interpreter is not usable in this process (triton was imported before "
    "TRITON_INTERPRET=1, or a GPU is present): test_interpreter_tests_in_a_fresh_process runs these"
)


def use_interpreter_if_possible() -> None:
    """Set ``TRITON_INTERPRET=1`` unless triton is imported already or a GPU is present."""
    if "triton" in sys.modules or "triton.language" in sys.modules:
        return
    import torch

    if not torch.cuda.is_available():
        os.environ.setdefault("TRITON_INTERPRET", "1")


def interpreter_marks(interpreted: bool) -> tuple[Callable, pytest.MarkDecorator]:
    """``(needs_interpreter, not_in_child)`` for a file whose kernels run interpreted here or not:
    a decorator for tests that run the kernels under the interpreter (slow; skipped where this
    process can't have it), and a mark that skips a test in the child (the parent ran it)."""
    usable = pytest.mark.skipif(not interpreted, reason=NOT_USABLE)

    def needs_interpreter(test):
        return pytest.mark.slow(usable(test))

    return needs_interpreter, pytest.mark.skipif(CHILD, reason="ran in the parent process")


def skip_cpu_kernel_not_run_here(cpu_kernel: str, interpreted: bool) -> None:
    """Skip a test of an op's ``cpu_kernel`` that this process does not run: ``"triton"`` without
    the interpreter, ``"torch"`` in the child (the parent ran it)."""
    if cpu_kernel == "triton" and not interpreted:
        pytest.skip(NOT_USABLE)
    if cpu_kernel == "torch" and CHILD:
        pytest.skip("ran in the parent process")


def run_in_fresh_process(files: Sequence[str], args: Sequence[str] = (), env: dict | None = None) -> None:
    """Run pytest on ``files`` (with ``args``) in a child that sets ``TRITON_INTERPRET=1`` first;
    fail unless it passes with every interpreter test run (none skipped as :data:`NOT_USABLE`)."""
    child_env = dict(os.environ, TRITON_INTERPRET="1", _ATTNOPS_INTERPRETER_CHILD="1", **(env or {}))
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", *args, *files]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(cmd, env=child_env, capture_output=True, text=True, timeout=900, cwd=root)
    tail = (proc.stdout + proc.stderr)[-6000:]
    assert proc.returncode == 0, f"child pytest failed (rc {proc.returncode}):\n{tail}"
    summary = proc.stdout.strip().splitlines()[-1]
    assert " passed" in summary and "failed" not in summary, tail
    assert "interpreter is not usable" not in proc.stdout and "device 'cpu' not supported" not in proc.stdout, tail


def count_applies(monkeypatch: pytest.MonkeyPatch, function: type) -> list[int]:
    """Record each ``function.apply`` call (an ``autograd.Function``: a family's eager route) in
    the returned list, still running it."""
    calls: list[int] = []
    real_apply = function.apply
    monkeypatch.setattr(function, "apply", lambda *a: calls.append(1) or real_apply(*a))
    return calls
