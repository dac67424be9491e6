"""posehead.losses.HungarianPoseLoss: zero at the target, gradients, aux terms, known values."""

import math

import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from posehead import geometry as G
from posehead.losses import HungarianPoseLoss, LossWeights, SetCriterion

C, P, W, H = 4, 48, 640, 480
SYMMETRIC = torch.tensor([False, True, False, True])
ZERO_TERMS = ("loss_bbox", "loss_giou", "loss_keypoints", "loss_cross_ratio", "loss_rotation", "loss_translation")


def model_points(seed=0):
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(C, P, 3, generator=gen) * 0.04
    # the symmetric classes are sampled cylinders (24-fold symmetric about z)
    a = torch.arange(24) * (2 * math.pi / 24)
    ring = torch.stack((0.03 * a.cos(), 0.03 * a.sin(), torch.zeros(24)), -1)
    cyl = torch.cat([ring + torch.tensor([0, 0, h]) for h in (-0.04, 0.04)])  # [48, 3]
    for c in (1, 3):
        pts[c] = cyl
    return pts


def make_targets(sizes, seed=0):
    gen = torch.Generator().manual_seed(seed)
    K = torch.tensor([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    targets = []
    for n in sizes:
        R = torch.from_numpy(Rotation.random(n, random_state=seed + n).as_matrix()).float()
        t = torch.cat((0.2 * torch.rand(n, 2, generator=gen) - 0.1, 0.8 + 0.4 * torch.rand(n, 1, generator=gen)), -1)
        labels = torch.randint(0, C, (n,), generator=gen)
        kp3d = G.box_keypoints(torch.full((n, 3), -0.05), torch.full((n, 3), 0.05))
        uv = G.project(G.transform_points(kp3d, R, t), K) / torch.tensor([W, H])  # [n, 32, 2]
        xyxy = torch.cat((uv.amin(1), uv.amax(1)), -1)
        targets.append(
            {"labels": labels, "boxes": G.box_xyxy_to_cxcywh(xyxy), "keypoints": uv, "rotation": R, "translation": t}
        )
    return targets


def outputs_at_target(targets, N, seed=0, logit=30.0):
    """Predictions equal to the targets on random queries; the other queries say no-object."""
    gen = torch.Generator().manual_seed(seed)
    B = len(targets)
    out = {
        "pred_logits": torch.full((B, N, C + 1), -logit),
        "pred_boxes": torch.rand(B, N, 4, generator=gen) * 0.3 + 0.1,
        "pred_keypoints": torch.rand(B, N, 32, 2, generator=gen),
        "pred_rotation": G.rot6d_to_matrix(torch.randn(B, N, 6, generator=gen)),
        "pred_translation": torch.randn(B, N, 3, generator=gen),
    }
    out["pred_logits"][..., C] = logit
    for b, t in enumerate(targets):
        q = torch.randperm(N, generator=gen)[: len(t["labels"])]
        out["pred_logits"][b, q] = -logit
        out["pred_logits"][b, q, t["labels"]] = logit
        out["pred_boxes"][b, q] = t["boxes"]
        out["pred_keypoints"][b, q] = t["keypoints"]
        out["pred_rotation"][b, q] = t["rotation"]
        out["pred_translation"][b, q] = t["translation"]
    return out


def criterion(**kw):
    return HungarianPoseLoss(C, model_points(), SYMMETRIC, **kw)


def test_every_term_is_zero_at_the_target_and_class_nll_is_minimal():
    targets = make_targets([3, 0, 5])
    out = outputs_at_target(targets, N=8)
    out["aux_outputs"] = [outputs_at_target(targets, N=8, seed=1)]
    terms = criterion()(out, targets)
    for name in ZERO_TERMS:
        assert terms[name].item() == pytest.approx(0.0, abs=2e-5), name
        assert terms[name + "_0"].item() == pytest.approx(0.0, abs=2e-5), name
    assert terms["loss_ce"].item() < 1e-6
    # any perturbation of the class logits raises the class term
    worse = dict(out, pred_logits=out["pred_logits"] * 0.1)
    assert criterion()(worse, targets)["loss_ce"] > terms["loss_ce"] + 1e-3


def test_all_terms_have_finite_gradients_including_at_the_target():
    targets = make_targets([4, 2], seed=3)
    for out in (outputs_at_target(targets, N=6, logit=3.0), outputs_at_target(targets, N=6, seed=5, logit=0.1)):
        leaves = {k: v.clone().requires_grad_() for k, v in out.items()}
        terms = criterion()(leaves, targets)
        terms["loss"].backward()
        for k, v in leaves.items():
            assert v.grad is not None and torch.isfinite(v.grad).all(), k
    # away from the target every prediction tensor receives a non-zero gradient
    gen = torch.Generator().manual_seed(9)
    rand = {
        "pred_logits": torch.randn(2, 6, C + 1, generator=gen),
        "pred_boxes": torch.rand(2, 6, 4, generator=gen) * 0.4 + 0.1,
        "pred_keypoints": torch.rand(2, 6, 32, 2, generator=gen),
        "pred_rot6d": torch.randn(2, 6, 6, generator=gen),
        "pred_translation": torch.randn(2, 6, 3, generator=gen),
    }
    leaves = {k: v.requires_grad_() for k, v in rand.items()}
    out = {k: v for k, v in leaves.items() if k != "pred_rot6d"}
    out["pred_rotation"] = G.rot6d_to_matrix(leaves["pred_rot6d"])
    terms = criterion()(out, targets)
    terms["loss"].backward()
    for k, v in leaves.items():
        assert torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0, k


def test_sloss_nearest_point_matches_cdist_minimum_value_and_gradient():
    # the nearest point is chosen without autograd; value and gradient must be those of the
    # differentiable minimum over the full distance matrix (float64, random points, no ties)
    gen = torch.Generator().manual_seed(3)
    pred = (torch.randn(5, 40, 3, generator=gen, dtype=torch.float64) * 0.05).requires_grad_()
    gt = torch.randn(5, 40, 3, generator=gen, dtype=torch.float64) * 0.05
    got = HungarianPoseLoss._nearest_point_distance(pred, gt)
    ref_pred = pred.detach().clone().requires_grad_()
    ref = (torch.cdist(ref_pred, gt).amin(-1).square() + 1e-12).sqrt()
    assert got.shape == (5, 40)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    w = torch.rand(5, 40, generator=gen, dtype=torch.float64)  # a non-uniform upstream gradient
    (g_got,) = torch.autograd.grad((got * w).sum(), pred)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), ref_pred)
    assert g_got.abs().sum() > 0
    torch.testing.assert_close(g_got, g_ref, rtol=1e-10, atol=1e-12)


