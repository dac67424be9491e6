"""DistributedDataParallel training of the pose model on one host: scaling, loss curves, resume.

Each measurement is a real ``torchrun --standalone --nproc_per_node=N -m posehead train`` run
on the embedded synthetic benchmark (NCCL on GPUs, gloo on CPU), with NVLink multicast off::

    python -m benchmarks.ddp_scaling --gpus 1 --gpus 2 --gpus 8 --loss-check --kill-resume

* **scaling**: images/s for each process count at the same per-process batch, from the
  training log (``elapsed_s`` is synchronised over ranks and excludes evaluation), over the
  steps after ``--warmup-steps``; efficiency = images/s / (N x images/s of one process).
* **loss check** (``--loss-check``, needs 2 processes): 2 processes at batch b against 1
  process at batch 2b, same seed: the windowed mean losses should agree within the noise
  (the spread of the loss inside a window).
* **kill and resume** (``--kill-resume``): a run is SIGKILLed in one rank after its first
  epoch checkpoint, then ``--resume``d from ``last.pt``; it must continue from the
  checkpoint's step and finish the budget.

Prints a markdown table last and writes ``ddp_scaling.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time

import posehead

from .common import non_negative_int, positive_float, positive_int

# the repository root: the training runs start there, with it first on their PYTHONPATH, so
# they train this checkout's posehead
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MULTICAST_OFF = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


def train_command(nproc: int, out: str, args, batch: int, extra=()) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={nproc}",
        "-m",
        "posehead",
        "train",
        "--preset",
        args.preset,
        "--out",
        out,
        "--batch-size",
        str(batch),
        "--image-size",
        args.image_size,
        "--eval-images",
        str(args.eval_images),
        "--seed",
        "0",
        "--warmup-steps",
        "10",
        "--lr",
        "3e-4",
        "--quiet",
    ]
    if args.amp:
        cmd += ["--amp", args.amp]
    if args.device:
        cmd += ["--device", args.device]
    return cmd + list(extra)


def environment() -> dict:
    env = dict(os.environ, **MULTICAST_OFF)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def read_log(out: str) -> list[dict]:
    path = os.path.join(out, "train_log.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [r for r in (json.loads(line) for line in f if line.strip()) if "step" in r and "loss" in r]


def run(cmd, log_path: str, timeout: float) -> int:
    with open(log_path, "w") as log:
        print("$ " + " ".join(cmd), file=log, flush=True)
        return subprocess.run(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=environment(), timeout=timeout, cwd=ROOT
        ).returncode


def fresh_run_dir(args, name: str) -> str:
    """``args.out/name`` without the log and checkpoint of an earlier run (a fresh run, not a resume)."""
    out = os.path.join(args.out, name)
    os.makedirs(out, exist_ok=True)
    for leftover in ("train_log.jsonl", "last.pt"):
        if os.path.exists(os.path.join(out, leftover)):
            os.remove(os.path.join(out, leftover))
    return out


def backend_line(log_path: str) -> str | None:
    """The "distributed: <backend> backend, N process(es)" line rank 0 prints, if any."""
    try:
        with open(log_path) as f:
            return next((line.strip() for line in f if line.startswith("distributed: ")), None)
    except OSError:
        return None


def images_per_second(records: list[dict], batch: int, nproc: int, warmup_steps: int) -> float | None:
    rows = [r for r in records if r["step"] >= warmup_steps]
    if len(rows) < 2:
        return None
    first, last = rows[0], rows[-1]
    dt = last["elapsed_s"] - first["elapsed_s"]
    return (last["step"] - first["step"]) * batch * nproc / dt if dt > 0 else None


def scaling(args, results: dict) -> None:
    for n in args.gpus:
        out = fresh_run_dir(args, f"scale_{n}")
        t0 = time.time()
        log_path = os.path.join(args.out, f"scale_{n}.log")
        rc = run(
            train_command(n, out, args, args.per_gpu_batch, ["--max-steps", str(args.steps)]), log_path, args.timeout
        )
        ips = images_per_second(read_log(out), args.per_gpu_batch, n, args.warmup_steps)
        row = {
            "processes": n,
            "per_process_batch": args.per_gpu_batch,
            "steps": args.steps,
            "rc": rc,
            "images_per_s": ips,
            "wall_s": round(time.time() - t0, 1),
            "backend": backend_line(log_path),
        }
        results["scaling"].append(row)
        print(f"scaling: {row}", flush=True)
    base = next((r["images_per_s"] for r in results["scaling"] if r["processes"] == 1 and r["images_per_s"]), None)
    for r in results["scaling"]:
        r["efficiency"] = r["images_per_s"] / (r["processes"] * base) if base and r["images_per_s"] else None


def windowed(records: list[dict], window: int) -> list[tuple[int, float, float]]:
    """(last step, mean loss, std of loss) per window of consecutive logged steps."""
    out = []
    for i in range(0, len(records) - window + 1, window):
        chunk = [r["loss"] for r in records[i : i + window]]
        out.append((records[i + window - 1]["step"], statistics.fmean(chunk), statistics.pstdev(chunk)))
    return out


def loss_check(args, results: dict) -> None:
    curves = {}
    for n, batch in ((2, args.per_gpu_batch), (1, 2 * args.per_gpu_batch)):
        out = fresh_run_dir(args, f"loss_{n}x{batch}")
        rc = run(
            train_command(n, out, args, batch, ["--max-steps", str(args.steps)]),
            os.path.join(args.out, f"loss_{n}x{batch}.log"),
            args.timeout,
        )
        curves[f"{n}x{batch}"] = (rc, read_log(out))
    (rc_a, a), (rc_b, b) = curves.values()
    wa, wb = windowed(a, 3), windowed(b, 3)
    rows = []
    for (step, mean_a, sd_a), (_, mean_b, sd_b) in zip(wa, wb):
        noise = max(sd_a, sd_b, 1e-12)
        rows.append(
            {
                "step": step,
                "loss_2proc": mean_a,
                "loss_1proc_2x_batch": mean_b,
                "diff_over_noise": abs(mean_a - mean_b) / noise,
            }
        )
    agree = bool(rows) and all(r["diff_over_noise"] <= 3.0 for r in rows) and rc_a == rc_b == 0
    results["loss_check"] = {"rows": rows, "agree_within_3_noise": agree, "rc": [rc_a, rc_b]}
    print(f"loss check: {'agree' if agree else 'DIFFER'} ({len(rows)} windows)", flush=True)


def children(pid: int) -> list[int]:
    try:
        out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    except FileNotFoundError:
        return []
    return [int(p) for p in out.split()]


def kill_resume(args, results: dict) -> None:
    import torch

    n = max(args.gpus)
    out = fresh_run_dir(args, "kill_resume")
    ckpt = os.path.join(out, "last.pt")
    total = str(args.kill_steps)
    log_path = os.path.join(args.out, "kill_resume_first.log")
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            train_command(n, out, args, args.per_gpu_batch, ["--max-steps", total]),
            stdout=log,
            stderr=subprocess.STDOUT,
            env=environment(),
            cwd=ROOT,
        )
        killed, ckpt_step, deadline = None, None, time.time() + args.timeout
        while proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
            if killed is not None or not os.path.exists(ckpt):
                continue
            if ckpt_step is None:  # written atomically (os.replace): complete once it exists
                ckpt_step = torch.load(ckpt, map_location="cpu", weights_only=False)["step"]
            # kill once the log shows training past the first checkpoint (those steps are lost)
            if max((r["step"] for r in read_log(out)), default=0) > ckpt_step:
                workers = children(proc.pid)
                if workers:
                    killed = workers[-1]
                    os.kill(killed, signal.SIGKILL)  # one rank dies without saving
        try:
            rc_first = proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc_first = proc.wait()
    if not os.path.exists(ckpt):
        results["kill_resume"] = {"ok": False, "why": "no checkpoint before the kill", "rc_first": rc_first}
        return
    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    logged_before = max((r["step"] for r in read_log(out)), default=0)
    rc = run(
        train_command(n, out, args, args.per_gpu_batch, ["--max-steps", total, "--resume", ckpt]),
        os.path.join(args.out, "kill_resume_second.log"),
        args.timeout,
    )
    final = torch.load(ckpt, map_location="cpu", weights_only=False)
    res = {
        "processes": n,
        "killed_pid": killed,
        "rc_killed_run": rc_first,
        "checkpoint_step": saved["step"],
        "checkpoint_reason": saved.get("reason"),
        "last_logged_step_before_kill": logged_before,
        "rc_resumed": rc,
        "final_step": final["step"],
        "budget_steps": int(total),
    }
    res["ok"] = (
        bool(killed) and rc_first != 0 and rc == 0 and final["step"] == int(total) and saved["step"] < logged_before
    )
    results["kill_resume"] = res
    print(f"kill/resume: {res}", flush=True)


def table(results: dict) -> str:
    lines = [
        f"\nDDP on {results['device']} (torch {results['torch']}), preset {results['preset']}, "
        f"image {results['image_size']}, amp {results['amp']}",
        "",
        "| processes | batch/process | images/s | efficiency | rc | launch |",
        "|---:|---:|---:|---:|---:|---|",
    ]
    for r in results["scaling"]:
        ips = f"{r['images_per_s']:.1f}" if r["images_per_s"] else "-"
        eff = f"{r['efficiency']:.2f}" if r.get("efficiency") else "-"
        lines.append(
            f"| {r['processes']} | {r['per_process_batch']} | {ips} | {eff} | {r['rc']} | {r.get('backend') or '-'} |"
        )
    if "loss_check" in results:
        lc = results["loss_check"]
        worst = max((r["diff_over_noise"] for r in lc["rows"]), default=float("nan"))
        lines.append(
            f"\nloss 2 proc x b vs 1 proc x 2b: {'agree' if lc['agree_within_3_noise'] else 'DIFFER'}, "
            f"worst |diff| / noise {worst:.2f} over {len(lc['rows'])} windows"
        )
    if "kill_resume" in results:
        lines.append(f"\nkill one rank + --resume: {results['kill_resume']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--gpus", type=positive_int, action="append", help="process counts to measure (repeatable; default 1)"
    )
    p.add_argument("--preset", default="model_b", choices=posehead.list_presets())
    p.add_argument("--per-gpu-batch", type=positive_int, default=16)
    p.add_argument("--steps", type=positive_int, default=120)
    p.add_argument("--warmup-steps", type=non_negative_int, default=20)
    p.add_argument("--image-size", default="240x320")
    p.add_argument("--eval-images", type=positive_int, default=8)
    p.add_argument("--amp", default="bf16", choices=["auto", "bf16", "fp16", "off"])
    p.add_argument("--device", default=None, help="passed to posehead train (default: auto)")
    p.add_argument("--loss-check", action="store_true")
    p.add_argument("--kill-resume", action="store_true")
    p.add_argument("--kill-steps", type=positive_int, default=100, help="step budget of the kill/resume run")
    p.add_argument("--timeout", type=positive_float, default=600)
    p.add_argument("--out", default="runs/ddp")
    args = p.parse_args(argv)
    args.gpus = sorted(set(args.gpus or [1]))
    os.makedirs(args.out, exist_ok=True)

    import torch

    dev = torch.cuda.get_device_name() if torch.cuda.is_available() else "CPU (gloo)"
    results = {
        "device": dev,
        "gpus_visible": torch.cuda.device_count(),
        "torch": torch.__version__,
        "preset": args.preset,
        "image_size": args.image_size,
        "amp": args.amp,
        "scaling": [],
    }
    scaling(args, results)
    if args.loss_check:
        if max(args.gpus) >= 2:
            loss_check(args, results)
        else:
            print("loss check skipped: needs 2 processes", flush=True)
    if args.kill_resume:
        kill_resume(args, results)
    with open(os.path.join(args.out, "ddp_scaling.json"), "w") as f:
        json.dump(results, f, indent=1)
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
