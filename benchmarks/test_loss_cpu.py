"""``python -m benchmarks.loss_cpu`` as a smoke test: it checks the two SLoss formulations equal,
then prints its table; a formulation that differs stops it before anything is timed."""

import pytest
import torch

from benchmarks import loss_cpu
from posehead.losses import HungarianPoseLoss


def test_loss_cpu_runs_and_prints_both_variants(capsys):
    assert loss_cpu.main(["--batch-sizes", "2", "--steps", "1", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "equal before timing" in out
    assert "| loss forward + backward, batch 2 |" in out and "| model_b training step, batch 2 |" in out
    # the swap is undone: the loss is left with its own formulation
    assert HungarianPoseLoss.__dict__["_nearest_point_distance"].__func__.__name__ == "_nearest_point_distance"


def test_loss_cpu_stops_when_the_formulations_differ(monkeypatch):
    def off_by_a_millimetre(pred, gt):
        return torch.cdist(pred, gt).amin(-1) + 1e-3

    monkeypatch.setattr(HungarianPoseLoss, "_nearest_point_distance", staticmethod(off_by_a_millimetre))
    with pytest.raises(SystemExit, match="the variants differ"):
        loss_cpu.main(["--batch-sizes", "2", "--steps", "1", "--rounds", "1"])
