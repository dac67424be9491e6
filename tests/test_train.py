"""Training: loss goes down, exact resume after SIGTERM/SIGINT, 2-process gloo DDP, CLI."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys

import pytest
import torch
import torch.multiprocessing as mp
from train_cases import TINY_MODEL, tiny_config, tiny_dataset, train_args

from posehead.checkpoint import CheckpointError, load_checkpoint, load_initial_weights
from posehead.cli.train import add_arguments, config_from_args
from posehead.data import SynthConfig, generate_dataset
from posehead.engine import train
from posehead.recipe import EpochSampler, TrainConfig, learning_rate_factor
from posehead.train_jobs import TrainJob, train_command


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> str:
    return tiny_dataset(tmp_path_factory.mktemp("train"))


def _config(data, out, **kw) -> TrainConfig:
    return tiny_config(data, out, TINY_MODEL, **kw)


def _assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs"


# ----------------------------------------------------------------------------- pieces


def test_learning_rate_warms_up_then_decays_to_the_floor():
    f = [learning_rate_factor(s, s / 100, warmup_steps=10, min_lr_ratio=0.01) for s in range(101)]
    assert f[0] == pytest.approx(0.1 * (0.01 + 0.99 * 0.5 * (1 + 1)))  # first warm-up step
    assert all(a < b for a, b in zip(f[:9], f[1:10]))  # rising during warm-up
    assert all(a >= b for a, b in zip(f[10:], f[11:]))  # then monotone cosine decay
    assert f[-1] == pytest.approx(0.01)


def test_epoch_sampler_splits_ranks_and_restarts_mid_epoch():
    full = list(EpochSampler(10, seed=3).__iter__())
    assert sorted(full) == list(range(10))
    s = EpochSampler(10, seed=3)
    s.set_epoch(0, start=4)
    assert list(s) == full[4:] and len(s) == 6
    s.set_epoch(1)
    assert list(s) != full  # a new order each epoch
    ranks = [list(EpochSampler(10, 3, r, seed=3)) for r in range(3)]
    assert all(len(r) == 4 for r in ranks)  # padded to 12
    assert set(sum(ranks, [])) == set(range(10))


def test_config_needs_a_budget_and_sane_values(tmp_path):
    with pytest.raises(ValueError, match="budget"):
        TrainConfig(out=str(tmp_path))
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(out=str(tmp_path), epochs=1, batch_size=0)
    with pytest.raises(ValueError, match="amp"):
        TrainConfig(out=str(tmp_path), epochs=1, amp="int8")


def test_batch_larger_than_the_split_is_a_clear_error(data, tmp_path):
    with pytest.raises(ValueError, match="fewer than batch size 16"):
        train(_config(data, tmp_path, batch_size=16, max_steps=1))


def test_non_checkpoint_files_are_rejected_by_name(tmp_path):
    (tmp_path / "x.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"x\.pt: cannot load"):
        load_checkpoint(tmp_path / "x.pt")
    torch.save({"model": {}}, tmp_path / "y.pt")
    with pytest.raises(CheckpointError, match=r"y\.pt: not a posehead checkpoint"):
        load_checkpoint(tmp_path / "y.pt")
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(tmp_path / "z.pt")


# ----------------------------------------------------------------------------- training


def test_loss_decreases_when_overfitting_two_images(tmp_path):
    cfg = SynthConfig(train_images=2, test_images=1, size=(48, 64), seed=11, objects_per_image=(2, 3))
    root = generate_dataset(tmp_path / "two", cfg, workers=1, progress=False)
    losses = []
    result = train(
        _config(
            root,
            tmp_path / "run",
            max_steps=60,
            lr=2e-3,
            warmup_steps=5,
            model_overrides={**TINY_MODEL, "dropout": 0.0},
        ),
        on_step=lambda step, values: losses.append(values["loss"]),
    )
    assert result.step == 60 and not result.interrupted
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.6 * first, f"loss went from {first:.3f} to {last:.3f}"
    log = [json.loads(line) for line in open(tmp_path / "run" / "train_log.jsonl")]
    assert [r["step"] for r in log if "step" in r and "loss" in r] == list(range(1, 61))
    assert any("eval" in r for r in log)  # evaluated at the end


def test_compile_runs_the_training_forward_compiled_and_matches_eager(data, tmp_path, monkeypatch):
    """--compile wraps the training forward in torch.compile with the mode asked for; the run's
    losses equal the eager run's (aot_eager stands in for Inductor, which needs a C++ toolchain and
    minutes on a CPU), and the checkpoint holds the module's own parameter names."""
    real_compile, modes = torch.compile, []

    def compile_aot_eager(model, mode=None, **kw):
        modes.append(mode)
        return real_compile(model, backend="aot_eager")

    runs = {}
    for name in ("off", "reduce-overhead"):
        losses: list[float] = []
        monkeypatch.setattr(torch, "compile", compile_aot_eager)
        train(
            _config(data, tmp_path / name, max_steps=3, compile=name, model_overrides={**TINY_MODEL, "dropout": 0.0}),
            on_step=lambda step, values, losses=losses: losses.append(values["loss"]),
        )
        runs[name] = losses
    assert modes == ["reduce-overhead"]
    assert runs["reduce-overhead"] == pytest.approx(runs["off"], rel=1e-4)
    saved = load_checkpoint(str(tmp_path / "reduce-overhead" / "last.pt"))["model"]
    assert not any(k.startswith("_orig_mod") for k in saved)
    with pytest.raises(ValueError, match="compile must be one of off, default, reduce-overhead, max-autotune"):
        _config(data, tmp_path / "x", max_steps=1, compile="fast")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_resume_after_a_signal_continues_exactly(data, tmp_path, sig):
    """Stopped by a real signal at step 5 (mid-epoch 1), then resumed: bit-identical to one run."""
    whole = train(_config(data, tmp_path / "whole", epochs=3))
    assert whole.step == 12

    def send_at_5(step, values):
        if step == 5:
            os.kill(os.getpid(), sig)

    part = train(_config(data, tmp_path / "part", epochs=3), on_step=send_at_5)
    assert part.interrupted and part.step == 5
    ckpt = load_checkpoint(tmp_path / "part" / "last.pt")  # weights_only=True inside
    assert (ckpt["reason"], ckpt["step"], ckpt["epoch"], ckpt["step_in_epoch"]) == ("interrupted", 5, 1, 1)
    rest = train(_config(data, tmp_path / "part", epochs=3), resume=tmp_path / "part" / "last.pt")
    assert rest.step == 12 and not rest.interrupted
    _assert_same_state(whole.model.state_dict(), rest.model.state_dict())
    a = load_checkpoint(tmp_path / "whole" / "last.pt")["optimizer"]["state"]
    b = load_checkpoint(tmp_path / "part" / "last.pt")["optimizer"]["state"]
    for k in a:
        _assert_same_state(a[k], b[k])
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored


