"""pytest-benchmark settings shared by every benchmark file: what the numbers depend on.

``pytest_benchmark_update_machine_info`` adds the torch version, its thread counts, the CPU
model and load, and the CUDA device (when present) to the ``machine_info`` block that
pytest-benchmark stores with every saved run (``--benchmark-save``, ``--benchmark-json``), so
two runs can only be compared knowing what ran them. The thread count is torch's as the
session starts; set it with ``OMP_NUM_THREADS`` or ``torch.set_num_threads`` before.

Smoke run (every benchmark once, no timing): ``python -m pytest benchmarks --benchmark-disable -q``.
"""

from __future__ import annotations

import torch

from attnops.timing import environment


def pytest_benchmark_update_machine_info(config, machine_info):
    env = environment("cuda" if torch.cuda.is_available() else "cpu")
    machine_info["torch"] = {
        "version": env["torch"],
        "threads": env["threads"],
        "interop_threads": env["interop_threads"],
        "cpu_count": env["cpu_count"],
        "cpu": environment("cpu")["device_name"],
        "load_average_1min": env.get("load_average_1min"),
        "cuda": env.get("cuda"),
        "cuda_device": env["device_name"] if env["device"] == "cuda" else None,
    }
