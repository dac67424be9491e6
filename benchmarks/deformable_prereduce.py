"""What a pre-reduction of the deformable backward's grad_value updates would cost.

The backward makes one D-wide atomic row update per sample corner, and at encoder-like
sampling locations only 38% of a chunk's updates go to distinct rows
(``benchmarks/deformable_limits.py``). A pre-reduction would sum the duplicates before the
atomics. This file holds the straightforward Triton version of that step for one chunk of
``N`` corner updates: sort the row keys (with their positions), gather the D-wide
contributions into sorted order, segmented-scan them, and issue one atomic per distinct row.

``python benchmarks/deformable_prereduce.py`` checks the kernel against ``index_add_`` and
prints its size compiled for sm_90 (``benchmarks/deformable_sass.py``'s counter), to compare
with the whole backward's loop body for the same chunk. ``BENCH_DRY_RUN=1`` runs the check
under the Triton interpreter. It is a measurement, not a code path of the operator.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

DRY_RUN = os.environ.get("BENCH_DRY_RUN") == "1"
SASS_ONLY = sys.argv[1:] == ["--sass-json"]  # internal: the compile runs without the interpreter
if DRY_RUN and not SASS_ONLY:
    os.environ["TRITON_INTERPRET"] = "1"

import torch  # noqa: E402
import triton  # noqa: E402
import triton.language as tl  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


@triton.jit
def _same_row_sum(k1, v1, k2, v2):
    # keys are sorted, so equal neighbours are one run: sum within it
    return k2, v2 + tl.where(k1 == k2, v1, 0.0)


@triton.jit
def _prereduced_scatter_kernel(keys_ptr, vals_ptr, out_ptr, N: tl.constexpr, D: tl.constexpr, LOG_N: tl.constexpr):
    """out[keys[i]] += vals[i] for N updates (key -1: none), one atomic per distinct key."""
    i = tl.arange(0, N)
    d = tl.arange(0, D)
    key = tl.load(keys_ptr + i)
    val = tl.load(vals_ptr + i[:, None] * D + d[None, :])
    packed = tl.sort((key.to(tl.int64) << LOG_N) | i.to(tl.int64))  # by key, then position
    order = (packed & (N - 1)).to(tl.int32)
    sorted_key = (packed >> LOG_N).to(tl.int32)
    sorted_val = tl.gather(val, tl.broadcast_to(order[:, None], [N, D]), axis=0)
    _, run_sum = tl.associative_scan((tl.broadcast_to(sorted_key[:, None], [N, D]), sorted_val), 0, _same_row_sum)
    next_key = tl.gather(sorted_key, tl.minimum(i + 1, N - 1), axis=0)
    last = ((sorted_key != next_key) | (i == N - 1)) & (sorted_key >= 0)
    tl.atomic_add(out_ptr + sorted_key[:, None] * D + d[None, :], run_sum, mask=last[:, None], sem="relaxed")


def check(N: int, D: int, device: str) -> float:
    """Max |error| against index_add_ on random keys with duplicates and skipped (-1) ones."""
    gen = torch.Generator().manual_seed(N)
    keys = torch.randint(-1, max(2, N // 3), (N,), generator=gen, dtype=torch.int32)
    vals = torch.randn(N, D, generator=gen)
    rows = int(keys.max()) + 1
    want = torch.zeros(rows, D).index_add_(0, keys[keys >= 0].long(), vals[keys >= 0])
    got = torch.zeros(rows, D, device=device)
    _prereduced_scatter_kernel[(1,)](keys.to(device), vals.to(device), got, N=N, D=D, LOG_N=N.bit_length() - 1)
    return (got.cpu() - want).abs().max().item()


def sass_size(N: int, D: int) -> dict:
    from deformable_sass import analyse, compile_sm90

    signature = {"keys_ptr": "*i32", "vals_ptr": "*fp32", "out_ptr": "*fp32", "N": "constexpr", "D": "constexpr",
                 "LOG_N": "constexpr"}
    constants = {"N": N, "D": D, "LOG_N": N.bit_length() - 1}
    return analyse(compile_sm90(_prereduced_scatter_kernel, signature, constants, num_warps=4))


SIZES = (128, 512)


def sass_sizes(D: int) -> dict:
    """{N: analyse(...)} for every chunk size, compiled in a child process when this one
    interprets Triton (an interpreted kernel can't be compiled)."""
    if not DRY_RUN:
        return {N: sass_size(N, D) for N in SIZES}
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--sass-json"], env=env,
                          capture_output=True, text=True, check=True)
    return {int(n): info for n, info in json.loads(proc.stdout.splitlines()[-1]).items()}


def main() -> int:
    D = 32
    if SASS_ONLY:
        print(json.dumps({N: {k: v for k, v in sass_size(N, D).items() if k != "loops"} for N in SIZES}))
        return 0
    device = "cuda" if torch.cuda.is_available() and not DRY_RUN else "cpu"
    if device == "cpu" and not DRY_RUN:
        print("no CUDA device: set BENCH_DRY_RUN=1 to check the kernel under the interpreter")
        return 1
    sizes = sass_sizes(D)
    print(f"triton {triton.__version__}; one chunk of N corner updates, D={D}, 4 warps")
    print("| N (chunk) | max abs error vs index_add_ | sm_90 regs | sm_90 instructions (straight line) |")
    print("|---:|---:|---:|---:|")
    for N in SIZES:
        err = check(N, D, device)
        info = sizes[N]
        print(f"| {N} | {err:.1e} | {info['regs']} | {info['total']} |", flush=True)
    print("compare: the whole backward loop body for one 8x4 chunk (128 corner updates) is about 410 "
          "instructions a thread (python benchmarks/deformable_sass.py --block bwd:fp32:8x4:4)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
