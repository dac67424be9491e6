"""Instruction counts of the Triton deformable kernels for an H100, without a GPU.

``python benchmarks/deformable_sass.py [--block fwd:fp32:32x4:4 ...]`` compiles the forward
and backward kernels for sm_90 with Triton's bundled ``ptxas``, disassembles them with its
``nvdisasm`` and prints, per blocking, the registers per thread and the size and opcode mix
of each loop body (one loop iteration = one chunk of ``BLOCK_Q x BLOCK_P`` samples), and
what that costs per sample in warp instructions (body x warps / samples per chunk). The
kernels are issue-bound on an H100 (Nsight Compute, benchmarks/RESULTS.md), so the loop body
predicts their speed before a GPU is at hand. Counts come from this machine's Triton, which
may differ from the GPU machine's.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile

os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")  # Triton's default, said out loud

import triton  # noqa: E402
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.compiler import ASTSource  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from attnops.deformable import triton as kernels  # noqa: E402

TOOLS = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin")
_SIZES = {name: "i32" for name in kernels._SIZES}  # the kernels' unspecialised size arguments
_POINTER_TYPES = {"fp32": "*fp32", "bf16": "*bf16", "fp16": "*fp16"}


def compile_kernel(kind: str, dtype: str, block_q: int, block_p: int, num_warps: int, D: int = 32):
    ptr = _POINTER_TYPES[dtype]
    if kind == "fwd":
        fn = kernels._ms_deform_attn_fwd_kernel
        pointers = {"value_ptr": ptr, "shapes_ptr": "*i64", "loc_ptr": ptr, "attn_ptr": ptr, "out_ptr": ptr}
        flags = {}
    else:
        fn = kernels._ms_deform_attn_bwd_kernel
        pointers = {"value_ptr": ptr, "shapes_ptr": "*i64", "loc_ptr": ptr, "attn_ptr": ptr, "grad_out_ptr": ptr,
                    "grad_value_ptr": "*fp32", "grad_loc_ptr": ptr, "grad_attn_ptr": ptr, "scale_ptr": "*fp32"}
        flags = {"FIXED_POINT": False}
    constants = dict(D=D, BLOCK_Q=block_q, BLOCK_P=block_p, BLOCK_D=triton.next_power_of_2(D), USE_INT64=False,
                     IS_F64=False, **flags)
    signature = {**pointers, **_SIZES, **{name: "constexpr" for name in constants}}
    return compile_sm90(fn, signature, constants, num_warps, aligned=len(pointers))


def compile_sm90(fn, signature: dict, constants: dict, num_warps: int, aligned: int = 0):
    """``fn`` compiled for an H100 (sm_90) on this machine; the first ``aligned`` arguments
    are marked 16-byte aligned, as a launcher's tensors are (Triton specialises on it)."""
    attrs = {(i,): [["tt.divisibility", 16]] for i in range(aligned)}
    src = ASTSource(fn, signature, constants, attrs=attrs)
    return triton.compile(src, target=GPUTarget("cuda", 90, 32), options={"num_warps": num_warps})


def _tool(name: str, *args: str) -> str:
    return subprocess.run([os.path.join(TOOLS, name), *args], capture_output=True, text=True, check=True).stdout


def _opcode(line: str) -> str | None:
    found = re.search(r"\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_]*)", line)
    return found.group(1) if found else None


def analyse(compiled) -> dict:
    """Registers per thread and, for each backward branch (a loop), its body's opcodes."""
    with tempfile.NamedTemporaryFile(suffix=".cubin", delete=False) as f:
        f.write(compiled.asm["cubin"])
        path = f.name
    try:
        sass = _tool("nvdisasm", "-c", path).splitlines()
        usage = _tool("cuobjdump", "-res-usage", path)
    finally:
        os.unlink(path)
    labels = {m.group(1): i for i, line in enumerate(sass) if (m := re.match(r"^\s*(\.L_x_\d+):", line))}
    loops = []
    for i, line in enumerate(sass):
        target = re.search(r"BRA `?\((\.L_x_\d+)\)", line)
        if target and labels.get(target.group(1), i) < i:
            ops = collections.Counter(op for op in map(_opcode, sass[labels[target.group(1)]:i + 1]) if op)
            loops.append(ops)
    regs = re.search(r"REG:(\d+)", usage)
    return {"regs": int(regs.group(1)) if regs else None, "loops": loops,
            "total": sum(1 for line in sass if _opcode(line))}


# the launchers' default blockings at D=32, P=4 (forward_config / backward_config), and the
# 4096-element forward tile they replaced
DEFAULT_BLOCKS = ["fwd:fp32:16x2:4", "fwd:bf16:32x1:4", "fwd:fp32:32x4:4", "bwd:fp32:8x4:4", "bwd:bf16:8x4:4"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--block", action="append", metavar="KIND:DTYPE:QxP:WARPS",
                        help=f"kernel and blocking to compile (repeatable; default {' '.join(DEFAULT_BLOCKS)})")
    args = parser.parse_args(argv)
    print(f"triton {triton.__version__}, target sm_90; loop body = SASS instructions of one chunk of "
          f"BLOCK_Q x BLOCK_P samples, per thread")
    print("| kernel | dtype | blocking | warps | regs | loop body | warp instr / sample | top opcodes |")
    print("|---|---|---|---:|---:|---:|---:|---|")
    for spec in args.block or DEFAULT_BLOCKS:
        try:
            kind, dtype, blocks, warps = spec.split(":")
            block_q, block_p = (int(x) for x in blocks.split("x"))
            if kind not in ("fwd", "bwd"):
                raise ValueError(f"KIND is fwd or bwd, not {kind!r}")
            if dtype not in _POINTER_TYPES:
                raise ValueError(f"DTYPE is one of {', '.join(_POINTER_TYPES)}, not {dtype!r}")
            kernels.KernelConfig(block_q, block_p, int(warps))  # powers of two, as the kernels need
        except ValueError as e:
            parser.error(f"--block expects KIND:DTYPE:QxP:WARPS like fwd:fp32:32x4:4, got {spec!r} ({e})")
        info = analyse(compile_kernel(kind, dtype, block_q, block_p, int(warps)))
        body = max(info["loops"], key=lambda ops: sum(ops.values()), default=collections.Counter())
        top = ", ".join(f"{op} {n}" for op, n in body.most_common(8))
        per_sample = sum(body.values()) * int(warps) / (block_q * block_p)  # each warp runs the body once
        print(f"| {kind} | {dtype} | {block_q}x{block_p} | {warps} | {info['regs']} | {sum(body.values())} | "
              f"{per_sample:.1f} | {top} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
