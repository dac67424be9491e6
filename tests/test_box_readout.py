"""The box readout: where it samples, that a fresh one changes nothing, and what it trains."""

from __future__ import annotations

import pytest
import torch
from test_model import C, inputs, tiny

import posehead
from posehead.models.box_readout import BoxReadout
from posehead.models.presets import PRESET_ORDER


def coordinate_map(B: int, H: int, W: int) -> torch.Tensor:
    """``(B, 2, H, W)`` float64: channel 0 the pixel centre's x in [0, 1], channel 1 its y."""
    x = (torch.arange(W, dtype=torch.float64) + 0.5) / W
    y = (torch.arange(H, dtype=torch.float64) + 0.5) / H
    return torch.stack((x[None].expand(H, W), y[:, None].expand(H, W)))[None].expand(B, 2, H, W).clone()


def test_samples_are_the_cell_centres_row_major():
    readout = BoxReadout(2, 8, grid=3)
    fmap = coordinate_map(2, 12, 16)
    boxes = torch.tensor([[[0.5, 0.5, 0.3, 0.6]], [[0.4, 0.35, 0.45, 0.3]]], dtype=torch.float64)
    got = readout.sample(fmap, boxes)  # [2, 1, 9, 2]
    assert got.shape == (2, 1, 9, 2)
    for b in range(2):
        cx, cy, w, h = boxes[b, 0].tolist()
        cells = [(i + 0.5) / 3 - 0.5 for i in range(3)]
        want = torch.tensor([[cx + u * w, cy + v * h] for v in cells for u in cells], dtype=torch.float64)
        # bilinear interpolation of a linear map is exact away from the border
        torch.testing.assert_close(got[b, 0], want, atol=1e-12, rtol=0)


def test_padded_map_and_outside_samples():
    readout = BoxReadout(2, 4, grid=2)
    H, W, Hp, Wp = 12, 16, 16, 16  # the image covers the top 12 of 16 rows
    fmap = torch.zeros(1, 2, Hp, Wp, dtype=torch.float64)
    fmap[:, :, :H] = coordinate_map(1, H, W)
    boxes = torch.tensor([[[0.5, 0.5, 0.5, 0.5], [2.0, 2.0, 0.1, 0.1]]], dtype=torch.float64)
    got = readout.sample(fmap, boxes, valid=(H / Hp, W / Wp))
    torch.testing.assert_close(got[0, 0, :, 0], torch.tensor([0.375, 0.625, 0.375, 0.625], dtype=torch.float64))
    torch.testing.assert_close(got[0, 0, :, 1], torch.tensor([0.375, 0.375, 0.625, 0.625], dtype=torch.float64))
    assert (got[0, 1] == 0).all()  # a box outside the image reads zeros
    with pytest.raises(ValueError, match="expected feature_map"):
        readout.sample(fmap[0], boxes)
    with pytest.raises(ValueError, match="grid"):
        BoxReadout(2, 4, grid=0)


def test_gradient_reaches_the_features_and_the_projection_but_not_the_boxes():
    readout = BoxReadout(3, 5, grid=2).double()
    torch.nn.init.normal_(readout.proj.weight)
    fmap = torch.randn(1, 3, 6, 8, dtype=torch.float64, requires_grad=True)
    boxes = torch.tensor([[[0.5, 0.5, 0.4, 0.4]]], dtype=torch.float64, requires_grad=True)
    readout(fmap, boxes).sum().backward()
    assert fmap.grad is not None and fmap.grad.abs().sum() > 0
    assert readout.proj.weight.grad is not None and readout.proj.weight.grad.abs().sum() > 0
    assert boxes.grad is None
    torch.autograd.gradcheck(lambda f: readout(f, boxes.detach()), (fmap.detach().requires_grad_(),))


@pytest.mark.parametrize("preset", PRESET_ORDER)
def test_a_fresh_readout_changes_nothing_then_trains(preset):
    plain, with_readout = tiny(preset).eval(), tiny(preset, box_readout=3).eval()
    missing, unexpected = with_readout.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and sorted(missing) == [
        f"heads.readout.{m}.{p}" for m in ("norm", "proj") for p in ("bias", "weight")
    ]
    images, K = inputs()
    with torch.no_grad():
        a, b = plain(images, K), with_readout(images, K)
    for key in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_rotation", "pred_translation"):
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)
    # the rotation's gradient reaches the readout (and through it the encoder's first level);
    # with refinement the first layer's heads carry it (a later layer's Δ heads start at zero)
    with_readout.train()
    out = with_readout(images, K)
    sum(o["pred_rotation"].sum() for o in [out, *out["aux_outputs"]]).backward()
    grad = with_readout.heads.readout.proj.weight.grad
    assert grad is not None and grad.abs().sum() > 0


