"""An output folder holds one run: the commands refuse a folder holding an earlier one unless
told to continue it (``--resume``) or replace it (``--overwrite``), and a resumed training log
holds only what the checkpoint it continues from has seen.

``train`` writes ``last.pt``, ``config.json`` and ``train_log.jsonl``; ``evaluate`` writes
``predictions.csv``, ``metrics.json`` and ``table.md``; ``report`` writes ``report.json`` (and
``report.md``, plots and ``checkpoints/``).
"""

from __future__ import annotations

import json
import os

from .checkpoint import CheckpointError, atomic_write, load_checkpoint

__all__ = [
    "EVALUATION_FILES",
    "REPORT_FILES",
    "TRAIN_FILES",
    "FolderInUseError",
    "refuse_earlier_run",
    "start_run_folder",
]

TRAIN_FILES = ("last.pt", "config.json", "train_log.jsonl")
EVALUATION_FILES = ("predictions.csv", "metrics.json", "table.md")
REPORT_FILES = ("report.json",)


class FolderInUseError(ValueError):
    """An output folder that holds an earlier run; the message says what is there and the ways out."""


def refuse_earlier_run(out: str, command: str, *, resume: bool, overwrite: bool) -> None:
    """Raise :class:`FolderInUseError` when ``out`` holds files of an earlier ``command`` run
    ("train", "evaluate" or "report") and neither ``resume`` nor ``overwrite`` is set; also when
    both are (they exclude each other)."""
    if resume and overwrite:
        raise FolderInUseError("--resume and --overwrite exclude each other: continue the run, or replace it")
    if resume or overwrite:
        return
    files = {"train": TRAIN_FILES, "evaluate": EVALUATION_FILES, "report": REPORT_FILES}[command]
    found = [n for n in files if os.path.exists(os.path.join(out, n))]
    if not found:
        return
    what = ", ".join(found)
    if command == "train":
        ckpt = os.path.join(out, "last.pt")
        if "last.pt" in found:
            what = what.replace("last.pt", f"last.pt ({_checkpoint_position(ckpt)})")
        ways = f"continue that run with --resume {ckpt}, or start a new one there with --overwrite (replacing them)"
    elif command == "evaluate":
        ways = "replace them with --overwrite"
    else:
        ways = "continue that report with --resume (same settings), or start it again with --overwrite"
    raise FolderInUseError(
        f"--out {out} already holds an earlier posehead {command} run ({what}): {ways}; or choose another --out"
    )


def _checkpoint_position(path: str) -> str:
    try:
        ckpt = load_checkpoint(path)
    except CheckpointError:
        return "not a readable checkpoint"
    return f"step {ckpt['step']}, epoch {ckpt['epoch']}, reason {ckpt.get('reason', '?')!r}"


def start_run_folder(out: str, resumed_step: int | None) -> None:
    """Make ``out``'s ``last.pt`` and ``train_log.jsonl`` agree with where training starts.

    A fresh run (``resumed_step`` None) removes both: it replaces the run that was there. A run
    resumed from a checkpoint at ``resumed_step`` keeps the log's records up to and including
    that step and drops later ones: a run killed after its last checkpoint logged them, and the
    resumed run logs those steps again. The log is rewritten atomically, so a kill here loses
    nothing."""
    path = os.path.join(out, "train_log.jsonl")
    if resumed_step is None:
        for name in ("last.pt", "train_log.jsonl"):
            if os.path.exists(os.path.join(out, name)):
                os.remove(os.path.join(out, name))
        return
    if not os.path.exists(path):
        return
    with open(path, "rb") as f:
        lines = f.read().splitlines(keepends=True)
    keep = []
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:  # a line cut short by the kill
            continue
        if not isinstance(record, dict):
            continue
        step = record.get("step", (record.get("eval") or {}).get("step"))
        if step is None or step <= resumed_step:
            keep.append(line if line.endswith(b"\n") else line + b"\n")
    if keep != lines:
        atomic_write(path, lambda f: f.writelines(keep))