def test_checkpoint_records_the_model_code_and_loading_warns_when_it_changed(data, tmp_path):
    from posehead.checkpoint import build_model_from_checkpoint, model_code_fingerprint

    result = train(_config(data, tmp_path, max_steps=1))
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["model_code"] == model_code_fingerprint(result.model)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = build_model_from_checkpoint(ckpt)  # same code: silent
    _assert_same_state(model.state_dict(), result.model.state_dict())
    ckpt["model_code"] = "0" * 16
    with pytest.warns(UserWarning, match="model code changed"):
        build_model_from_checkpoint(ckpt)


# ----------------------------------------------------------------------------- DDP


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        POSEHEAD_DIST_TIMEOUT_S="300",
    )  # a deadlock fails, never hangs
    torch.set_num_threads(1)
    result = train(_config(data, out, max_steps=4, device="cpu"))
    torch.save({"state": result.model.state_dict(), "step": result.step}, os.path.join(out, f"rank{rank}.pt"))


def test_two_process_gloo_ddp_keeps_ranks_identical(data, tmp_path):
    out = str(tmp_path / "ddp")
    os.makedirs(out)
    mp.spawn(_ddp_worker, args=(2, _free_port(), data, out), nprocs=2, join=True)
    r0, r1 = (torch.load(os.path.join(out, f"rank{r}.pt"), weights_only=True) for r in range(2))
    assert r0["step"] == r1["step"] == 4
    _assert_same_state(r0["state"], r1["state"])
    ckpt = load_checkpoint(os.path.join(out, "last.pt"))
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2  # every rank's RNG, for exact resume
    _assert_same_state(ckpt["model"], r0["state"])
    import posehead

    torch.manual_seed(0)
    init = posehead.build_model("baseline", num_classes=8, **TINY_MODEL).state_dict()
    assert any(not torch.equal(init[k], r0["state"][k]) for k in init)  # it did train
    steps = [json.loads(line)["step"] for line in open(os.path.join(out, "train_log.jsonl")) if '"loss"' in line]
    assert steps == [1, 2, 3, 4]  # rank 0 alone logs


