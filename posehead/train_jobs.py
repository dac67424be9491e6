"""Train several models at once, each as its own ``posehead train`` process.

Small models leave most of a GPU (or a second CPU core) idle; ``posehead report --train-jobs N``
trains N of them side by side on one device, each in its own process (its own data loader,
checkpoints and log), and evaluates them one after another once all have finished, so no
measurement overlaps with training. Each job's output goes to ``OUT/train.out``; a job that
fails is reported with the end of that file.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import IO

from .recipe import TrainConfig

__all__ = ["TrainJob", "run_train_jobs", "train_command"]


@dataclass(frozen=True)
class TrainJob:
    """One model to train: ``posehead train`` run with ``config``; ``resume`` continues
    ``config.out/last.pt``, ``overwrite`` replaces a run in ``config.out`` (``posehead train``
    refuses a folder holding one otherwise)."""

    key: str
    config: TrainConfig
    resume: bool = False
    overwrite: bool = False


#: ``TrainConfig`` field → its ``posehead train`` flag, for the fields a job passes on.
_FLAGS = {
    "data": "--data", "preset": "--preset", "out": "--out", "train_split": "--train-split",
    "test_split": "--test-split", "minutes": "--minutes", "max_steps": "--max-steps", "batch_size": "--batch-size",
    "lr": "--lr", "warmup_steps": "--warmup-steps", "compile": "--compile", "device": "--device", "seed": "--seed", "workers": "--workers",
    "init_weights": "--init-weights",
}  # fmt: skip


def train_command(job: TrainJob) -> list[str]:
    """The ``python -m posehead train`` command line that trains ``job.config``."""
    c = job.config
    cmd = [sys.executable, "-m", "posehead", "train"]
    for field, flag in _FLAGS.items():
        value = getattr(c, field)
        if value is not None:
            cmd += [flag, str(value)]
    if c.image_size:
        cmd += ["--image-size", f"{c.image_size[0]}x{c.image_size[1]}"]
    for key, value in c.model_overrides.items():
        cmd += ["--set", f"{key}={json.dumps(value)}"]
    for key, value in c.loss_weights.items():
        cmd += ["--loss-weight", f"{key}={json.dumps(value)}"]
    for key, value in c.matcher_costs.items():
        cmd += ["--matcher-cost", f"{key}={json.dumps(value)}"]
    if c.cache_images:
        cmd += ["--cache-images"]
    if not c.progress:
        cmd += ["--quiet"]
    if job.resume:
        cmd += ["--resume", os.path.join(c.out, "last.pt")]
    elif job.overwrite:
        cmd += ["--overwrite"]
    return cmd


def run_train_jobs(
    jobs: Sequence[TrainJob], parallel: int, threads: int | None = None, progress: bool = True
) -> dict[str, str | None]:
    """Run ``jobs``, at most ``parallel`` at a time; returns key → error text (None = finished).

    ``threads`` sets each process's ``OMP_NUM_THREADS``. On KeyboardInterrupt every running job
    gets SIGINT (each saves its checkpoint, so ``--resume`` continues it) before re-raising."""
    if parallel < 1:
        raise ValueError(f"parallel must be >= 1, got {parallel}")
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    env["PYTHONPATH"] = os.pathsep.join(  # the children import this checkout's posehead
        p for p in (os.path.dirname(os.path.dirname(os.path.abspath(__file__))), env.get("PYTHONPATH")) if p
    )
    pending = list(jobs)
    running: dict[str, tuple[TrainJob, subprocess.Popen[bytes], IO[str], float]] = {}
    results: dict[str, str | None] = {}
    try:
        while pending or running:
            while pending and len(running) < parallel:
                job = pending.pop(0)
                os.makedirs(job.config.out, exist_ok=True)
                log: IO[str] = open(os.path.join(job.config.out, "train.out"), "w")
                running[job.key] = (
                    job,
                    subprocess.Popen(train_command(job), stdout=log, stderr=subprocess.STDOUT, env=env),
                    log,
                    time.perf_counter(),
                )
                if progress:
                    print(
                        f"  training {job.key} (job {len(results) + len(running)}/{len(jobs)}, log {log.name})",
                        flush=True,
                    )
            for key, (job, proc, log, t0) in list(running.items()):
                if proc.poll() is None:
                    continue
                log.close()
                del running[key]
                results[key] = None if proc.returncode == 0 else _failure(job, proc.returncode)
                if progress:
                    state = "done" if results[key] is None else f"FAILED ({results[key]})"
                    print(f"  {key}: {state} after {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
            time.sleep(0.5)
    except KeyboardInterrupt:
        for _, proc, _, _ in running.values():
            proc.send_signal(2)  # SIGINT: the step in flight finishes, then the checkpoint is written
        for _, proc, log, _ in running.values():
            proc.wait()
            log.close()
        raise
    return results


def _failure(job: TrainJob, code: int) -> str:
    try:
        with open(os.path.join(job.config.out, "train.out")) as f:
            tail = [line.strip() for line in f.read().splitlines() if line.strip()][-3:]
    except OSError:
        tail = []
    return f"posehead train exited with code {code}: " + " / ".join(tail)
