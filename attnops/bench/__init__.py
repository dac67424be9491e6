"""``attnops bench``: every operator family × implementation × dtype on one device, at named
shapes, side by side with the reference.

For each row: FLOPs of one call, median time (warm-up, then the median of many synchronised
runs: :mod:`attnops.timing`), achieved GFLOP/s, speed-up over the ``reference``
implementation measured in the same process, peak memory, and the largest absolute
difference from the reference's output (a guard: a fast wrong kernel shows up here).
Combinations an implementation does not support are listed with its own reasons
(``Implementation.not_supported_reasons``), not silently dropped.

**FLOPs** are ``2 × multiply-adds`` of the matrix products, as ``torch.utils.flop_counter``
counts them (softmax, masking, normalisation and elementwise work are not counted):

* dense families (global, shifted window, early fusion): counted by ``FlopCounterMode`` over
  the call itself (:func:`count_flops`). PyTorch has no FLOP formula for the CPU flash
  kernel of ``scaled_dot_product_attention`` (it counts 0); :func:`count_flops` adds the
  standard SDPA formula for it, so the CPU and CUDA counts agree.
* deformable: the op-level formula of :mod:`attnops.flops` (the same for every
  implementation). On the CPU ``FlopCounterMode`` counts the same (the ``torch.library`` op's
  registered formula; the reference's ``grid_sample``, whose formula :mod:`attnops.flops`
  registers, and its weighted sum as a matrix product); an implementation it cannot see (the
  ``"torch"`` one on CUDA) counts 0 there. That count is kept in ``--json`` output.

Named shapes (:data:`SHAPES`) follow the paper's YCB-V setting (640×480 images, d_model 256 =
8 heads × 32): ``small`` (every family, seconds on a laptop), ``ycbv`` (every family) and, for
deformable, ``ycbv-enc`` (= ``ycbv``), ``coco-enc`` and ``dec``. The batch depends on the
device (a CPU runs one image, a GPU a batch), and is printed with every row.

    attnops bench --shape small
    attnops bench --shape ycbv --device cuda --dtype bfloat16 --dtype float32 --backward
    attnops bench --shape ycbv-enc --family deformable --threads 8 --json out.json
"""

from __future__ import annotations

from .cases import Case, make_case
from .cli import add_arguments, main
from .flop_count import count_flops, deformable_flops, flop_counter
from .run import BenchRow, run_bench
from .shapes import SHAPES, YCBV_LEVELS, ShapeSpec, describe_shapes, shape_names
from .table import format_table

__all__ = [
    "SHAPES",
    "YCBV_LEVELS",
    "BenchRow",
    "Case",
    "ShapeSpec",
    "add_arguments",
    "count_flops",
    "deformable_flops",
    "describe_shapes",
    "flop_counter",
    "format_table",
    "main",
    "make_case",
    "run_bench",
    "shape_names",
]