def test_sloss_nearest_point_is_float32_under_autocast():
    # a DETR training loop may call the criterion inside autocast: the nearest-point search must
    # not drop to bfloat16, whose ~1e-4 m² resolution of |g|² − 2p·g would pick wrong points
    gen = torch.Generator().manual_seed(4)
    pred = torch.randn(4, 500, 3, generator=gen) * 0.05
    gt = pred[:, torch.randperm(500, generator=gen)] + torch.randn(4, 500, 3, generator=gen) * 0.002
    plain = HungarianPoseLoss._nearest_point_distance(pred, gt)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under = HungarianPoseLoss._nearest_point_distance(pred, gt)
    assert under.dtype == torch.float32
    torch.testing.assert_close(under, plain, rtol=0, atol=0)


def test_ploss_and_sloss_known_values():
    crit = criterion(losses=("pose",))
    theta = 0.7
    Rz = torch.tensor([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    I = torch.eye(3)
    pts = crit.model_points
    for label, sym in ((0, False), (1, True)):
        terms = crit.loss_pose(Rz[None], torch.zeros(1, 3), I[None], torch.zeros(1, 3), torch.tensor([label]), 1.0)
        # PLoss: |(Rz - I) x| per point
        expect = ((pts[label] @ Rz.T) - pts[label]).norm(dim=-1).mean()
        if sym:  # SLoss: nearest point; the cylinder is symmetric under multiples of 15°
            # in float64: float32 cdist goes through |a|² + |b|² − 2ab here and is off by 1.5e-5
            expect = torch.cdist(pts[label].double() @ Rz.double().T, pts[label].double()).amin(-1).mean()
            assert expect < ((pts[label] @ Rz.T) - pts[label]).norm(dim=-1).mean()
        assert terms["loss_rotation"].item() == pytest.approx(expect.item(), rel=1e-5)
    # SLoss vanishes for a rotation by the cylinder's symmetry, PLoss does not
    R15 = torch.tensor(
        [
            [math.cos(math.pi / 12), -math.sin(math.pi / 12), 0],
            [math.sin(math.pi / 12), math.cos(math.pi / 12), 0],
            [0, 0, 1],
        ]
    )
    s = crit.loss_pose(R15[None], torch.zeros(1, 3), I[None], torch.zeros(1, 3), torch.tensor([1]), 1.0)
    assert s["loss_rotation"].item() < 1e-5
    # translation: L1 summed over x, y, z, divided by the number of boxes
    t = crit.loss_pose(
        I.expand(2, 3, 3),
        torch.tensor([[0.01, -0.02, 0.03], [0.0, 0.0, 0.1]]),
        I.expand(2, 3, 3),
        torch.zeros(2, 3),
        torch.tensor([0, 2]),
        4.0,
    )
    assert t["loss_translation"].item() == pytest.approx((0.06 + 0.1) / 4)


def test_empty_targets_give_pure_no_object_cross_entropy():
    gen = torch.Generator().manual_seed(2)
    targets = make_targets([0, 0])
    out = outputs_at_target(targets, N=5)
    out["pred_logits"] = torch.randn(2, 5, C + 1, generator=gen)
    terms = criterion()(out, targets)
    expect = F.cross_entropy(out["pred_logits"].reshape(-1, C + 1), torch.full((10,), C))
    assert terms["loss_ce"].item() == pytest.approx(expect.item(), rel=1e-5)
    for name in ZERO_TERMS:
        assert terms[name].item() == 0.0


def test_no_object_weight_is_eos_coef():
    targets = make_targets([2], seed=4)
    out = outputs_at_target(targets, N=6, logit=0.5)
    out["pred_logits"] = out["pred_logits"] + torch.randn(1, 6, C + 1, generator=torch.Generator().manual_seed(0))
    crit = criterion(eos_coef=0.25)
    idx = crit.matcher(out, targets)[0]
    target_classes = torch.full((6,), C)
    target_classes[idx[0]] = targets[0]["labels"][idx[1]]
    weight = torch.ones(C + 1)
    weight[C] = 0.25
    expect = F.cross_entropy(out["pred_logits"][0], target_classes, weight)
    assert crit(out, targets)["loss_ce"].item() == pytest.approx(expect.item(), rel=1e-5)


def test_total_is_the_weighted_sum_over_final_and_aux_layers():
    targets = make_targets([3, 1], seed=6)
    out = outputs_at_target(targets, N=5, logit=1.0)
    gen = torch.Generator().manual_seed(3)
    out["pred_boxes"] = out["pred_boxes"] * 0.9 + 0.05 * torch.rand(2, 5, 4, generator=gen)
    out["pred_translation"] = out["pred_translation"] + 0.01
    out["aux_outputs"] = [outputs_at_target(targets, N=5, seed=s, logit=0.5) for s in (1, 2)]
    weights = {
        "ce": 2.0,
        "bbox": 3.0,
        "giou": 0.5,
        "keypoints": 7.0,
        "cross_ratio": 1.5,
        "rotation": 4.0,
        "translation": 6.0,
    }
    crit = criterion(weights=weights)
    terms = crit(out, targets)
    names = [f"loss_{k}" for k in weights]
    assert set(terms) == {*names, *(f"{n}_{i}" for n in names for i in (0, 1)), "loss"}
    total = sum(weights[n[5:]] * (terms[n] + terms[n + "_0"] + terms[n + "_1"]) for n in names)
    assert terms["loss"].item() == pytest.approx(total.item(), rel=1e-6)
    no_aux = HungarianPoseLoss(C, model_points(), SYMMETRIC, weights=weights, aux_loss=False)(out, targets)
    assert set(no_aux) == {*names, "loss"}
    assert LossWeights().as_dict()["loss_giou"] == 2.0 and LossWeights().bbox == 5.0
    assert LossWeights().keypoints == 10.0 and LossWeights().cross_ratio == 1.0 and SetCriterion is HungarianPoseLoss


def test_loss_is_invariant_to_query_order_and_to_duplicating_the_batch():
    targets = make_targets([3, 2], seed=7)
    out = outputs_at_target(targets, N=6, logit=1.0)
    gen = torch.Generator().manual_seed(1)
    out = {k: v + 0.01 * torch.randn(v.shape, generator=gen) if k != "pred_rotation" else v for k, v in out.items()}
    base = criterion()(out, targets)
    perm = torch.randperm(6, generator=gen)
    permuted = criterion()({k: v[:, perm] for k, v in out.items()}, targets)
    doubled = criterion()({k: torch.cat((v, v)) for k, v in out.items()}, targets + targets)
    for k in base:
        assert permuted[k].item() == pytest.approx(base[k].item(), rel=1e-5, abs=1e-7), k
        assert doubled[k].item() == pytest.approx(base[k].item(), rel=1e-5, abs=1e-7), k


def test_batch_terms_are_the_instance_weighted_mean_of_each_images_terms():
    """Images of different sizes (one empty) in one batch: each matched-pair term, normalised by
    the batch's instance count, is the mean of the images' own terms weighted by their counts, so
    every image's predictions met its own targets (a wrong row offset would pair them across images)."""
    sizes = [3, 0, 5, 1]
    targets = make_targets(sizes, seed=4)
    out = outputs_at_target(targets, N=7, logit=1.0)
    gen = torch.Generator().manual_seed(2)
    out = {k: v + 0.02 * torch.randn(v.shape, generator=gen) for k, v in out.items()}
    out["aux_outputs"] = [{k: v + 0.05 for k, v in out.items()}]
    batch = criterion()(out, targets)
    single = [
        criterion()(
            {k: v[b : b + 1] for k, v in out.items() if k != "aux_outputs"}
            | {"aux_outputs": [{k: v[b : b + 1] for k, v in out["aux_outputs"][0].items()}]},
            [targets[b]],
        )
        for b in range(len(sizes))
    ]
    for name in ZERO_TERMS + tuple(f"{t}_0" for t in ZERO_TERMS):
        expect = sum(n * s[name].item() for n, s in zip(sizes, single)) / sum(sizes)
        assert batch[name].item() == pytest.approx(expect, rel=1e-5, abs=1e-7), name


def test_loss_subset_needs_only_its_target_keys():
    targets = make_targets([2])
    det_only = [{"labels": t["labels"], "boxes": t["boxes"]} for t in targets]
    out = outputs_at_target(targets, N=4)
    terms = criterion(losses=("labels", "boxes"))(
        {"pred_logits": out["pred_logits"], "pred_boxes": out["pred_boxes"]}, det_only
    )
    assert set(terms) == {"loss_ce", "loss_bbox", "loss_giou", "loss"}


def test_bad_inputs_raise_value_error():
    targets = make_targets([2])
    out = outputs_at_target(targets, N=4)
    with pytest.raises(ValueError, match="missing"):
        criterion()(out, [{k: v for k, v in targets[0].items() if k != "rotation"}])
    with pytest.raises(ValueError, match="num_classes \\+ 1"):
        criterion()(dict(out, pred_logits=out["pred_logits"][..., :-1]), targets)
    with pytest.raises(ValueError, match=r"keypoints.*\(n_i, 32, 2\)"):
        criterion()(out, [dict(targets[0], keypoints=targets[0]["keypoints"][:, :8])])
    with pytest.raises(ValueError, match="model_points"):
        HungarianPoseLoss(C, torch.zeros(C + 1, P, 3), SYMMETRIC)
    with pytest.raises(ValueError, match="symmetric"):
        HungarianPoseLoss(C, model_points(), SYMMETRIC[:2])
    with pytest.raises(ValueError, match="unknown loss weights"):
        criterion(weights={"boxes": 1.0})
    with pytest.raises(ValueError, match="unknown loss groups"):
        criterion(losses=("labels", "masks"))


@pytest.mark.parametrize("bad", [-1.0, float("nan"), "abc", [1.0], True])
def test_a_loss_weight_that_is_not_a_finite_number_at_least_zero_is_named(bad):
    # a string failed in the middle of a training step ("only integer tensors of a single element
    # can be converted to an index"), a negative weight silently maximised its term
    with pytest.raises(ValueError, match="loss weight ce must be a finite number >= 0"):
        LossWeights(ce=bad)
    with pytest.raises(ValueError, match="loss weight rotation must be a finite number >= 0"):
        criterion(weights={"rotation": bad})
    assert LossWeights(ce=0, bbox=2).ce == 0.0  # an int is a number, 0 turns the term off
