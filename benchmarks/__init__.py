"""The benchmarks: pytest-benchmark suites (``test_bench_*.py``) and the tools a user runs from
the repository root as modules:

* ``python -m benchmarks.deformable_cpu``: the deformable CPU paths, ``torch`` against the reference;
* ``python -m benchmarks.gpu_deformable``: every deformable variant on one GPU, checked, then timed;
* ``python -m benchmarks.ddp_scaling``: DDP training of the pose model on one host.

Shared helpers are in :mod:`benchmarks.common`; the current figures in ``RESULTS.md``.
"""
