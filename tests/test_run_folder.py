"""One run per output folder: ``train --out`` refuses an earlier run unless --resume or
--overwrite, the log of a resumed run has each step once (after SIGKILL too), a bad image
mid-epoch writes the checkpoint before failing."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap

import pytest
from train_cases import tiny_config, tiny_dataset, train_args

from posehead.checkpoint import load_checkpoint
from posehead.cli import main as posehead_main
from posehead.data import BOPDataset, BOPFormatError
from posehead.engine import train
from posehead.recipe import EpochSampler, TrainConfig

# the training tests' tiny model without dropout
TINY_MODEL = dict(d_model=32, n_heads=2, ffn_dim=64, encoder_layers=1, decoder_layers=2, num_objects=6, stem_channels=8)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> str:
    return tiny_dataset(tmp_path_factory.mktemp("run_folder"))


def _config(data, out, **kw) -> TrainConfig:
    return tiny_config(data, out, TINY_MODEL, **kw)


def _train_args(data, out, *extra) -> list[str]:
    return train_args(data, out, TINY_MODEL, *extra)


def _logged_steps(out) -> list[int]:
    with open(os.path.join(out, "train_log.jsonl")) as f:
        return [r["step"] for r in map(json.loads, f) if "loss" in r]


def _eval_steps(out) -> list[int]:
    """The steps of the log's evaluation records (the command line logs losses every 10 steps)."""
    with open(os.path.join(out, "train_log.jsonl")) as f:
        return [r["eval"]["step"] for r in map(json.loads, f) if "eval" in r]


# ----------------------------------------------------------------------------- train --out


def test_train_refuses_a_folder_holding_a_run_unless_resume_or_overwrite(data, tmp_path, capsys):
    out = tmp_path / "run"
    assert posehead_main(_train_args(data, out, "--max-steps", "2")) == 0
    before = (out / "last.pt").read_bytes(), (out / "config.json").read_text(), _eval_steps(out)
    capsys.readouterr()

    assert posehead_main(_train_args(data, out, "--max-steps", "3", "--lr", "5e-4")) == 2
    err = capsys.readouterr().err
    assert "already holds" in err and "last.pt" in err and "step 2" in err
    assert "--resume" in err and "--overwrite" in err
    # nothing was touched
    assert before == ((out / "last.pt").read_bytes(), (out / "config.json").read_text(), _eval_steps(out))

    assert posehead_main(["train", "--out", str(out), "--resume", str(out / "last.pt"), "--max-steps", "3"]) == 0
    assert _eval_steps(out) == [2, 3]  # --resume continues the same run (evaluated at its end)

    assert (
        posehead_main(_train_args(data, out, "--max-steps", "2", "--overwrite", "--resume", str(out / "last.pt"))) == 2
    )
    assert "exclude each other" in capsys.readouterr().err
    assert posehead_main(_train_args(data, out, "--max-steps", "2", "--lr", "5e-4", "--overwrite")) == 0
    assert load_checkpoint(out / "last.pt")["step"] == 2
    assert json.loads((out / "config.json").read_text())["lr"] == 5e-4
    assert _eval_steps(out) == [2]  # a new log, not appended to the old one


# ----------------------------------------------------------------------------- log after SIGKILL


def test_log_after_sigkill_and_resume_has_every_step_once(data, tmp_path):
    """Killed (SIGKILL: no handler runs) at step 6, two steps after the epoch-1 checkpoint; the
    resumed run logs steps 5 and 6 again, and the log must hold each step once."""
    out = tmp_path / "killed"
    script = textwrap.dedent(
        f"""
        import os, signal
        from posehead.engine import train
        from posehead.recipe import EpochSampler, TrainConfig
        cfg = TrainConfig(out={str(out)!r}, data={data!r}, preset="baseline", model_overrides={TINY_MODEL!r},
                          batch_size=2, lr=1e-3, warmup_steps=2, progress=False, eval_every=100, log_every=1,
                          device="cpu", epochs=3)
        train(cfg, on_step=lambda step, v: step == 6 and os.kill(os.getpid(), signal.SIGKILL))
        """
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert load_checkpoint(out / "last.pt")["step"] == 4  # the epoch-1 checkpoint
    assert _logged_steps(out) == [1, 2, 3, 4, 5, 6]
    rest = train(_config(data, out, epochs=3), resume=out / "last.pt")
    assert rest.step == 12
    assert _logged_steps(out) == list(range(1, 13))
    assert not [n for n in os.listdir(out) if ".tmp" in n]


# ----------------------------------------------------------------------------- bad image mid-epoch


def test_a_corrupt_image_mid_epoch_writes_the_checkpoint_then_fails_naming_it(data, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(data, root)
    train_set = BOPDataset(str(root), "train_synt")
    order = list(EpochSampler(len(train_set), seed=0))
    bad = train_set.records[order[5]].rgb_path  # in the third batch of epoch 0: two steps done before it
    with open(bad, "wb") as f:
        f.write(b"not a png at all")
    out = tmp_path / "run"
    with pytest.raises(BOPFormatError) as info:
        train(_config(str(root), out, epochs=2))
    message = str(info.value)
    assert str(bad) in message and str(out / "last.pt") in message and "--resume" in message
    ckpt = load_checkpoint(out / "last.pt")
    assert (ckpt["reason"], ckpt["step"], ckpt["step_in_epoch"]) == ("data error", 2, 2)
    assert _logged_steps(out) == [1, 2]
    # the command line says the same, as an error (exit 2), not a traceback
    assert posehead_main(_train_args(str(root), tmp_path / "cli", "--epochs", "2")) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "last.pt" in err and "Traceback" not in err
    assert os.path.isfile(tmp_path / "cli" / "last.pt")
