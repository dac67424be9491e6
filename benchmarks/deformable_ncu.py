"""One launch of each Triton deformable kernel, for Nsight Compute to profile.

Run on the GPU machine under ``ncu`` (what limits the kernels: DRAM vs L1/L2 bytes,
occupancy, stalls)::

    ncu --kernel-name regex:_ms_deform_attn --section SpeedOfLight \\
        --section MemoryWorkloadAnalysis --section Occupancy --section LaunchStats \\
        python benchmarks/deformable_ncu.py

Shape: ``ycbv-enc`` batch 8, 4 points, encoder-like sampling locations (the inputs of
``benchmarks/gpu_deformable.py``), forward then deterministic and float-atomic backward, in
bf16 and fp32. Without ncu it just runs them once and prints the DRAM byte floor of each
forward (every input read once, the output written once).
"""

from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from attnops.deformable import triton as kernels  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gpu_deformable import SHAPES, input_bytes, make_inputs  # noqa: E402


def main() -> int:
    if not torch.cuda.is_available():
        print("no CUDA device")
        return 1
    shape = os.environ.get("NCU_SHAPE", "ycbv-enc b8 P4")
    levels, B, Q, M, D, P, kind = SHAPES[shape]
    shapes_t = torch.tensor(levels, device="cuda")
    for dtype in (torch.bfloat16, torch.float32):
        value, loc, attn = make_inputs(levels, B, Q, M, D, P, kind, dtype)
        grad_out = torch.randn(B, loc.shape[1], M * D, device="cuda").to(dtype)
        kernels.ms_deform_attn_forward_triton(value, shapes_t, loc, attn)
        for det in (True, False):
            kernels.ms_deform_attn_backward_triton(grad_out, value, shapes_t, loc, attn, deterministic=det)
        torch.cuda.synchronize()
        print(f"{shape} {dtype}: forward DRAM floor {input_bytes(value, loc, attn) / 1e6:.1f} MB; "
              f"forward config {kernels.forward_config(loc.shape[1], P, D, dtype)}, "
              f"backward config {kernels.backward_config(loc.shape[1], P, D)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