def test_one_process_under_torchrun_uses_the_process_group(data, tmp_path):
    """torchrun --nproc_per_node=1 runs the N-process path (process group, DDP, collectives)."""
    out = tmp_path / "one"
    env = dict(
        os.environ,
        RANK="0",
        LOCAL_RANK="0",
        WORLD_SIZE="1",
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(_free_port()),
        PYTHONPATH=os.getcwd(),
    )
    cmd = [sys.executable, "-m", "posehead", *train_args(data, out, TINY_MODEL, "--max-steps", "2", "--device", "cpu")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "distributed: gloo backend, 1 process(es)" in proc.stderr
    ckpt = load_checkpoint(os.path.join(out, "last.pt"))
    assert ckpt["step"] == 2 and ckpt["world_size"] == 1
    # DDP's wrapper never leaks into the checkpoint: keys are the plain model's
    assert not any(k.startswith("module.") for k in ckpt["model"])


# ----------------------------------------------------------------------------- CLI


def test_cli_train_then_resume_with_a_longer_budget(data, tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "posehead", *train_args(data, out, TINY_MODEL, "--max-steps", "2")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 2 and ckpt["model_config"]["overrides"]["d_model"] == 32
    more = subprocess.run(
        [
            sys.executable,
            "-m",
            "posehead",
            "train",
            "--resume",
            str(out / "last.pt"),
            "--out",
            str(out),
            "--max-steps",
            "3",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert more.returncode == 0, more.stderr
    assert load_checkpoint(out / "last.pt")["step"] == 3
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "posehead",
            "train",
            "--data",
            data,
            "--out",
            str(out / "x"),
            "--preset",
            "nope",
            "--max-steps",
            "1",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert bad.returncode == 2 and "unknown preset 'nope'" in bad.stderr
    helptext = subprocess.run(
        [sys.executable, "-m", "posehead", "train", "--help"], capture_output=True, text=True, timeout=60
    ).stdout
    for option in (
        "--data",
        "--preset",
        "--out",
        "--epochs",
        "--minutes",
        "--resume",
        "--batch-size",
        "--lr",
        "--device",
        "--workers",
    ):
        assert option in helptext


@pytest.mark.gpu
@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_cuda_training_with_autocast_and_resume(data, tmp_path, amp):
    whole = train(_config(data, tmp_path / "whole", max_steps=6, device="cuda", amp=amp))
    assert whole.step == 6 and next(whole.model.parameters()).is_cuda
    log = [json.loads(line) for line in open(tmp_path / "whole" / "train_log.jsonl") if '"loss"' in line]
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in log)
    part = train(_config(data, tmp_path / "part", max_steps=6, device="cuda", amp=amp), on_step=lambda s, v: s == 3)
    assert part.interrupted and part.step == 3
    ckpt = load_checkpoint(tmp_path / "part" / "last.pt")
    assert "cuda" in ckpt["rng"][0] and (amp != "fp16" or "scaler" in ckpt)
    rest = train(
        _config(data, tmp_path / "part", max_steps=6, device="cuda", amp=amp), resume=tmp_path / "part" / "last.pt"
    )
    assert rest.step == 6
    # CUDA kernels are not all deterministic: close, not bitwise
    for (k, a), b in zip(whole.model.state_dict().items(), rest.model.state_dict().values()):
        torch.testing.assert_close(a, b, atol=5e-3, rtol=5e-2, msg=k)


def test_side_by_side_jobs_pass_every_setting_on(tmp_path):
    """A report's side-by-side job trains with the same settings as an in-process run: the
    ``posehead train`` command line parses back to the job's config (--compile included)."""
    config = _config(
        None,
        tmp_path / "job",
        max_steps=7,
        compile="reduce-overhead",
        workers=2,
        seed=3,
        init_weights="w/last.pt",
        cache_images=True,
        loss_weights={"ce": 2.0, "rotation": 5.0},
        matcher_costs={"class": 3.0},
    )
    cmd = train_command(TrainJob("b", config))
    assert cmd[1:4] == ["-m", "posehead", "train"] and "--compile" in cmd
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(cmd[4:])
    args.command_line = None
    parsed = config_from_args(args)
    for field in (
        "compile",
        "max_steps",
        "batch_size",
        "lr",
        "warmup_steps",
        "device",
        "workers",
        "cache_images",
        "seed",
        "init_weights",
    ):
        assert getattr(parsed, field) == getattr(config, field), field
    assert parsed.model_overrides == config.model_overrides
    assert parsed.loss_weights == {"ce": 2.0, "rotation": 5.0} and parsed.matcher_costs == {"class": 3.0}


def test_warm_start_begins_from_the_given_weights_with_a_fresh_schedule(data, tmp_path):
    """``init_weights`` loads a finished run's weights (not the seed's fresh ones) and counts its
    steps; a second warm start from that run counts both; other presets' weights are refused."""
    first = train(_config(data, tmp_path / "first", max_steps=3, seed=1))
    # lr so small that one step cannot move the weights measurably: they stay what was loaded
    warm = train(_config(data, tmp_path / "warm", max_steps=1, lr=1e-12, init_weights=first.checkpoint))
    fresh = train(_config(data, tmp_path / "fresh", max_steps=1, lr=1e-12))
    far = 0.0
    for (k, a), b, c in zip(
        first.model.state_dict().items(), warm.model.state_dict().values(), fresh.model.state_dict().values()
    ):
        if a.is_floating_point():
            torch.testing.assert_close(b, a, atol=1e-8, rtol=0, msg=k)
            far = max(far, (c - a).abs().max().item())
    assert far > 1e-3  # without the warm start the weights would be the seed's own
    assert warm.step == 1 and warm.init["source"] == first.checkpoint and warm.init["steps"] == 3
    assert (
        warm.init["kind"] == "checkpoint"
        and warm.init["minutes"] == load_checkpoint(first.checkpoint)["elapsed_s"] / 60
    )
    assert load_checkpoint(warm.checkpoint)["init"] == warm.init  # kept for the run's records
    again = train(_config(data, tmp_path / "again", max_steps=2, init_weights=warm.checkpoint))
    assert again.init["steps"] == 1 + 3 and again.init["initialised_from"] == warm.init
    with pytest.raises(CheckpointError, match="init-weights"):
        train(_config(data, tmp_path / "other", max_steps=1, preset="model_b", init_weights=first.checkpoint))
    with pytest.raises(FileNotFoundError, match="no such folder or file"):
        train(_config(data, tmp_path / "none", max_steps=1, init_weights=str(tmp_path / "missing.pt")))
    # a checkpoint of other classes (here: the same objects in another order) would start every
    # class from another object's head; refused before any weight is loaded
    names = list(load_checkpoint(first.checkpoint)["dataset"]["names"])
    with pytest.raises(ValueError, match="a warm start needs the same classes in the same order"):
        load_initial_weights(warm.model, first.checkpoint, "baseline", names[::-1])


def test_the_set_help_examples_are_config_fields():
    # the help suggested --set num_decoder_layers=2, which build_model refuses (unknown override)
    import dataclasses
    import re

    from posehead.models import PoseHeadConfig

    p = argparse.ArgumentParser()
    add_arguments(p)
    (action,) = [a for a in p._actions if "--set" in a.option_strings]
    examples = re.findall(r"--set (\w+)=", action.help)
    assert examples and set(examples) <= {f.name for f in dataclasses.fields(PoseHeadConfig)}, examples