def test_box_readout_config_errors():
    for bad in (-1, True, 2.5):
        with pytest.raises(ValueError, match="box_readout"):
            posehead.build_model("baseline", box_readout=bad)


def test_an_image_readout_starts_at_zero_reads_the_pixels_and_trains():
    """``box_readout_source="image"``: the crop CNN's readout adds nothing until trained, and the
    rotation's gradient reaches the CNN, whose input is the normalised image (not the encoder)."""
    plain, with_readout = tiny("model_b").eval(), tiny("model_b", box_readout=4, box_readout_source="image").eval()
    missing, unexpected = with_readout.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("heads.readout.") for k in missing)
    assert any(k.startswith("heads.readout.conv.") for k in missing)
    images, K = inputs()
    with torch.no_grad():
        a, b = plain(images, K), with_readout(images, K)
    for key in ("pred_logits", "pred_boxes", "pred_rotation", "pred_translation"):
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)
    with_readout.train()
    torch.nn.init.normal_(with_readout.heads.readout.proj.weight, std=0.1)
    seen = []
    hook = with_readout.heads.readout.conv[0].register_forward_hook(lambda m, args, out: seen.append(args[0].shape))
    out = with_readout(images, K)
    hook.remove()
    assert seen and seen[0][1:] == (3, 4, 4)  # (B·N, RGB, k, k) crops
    sum(o["pred_rotation"].sum() for o in [out, *out["aux_outputs"]]).backward()
    grad = with_readout.heads.readout.conv[0].weight.grad
    assert grad is not None and grad.abs().sum() > 0


def test_image_readout_config_errors():
    with pytest.raises(ValueError, match="box_readout_source"):
        posehead.build_model("baseline", box_readout=4, box_readout_source="stem")
    with pytest.raises(ValueError, match="multiple of 4"):
        posehead.build_model("baseline", box_readout=6, box_readout_source="image")
    with pytest.raises(ValueError, match="multiple of 4"):
        BoxReadout(3, 8, grid=6, conv=True)


@pytest.mark.parametrize("preset", PRESET_ORDER)
def test_readout_class_moves_the_logits_and_only_the_logits(preset):
    """``readout_class=True``: with the same weights (a readout that outputs something), the class
    logits change and the box does not; the class loss then reaches the readout, which it does
    not without the switch."""
    torch.manual_seed(0)
    plain = tiny(preset, box_readout=4).eval()
    torch.nn.init.normal_(plain.heads.readout.proj.weight, std=0.5)
    reading = tiny(preset, box_readout=4, readout_class=True).eval()
    reading.load_state_dict(plain.state_dict())
    images, K = inputs()
    with torch.no_grad():
        a, b = plain(images, K), reading(images, K)
    torch.testing.assert_close(a["pred_boxes"], b["pred_boxes"], atol=0, rtol=0)
    for key in ("pred_keypoints", "pred_rotation", "pred_translation"):
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)
    assert (a["pred_logits"] - b["pred_logits"]).abs().max() > 1e-3
    for model, reaches in ((plain, False), (reading, True)):
        model.train().zero_grad()
        out = model(images, K)
        sum(o["pred_logits"].logsumexp(-1).sum() for o in [out, *out["aux_outputs"]]).backward()
        grad = model.heads.readout.proj.weight.grad
        assert (grad is not None and grad.abs().sum() > 0) == reaches


def test_readout_class_config_errors():
    with pytest.raises(ValueError, match="needs box_readout"):
        posehead.build_model("baseline", readout_class=True)
    with pytest.raises(ValueError, match="readout_class must be True or False"):
        posehead.build_model("baseline", box_readout=4, readout_class=1)


@pytest.mark.parametrize("source", ["memory", "image"])
def test_an_empty_batch_runs_with_a_readout(source):
    # B = 0: grid_sample's output has no elements, so a view with an inferred (-1) size is ambiguous
    model = tiny("baseline", box_readout=4, box_readout_source=source).eval()
    images, K = inputs(B=2)
    with torch.no_grad():
        out = model(images[:0], K[:0])
    assert out["pred_rotation"].shape == (0, 5, 3, 3) and out["pred_logits"].shape == (0, 5, C + 1)
    for conv in (False, True):
        readout = BoxReadout(3, 8, grid=4, conv=conv)
        assert readout(torch.rand(0, 3, 8, 8), torch.rand(0, 2, 4)).shape == (0, 2, 8)
        assert readout(torch.rand(1, 3, 8, 8), torch.rand(1, 0, 4)).shape == (1, 0, 8)
