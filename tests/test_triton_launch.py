"""attnops.triton_launch.CachedKernel: the first launch of a signature goes through the JIT,
later ones through the compiled kernel's runner with the constexprs in argument order, and any
change Triton specialises on (dtype, alignment, an int's value, a constexpr) misses the cache.

A stand-in kernel records what would have been launched: the real path runs only on a GPU
(tests/gpu), and under the interpreter every launch is a plain one (tested there too)."""

from __future__ import annotations

import pytest
import torch

from attnops.triton_launch import CachedKernel, cached_launches


class _Compiled:
    def __init__(self, log):
        self.log = log

    def __getitem__(self, grid):
        return lambda *args: self.log.append(("runner", grid, args))


class _Kernel:
    arg_names = ["x", "y", "n", "BLOCK", "FLAG"]

    def __init__(self, returns_compiled=True):
        self.log: list = []
        self.returns_compiled = returns_compiled

    def __getitem__(self, grid):
        def run(*args, **meta):
            self.log.append(("jit", grid, args, meta))
            return _Compiled(self.log) if self.returns_compiled else None

        return run


@pytest.fixture(autouse=True)
def _one_cuda_device(monkeypatch):
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)


def test_second_launch_of_a_signature_uses_the_runner_with_constexprs_in_order():
    k = _Kernel()
    launch = CachedKernel(k)
    x, y = torch.randn(64), torch.randn(64)
    launch[(4,)](x, y, 64, FLAG=True, BLOCK=16, num_warps=4)
    launch[(5,)](x, y, 64, FLAG=True, BLOCK=16, num_warps=4)
    assert [e[0] for e in k.log] == ["jit", "runner"]
    _, grid, args = k.log[1]
    assert grid == (5, 1, 1)
    assert args[:3] == (x, y, 64) and args[3:] == (16, True)  # BLOCK, FLAG: the kernel's order, not the call's


@pytest.mark.parametrize(
    "change",
    ["dtype", "misaligned", "int value", "constexpr", "launch option"],
)
def test_what_triton_specialises_on_misses_the_cache(change):
    k = _Kernel()
    launch = CachedKernel(k)
    buf = torch.randn(80)
    x, y, n, meta = buf[:64], torch.randn(64), 64, dict(BLOCK=16, FLAG=False, num_warps=4)
    launch[(1,)](x, y, n, **meta)
    if change == "dtype":
        x = x.double()
    elif change == "misaligned":
        x = buf[1:65]  # 4 bytes past a 16-byte boundary
    elif change == "int value":
        n = 63
    elif change == "constexpr":
        meta["BLOCK"] = 32
    else:
        meta["num_warps"] = 8
    launch[(1,)](x, y, n, **meta)
    assert [e[0] for e in k.log] == ["jit", "jit"]
    launch[(1,)](x, y, n, **meta)
    assert [e[0] for e in k.log] == ["jit", "jit", "runner"]


def test_new_data_of_the_same_signature_is_launched_with_the_new_pointers():
    k = _Kernel()
    launch = CachedKernel(k)
    a, b = torch.randn(64), torch.randn(64)
    launch[(1,)](a, a, 64, BLOCK=16, FLAG=False)
    launch[(1,)](b, a, 64, BLOCK=16, FLAG=False)
    assert k.log[1][0] == "runner" and k.log[1][2][0] is b


def test_a_kernel_without_a_runner_falls_back_to_plain_launches():
    k = _Kernel(returns_compiled=False)
    launch = CachedKernel(k)
    x = torch.randn(64)
    for _ in range(3):
        launch[(1,)](x, x, 64, BLOCK=16, FLAG=False)
    assert [e[0] for e in k.log] == ["jit"] * 3


def test_a_constexpr_left_to_its_default_falls_back_to_plain_launches():
    k = _Kernel()
    launch = CachedKernel(k)
    x = torch.randn(64)
    for _ in range(3):
        launch[(1,)](x, x, 64, BLOCK=16)  # FLAG not given: its default is the JIT's business
    assert [e[0] for e in k.log] == ["jit"] * 3


def test_interpreted_kernels_always_launch_plainly():
    class InterpretedFunction(_Kernel):
        pass

    k = InterpretedFunction()
    launch = CachedKernel(k)
    x = torch.randn(64)
    for _ in range(2):
        launch[(1,)](x, x, 64, BLOCK=16, FLAG=False)
    assert [e[0] for e in k.log] == ["jit", "jit"]


def test_cached_launches_false_launches_plainly_and_restores_on_exit():
    k = _Kernel()
    launch = CachedKernel(k)
    x = torch.randn(64)
    launch[(1,)](x, x, 64, BLOCK=16, FLAG=False)
    with cached_launches(False):
        launch[(1,)](x, x, 64, BLOCK=16, FLAG=False)
    launch[(1,)](x, x, 64, BLOCK=16, FLAG=False)
    assert [e[0] for e in k.log] == ["jit", "jit", "runner"]
