"""Checkpoint writes: the data is fsynced before the rename, and a failed save leaves the old
file and no temporary file."""

from __future__ import annotations

import os

import pytest
import torch

from posehead.checkpoint import atomic_save


def test_atomic_save_fsyncs_before_the_rename(tmp_path, monkeypatch):
    path = str(tmp_path / "last.pt")
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", fd)), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("replace", b)), real_replace(a, b))[1])
    atomic_save({"x": torch.arange(3)}, path)
    assert torch.equal(torch.load(path, weights_only=True)["x"], torch.arange(3))
    kinds = [e[0] for e in events]
    assert "fsync" in kinds and kinds.index("fsync") < kinds.index("replace")  # the data is on disk first
    assert os.listdir(tmp_path) == ["last.pt"]


def test_atomic_save_that_fails_leaves_the_old_file_and_no_temp_file(tmp_path):
    path = str(tmp_path / "last.pt")
    atomic_save({"x": torch.ones(2)}, path)
    with pytest.raises(TypeError, match="pickle"):
        atomic_save({"x": torch.zeros(2), "bad": (i for i in range(2))}, path)  # a generator cannot be pickled
    assert os.listdir(tmp_path) == ["last.pt"]
    assert torch.equal(torch.load(path, weights_only=True)["x"], torch.ones(2))
