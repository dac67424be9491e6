"""One process or several through torchrun: process group, device, time agreed by all ranks.

``torchrun --nproc-per-node N -m posehead train ...`` runs NCCL on GPUs, gloo on CPU. Rank 0
alone logs, evaluates and writes checkpoints.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import sys
import time

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "init_distributed", "resolve_device", "synced_seconds"]


@dataclasses.dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialised_here: bool = False
    #: launched by torchrun (a process group exists, DDP wraps the model), even with one process
    distributed: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_arg: str) -> tuple[DistInfo, torch.device]:
    """This process's place in the run and its device; joins the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    info = DistInfo()
    use_cuda = torch.cuda.is_available() and device_arg in ("auto", "cuda") or device_arg.startswith("cuda")
    # torchrun sets RANK and MASTER_ADDR: use a process group and DDP even for one process
    # (``--nproc_per_node=1`` then runs the same NCCL/gloo code path as N processes)
    if world > 1 or ("RANK" in os.environ and "MASTER_ADDR" in os.environ):
        info = DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")), distributed=True)
        if not dist.is_initialized():
            backend = "nccl" if use_cuda else "gloo"
            if use_cuda:
                torch.cuda.set_device(info.local_rank)
            # A finite collective timeout turns a desynchronised rank into an error, not a hang.
            timeout = float(os.environ.get("POSEHEAD_DIST_TIMEOUT_S", "1800"))
            dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout))
            info.initialised_here = True
            if info.main:
                print(f"distributed: {dist.get_backend()} backend, {world} process(es)", file=sys.stderr, flush=True)
        device = torch.device("cuda", info.local_rank) if use_cuda else torch.device("cpu")
    else:
        device = resolve_device(device_arg)
    return info, device


def resolve_device(setting: str) -> torch.device:
    """The device of a ``--device`` setting for one process: ``auto`` is CUDA where there is one,
    else the CPU. ``ValueError`` for a CUDA device on a machine without CUDA."""
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(setting)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {setting}: CUDA is not available here (torch {torch.__version__})")
    return device


def synced_seconds(t0: float, device: torch.device, dinfo: DistInfo) -> float:
    """Wall seconds since ``t0``, identical on every rank (so time budgets stop all ranks together)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    dt = time.perf_counter() - t0
    if dinfo.distributed:
        t = torch.tensor([dt], dtype=torch.float64, device=device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        dt = float(t.item())
    return dt
