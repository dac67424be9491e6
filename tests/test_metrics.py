"""posehead.metrics: ADD, ADD-S, AUC (YCB-Video VOCap), tables and evaluation matching."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from posehead import metrics as M


def rotations(n, seed):
    return torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())


def cube_corners(half=0.05):
    return torch.tensor(
        [[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)], dtype=torch.float64
    )


def cylinder_points(n_angles=24, n_heights=5, radius=0.04, height=0.1):
    a = torch.arange(n_angles, dtype=torch.float64) * (2 * math.pi / n_angles)
    h = torch.linspace(-height / 2, height / 2, n_heights, dtype=torch.float64)
    A, H = torch.meshgrid(a, h, indexing="ij")
    return torch.stack((radius * A.cos(), radius * A.sin(), H), -1).reshape(-1, 3)


def rot_z(theta):
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)


def add_s_brute_force(R_gt, t_gt, R_p, t_p, pts):
    gt = (pts @ R_gt.T + t_gt).numpy()
    pr = (pts @ R_p.T + t_p).numpy()
    return float(np.mean([min(np.linalg.norm(pr - g, axis=1)) for g in gt]))


def test_identity_pose_has_zero_error():
    R, t = rotations(5, 0), torch.randn(5, 3, dtype=torch.float64) + torch.tensor([0, 0, 1.0], dtype=torch.float64)
    pts = torch.randn(300, 3, dtype=torch.float64) * 0.05
    assert M.add(R, t, R, t, pts).abs().max() < 1e-12
    assert M.add_s(R, t, R, t, pts).abs().max() < 1e-9
    # float32: the gt-frame computation keeps ADD-S well below a tenth of a millimetre
    assert M.add_s(R.float(), t.float(), R.float(), t.float(), pts.float()).abs().max() < 1e-4


def test_pure_translation_of_one_centimetre():
    R = rotations(6, 1)
    t = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64).expand(6, 3)
    direction = torch.nn.functional.normalize(torch.randn(6, 3, dtype=torch.float64), dim=-1)
    pts = cube_corners()  # corners 10 cm apart: the nearest shifted point is each point's own image
    torch.testing.assert_close(M.add(R, t, R, t + 0.01 * direction, pts), torch.full((6,), 0.01, dtype=torch.float64))
    torch.testing.assert_close(M.add_s(R, t, R, t + 0.01 * direction, pts), torch.full((6,), 0.01, dtype=torch.float64))


def test_symmetric_object_rotated_by_its_symmetry():
    pts = cylinder_points()
    R_gt, t = rotations(1, 2)[0], torch.tensor([0.0, 0.1, 0.9], dtype=torch.float64)
    R_pred = R_gt @ rot_z(2 * math.pi * 5 / 24)  # a symmetry of the sampled cylinder
    assert M.add_s(R_gt, t, R_pred, t, pts).item() < 1e-9
    assert M.add(R_gt, t, R_pred, t, pts).item() > 0.02
    sym = M.add_or_add_s(R_gt, t, R_pred, t, pts, symmetric=True)
    non = M.add_or_add_s(R_gt, t, R_pred, t, pts, symmetric=False)
    assert sym.item() < 1e-9 and non.item() > 0.02


def test_add_s_matches_brute_force_and_is_at_most_add():
    gen = torch.Generator().manual_seed(3)
    n = 9
    R_gt, R_p = rotations(n, 4), rotations(n, 5)
    t_gt = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.1
    t_p = t_gt + torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.02
    pts = torch.randn(n, 50, 3, generator=gen, dtype=torch.float64) * 0.05  # per-instance points
    got = M.add_s(R_gt, t_gt, R_p, t_p, pts)
    expect = [add_s_brute_force(R_gt[i], t_gt[i], R_p[i], t_p[i], pts[i]) for i in range(n)]
    np.testing.assert_allclose(got.numpy(), expect, rtol=1e-7, atol=1e-9)
    adds = M.add(R_gt, t_gt, R_p, t_p, pts)
    expect_add = [((pts[i] @ R_gt[i].T + t_gt[i]) - (pts[i] @ R_p[i].T + t_p[i])).norm(dim=-1).mean() for i in range(n)]
    np.testing.assert_allclose(adds.numpy(), torch.stack(expect_add).numpy(), rtol=1e-10)
    assert (got <= adds + 1e-12).all()


def test_leading_dims_broadcasting_and_chunking(monkeypatch):
    gen = torch.Generator().manual_seed(6)
    R_gt, R_p = rotations(12, 7).reshape(3, 4, 3, 3), rotations(12, 8).reshape(3, 4, 3, 3)
    t_gt = torch.randn(3, 4, 3, generator=gen, dtype=torch.float64)
    t_p = t_gt + 0.01 * torch.randn(3, 4, 3, generator=gen, dtype=torch.float64)
    pts = torch.randn(40, 3, generator=gen, dtype=torch.float64) * 0.05
    a, s = M.add(R_gt, t_gt, R_p, t_p, pts), M.add_s(R_gt, t_gt, R_p, t_p, pts)
    assert a.shape == s.shape == (3, 4)
    flat = M.add_s(R_gt.reshape(12, 3, 3), t_gt.reshape(12, 3), R_p.reshape(12, 3, 3), t_p.reshape(12, 3), pts)
    torch.testing.assert_close(s.reshape(12), flat)
    monkeypatch.setattr(M, "_CHUNK_ELEMENTS", 2 * 40 * 40 + 7)  # chunks of 2 instances, a ragged last one
    torch.testing.assert_close(M.add_s(R_gt, t_gt, R_p, t_p, pts), s)
    torch.testing.assert_close(M.add(R_gt, t_gt, R_p, t_p, pts), a)


def test_add_or_add_s_per_instance_mask():
    R_gt, R_p = rotations(4, 9), rotations(4, 10)
    t = torch.zeros(4, 3, dtype=torch.float64)
    pts = cylinder_points()
    mask = torch.tensor([True, False, False, True])
    out = M.add_or_add_s(R_gt, t, R_p, t, pts, mask)
    torch.testing.assert_close(out[mask], M.add_s(R_gt, t, R_p, t, pts)[mask])
    torch.testing.assert_close(out[~mask], M.add(R_gt, t, R_p, t, pts)[~mask])


def test_large_batch_runs_in_chunks():
    gen = torch.Generator().manual_seed(11)
    n, P = 64, 1000
    R = rotations(n, 12).float()
    t = torch.randn(n, 3, generator=gen)
    pts = torch.randn(P, 3, generator=gen) * 0.05
    out = M.add_s(R, t, R, t + torch.tensor([0.0, 0.0, 0.001]), pts)
    assert out.shape == (n,) and (out <= 0.001 + 1e-5).all() and (out >= 0).all()


# --------------------------------------------------------------------------- AUC


def vocap_matlab(errors, max_distance=0.1):
    """A line-by-line transcription of the YCB-Video toolbox (plot_accuracy_keyframe.m + VOCap)."""
    D = np.array(errors, dtype=float)
    D[np.isnan(D)] = np.inf
    D[D > max_distance] = np.inf
    d = np.sort(D)
    n = len(d)
    accuracy = np.cumsum(np.ones(n)) / n
    index = np.isfinite(d)
    rec, prec = d[index], accuracy[index]
    if len(rec) == 0:
        return 0.0
    mrec = [0.0] + list(rec) + [max_distance]
    mpre = [0.0] + list(prec) + [prec[-1]]
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    ap = 0.0
    for i in range(1, len(mrec)):
        if mrec[i] != mrec[i - 1]:
            ap += (mrec[i] - mrec[i - 1]) * mpre[i]
    return ap / max_distance


def test_auc_hand_computed():
    # sorted finite errors 0.01, 0.02, 0.05 of n = 4 → accuracies 1/4, 2/4, 3/4
    # area = 0.01·1/4 + 0.01·2/4 + 0.03·3/4 + 0.05·3/4 = 0.0675 → /0.1 = 0.675
    assert M.auc([0.05, 0.01, math.inf, 0.02]) == pytest.approx(0.675)
    assert M.auc([0.0, 0.0, 0.0]) == pytest.approx(1.0)
    assert M.auc([math.inf, math.inf]) == 0.0
    # above the threshold is a failure exactly like a missing detection
    assert M.auc([0.05, 0.01, 0.2, 0.02]) == pytest.approx(0.675)
    assert M.auc([0.05, 0.01, math.nan, 0.02]) == pytest.approx(0.675)
    # a different range: same errors in units of the threshold
    assert M.auc([0.5, 0.1, math.inf, 0.2], max_threshold=1.0) == pytest.approx(0.675)
    assert math.isnan(M.auc([]))


def test_auc_matches_toolbox_transcription_with_ties_and_failures():
    rng = np.random.default_rng(0)
    for _ in range(20):
        e = np.round(rng.uniform(0, 0.13, size=rng.integers(1, 40)), 3)  # rounding makes ties
        e[rng.random(e.size) < 0.2] = np.inf
        assert M.auc(e) == pytest.approx(vocap_matlab(e), abs=1e-12)
        assert M.auc(torch.from_numpy(e)) == pytest.approx(vocap_matlab(e), abs=1e-12)


def test_auc_is_the_step_integral_plus_the_documented_right_endpoint_term():
    rng = np.random.default_rng(1)
    e = rng.uniform(0, 0.1, size=500)
    e[:50] = np.inf
    n = e.size
    grid = np.linspace(0, 0.1, 200001)
    acc = (np.sort(e)[None, :] <= grid[:, None]).sum(1) / n  # accuracy–threshold curve
    integral = np.trapezoid(acc, grid) / 0.1 if hasattr(np, "trapezoid") else np.trapz(acc, grid) / 0.1
    d_max = np.max(e[np.isfinite(e)])
    assert M.auc(e) == pytest.approx(integral + d_max / n / 0.1, abs=1e-4)


def test_accuracy_within_diameter():
    e = [0.001, 0.009, 0.011, math.inf]
    assert M.accuracy_within_diameter(e, 0.1) == pytest.approx(0.5)
    assert M.accuracy_within_diameter(e, [0.1, 0.05, 0.2, 1.0]) == pytest.approx(
        0.5
    )  # 0.001<0.01, 0.009>0.005, 0.011<0.02, inf


def test_per_class_table_and_markdown():
    labels = [0, 0, 2, 2, 2]
    add_s_err = [0.0, 0.05, 0.01, 0.02, math.inf]
    add_err = [0.0, 0.08, 0.01, 0.03, math.inf]
    rows = M.per_class_table(
        labels,
        add_s_err,
        add_err,
        diameters=[0.1, 0.2, 0.3],
        class_names=["a", "b", "c"],
        symmetric=[False, False, True],
    )
    assert [r.name for r in rows] == ["a", "c*", "mean"]
    assert rows[0].auc_add_s == pytest.approx(M.auc([0.0, 0.05]))
    assert rows[1].auc_add_or_add_s == pytest.approx(M.auc([0.01, 0.03, math.inf]))
    assert rows[0].accuracy_add_or_add_s_01d == pytest.approx(0.5)  # 0.0 < 0.01, 0.08 > 0.01
    assert rows[1].accuracy_add_or_add_s_01d == pytest.approx(1 / 3)  # strict: 0.03 is not < 0.03
    assert rows[2].auc_add_s == pytest.approx((rows[0].auc_add_s + rows[1].auc_add_s) / 2)
    assert rows[2].count == 5
    md = M.format_markdown_table(rows)
    assert md.count("\n") == 1 + len(rows) and "| c* |" in md and f"{rows[0].auc_add_s * 100:.1f}" in md
    with pytest.raises(ValueError, match="labels must be in"):
        M.per_class_table([5], [0.0], [0.0], diameters=[0.1])


# --------------------------------------------------------------------------- evaluation matching


def test_match_by_class():
    pred_labels = torch.tensor([3, 1, 3, 0, 1])
    scores = torch.tensor([0.5, 0.9, 0.7, 0.2, 0.95])
    out = M.match_by_class(pred_labels, scores, torch.tensor([3, 2, 1, 1]))
    # class 3 → best is query 2; class 2 → none; class 1 twice → queries 4 then 1
    assert out.tolist() == [2, -1, 4, 1]
    assert M.match_by_class(pred_labels, scores, torch.tensor([], dtype=torch.long)).shape == (0,)


def test_rotation_error_is_the_geodesic_angle():
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    angles = torch.tensor([0.0, 10.0, 90.0, 179.0], dtype=torch.float64)
    rel = torch.from_numpy(
        Rotation.from_rotvec((torch.deg2rad(angles)[:, None] * axis / axis.norm()).numpy()).as_matrix()
    )
    R_gt = rotations(4, 3)
    torch.testing.assert_close(M.rotation_error_deg(R_gt, R_gt @ rel), angles, atol=1e-6, rtol=0)
    torch.testing.assert_close(M.rotation_error_deg(R_gt @ rel, R_gt), angles, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="must be"):
        M.rotation_error_deg(R_gt[..., :2], R_gt)


def test_instance_errors_breakdown_separates_rotation_from_translation():
    """One non-symmetric instance rotated 30° and shifted by (3, 4, 12) mm, one symmetric, one missed."""
    gen = torch.Generator().manual_seed(1)
    pts = torch.randn(3, 80, 3, generator=gen, dtype=torch.float64) * 0.05
    R_gt = rotations(3, 5)
    t_gt = torch.tensor([[0.1, 0.0, 1.0], [-0.1, 0.1, 0.9], [0.0, 0.0, 1.2]], dtype=torch.float64)
    rel = torch.from_numpy(Rotation.from_rotvec([0.0, 0.0, math.radians(30)]).as_matrix())
    R_p, t_p = R_gt.clone(), t_gt.clone()
    R_p[0], t_p[0] = R_gt[0] @ rel, t_gt[0] + torch.tensor([0.003, 0.004, -0.012], dtype=torch.float64)
    R_p[1] = R_gt[1] @ rel
    logits = torch.full((1, 3, 4), -5.0, dtype=torch.float64)
    logits[0, 0, 0], logits[0, 1, 1] = 5.0, 5.0  # nothing predicts class 2
    out = {"pred_logits": logits, "pred_rotation": R_p[None], "pred_translation": t_p[None]}
    tgt = [{"labels": torch.tensor([0, 1, 2]), "rotation": R_gt, "translation": t_gt}]
    res = M.instance_errors(out, tgt, pts, symmetric=[False, True, False])
    assert res["rotation_deg"][0].item() == pytest.approx(30.0, abs=1e-6)
    assert math.isnan(res["rotation_deg"][1].item()) and math.isnan(res["rotation_deg"][2].item())
    assert res["translation_xy"][0].item() == pytest.approx(0.005, abs=1e-12)
    assert res["translation_z"][0].item() == pytest.approx(0.012, abs=1e-12)
    assert res["translation_xy"][1].item() == pytest.approx(0.0, abs=1e-12)
    args0 = (R_gt[:1], t_gt[:1])
    only_t = M.add(*args0, R_gt[:1], t_p[:1], pts[:1])  # the shift alone: |dt| = 13 mm
    only_R = M.add(*args0, R_p[:1], t_gt[:1], pts[:1])
    assert only_t.item() == pytest.approx(0.013, abs=1e-9)
    assert res["add_or_add_s_true_rotation"][0].item() == pytest.approx(only_t.item(), abs=1e-12)
    assert res["add_or_add_s_true_translation"][0].item() == pytest.approx(only_R.item(), abs=1e-12)
    assert res["add_or_add_s_true_translation"][1].item() < res["add"][1].item()  # ADD-S for the symmetric one
    assert math.isinf(res["add_or_add_s_true_rotation"][2].item()) and math.isnan(res["translation_z"][2].item())


def test_instance_errors_end_to_end():
    C, N = 3, 5
    gen = torch.Generator().manual_seed(0)
    pts = torch.randn(C, 60, 3, generator=gen) * 0.05
    R = rotations(2 * N, 13).float().reshape(2, N, 3, 3)
    t = torch.randn(2, N, 3, generator=gen) + torch.tensor([0, 0, 1.0])
    logits = torch.full((2, N, C + 1), -5.0)
    logits[0, 1, 2] = 5.0  # image 0: query 1 says class 2
    logits[0, 3, 0] = 5.0  # query 3 says class 0
    logits[1, :, C] = 5.0  # image 1: no objects
    outputs = {"pred_logits": logits, "pred_rotation": R, "pred_translation": t}
    targets = [
        {
            "labels": torch.tensor([2, 0, 1]),
            "rotation": R[0, [1, 3, 0]],
            "translation": t[0, [1, 3, 0]] + torch.tensor([0.0, 0.0, 0.0]),
        },
        {"labels": torch.tensor([1]), "rotation": R[1, :1], "translation": t[1, :1]},
    ]
    targets[0]["translation"][1] += torch.tensor([0.01, 0.0, 0.0])  # class 0 off by 1 cm
    res = M.instance_errors(outputs, targets, pts, symmetric=[False, True, False])
    assert res["labels"].tolist() == [2, 0, 1, 1] and res["image"].tolist() == [0, 0, 0, 1]
    assert res["add"][0].item() < 1e-6 and res["add"][1].item() == pytest.approx(0.01, abs=1e-6)
    # the flat-logit queries' best object class is 0 (argmax of a tie), so no query of image 0
    # and none of image 1 predicts class 1: both class-1 instances are missing
    assert math.isinf(res["add"][2].item()) and math.isinf(res["add_or_add_s"][3].item())
    assert math.isnan(res["score"][3].item()) and res["score"][0].item() > 0.9


def test_instance_errors_with_nothing_above_the_threshold_marks_every_instance_missing():
    """A score threshold above every prediction's score (or NaN scores from a diverged model)
    keeps no prediction: every instance is missing (``inf`` errors, ``nan`` score), not an
    IndexError."""
    pts = torch.randn(2, 20, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 0.05
    R = rotations(3, 7)[None]
    t = torch.tensor([[[0.0, 0.0, 1.0], [0.1, 0.0, 1.1], [0.0, 0.1, 0.9]]], dtype=torch.float64)
    logits = torch.randn(1, 3, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    tgt = [{"labels": torch.tensor([0, 1]), "rotation": R[0, :2], "translation": t[0, :2]}]
    for out, threshold in (
        ({"pred_logits": logits, "pred_rotation": R, "pred_translation": t}, 1.01),
        ({"pred_logits": torch.full_like(logits, math.nan), "pred_rotation": R, "pred_translation": t}, 0.0),
    ):
        res = M.instance_errors(out, tgt, pts, symmetric=[False, True], score_threshold=threshold)
        assert res["labels"].tolist() == [0, 1]
        assert res["add"].isinf().all() and res["add_or_add_s"].isinf().all() and res["score"].isnan().all()


def test_pose_errors_need_at_least_one_model_point():
    # P = 0 raised RuntimeError "cannot reshape tensor of 0 elements"; the mean over no points is undefined
    R, t = rotations(2, 1), torch.zeros(2, 3, dtype=torch.float64)
    for fn in (M.add, M.add_s):
        with pytest.raises(ValueError, match=r"points must hold at least one point \(P >= 1\)"):
            fn(R, t, R, t, torch.zeros(0, 3, dtype=torch.float64))


def test_per_class_table_rejects_a_symmetric_flag_per_class_of_the_wrong_length():
    # one flag short cut the class names short (zip) and raised IndexError
    args = ([0, 1, 1], [0.01, 0.02, 0.5], [0.01, 0.02, 0.5], [0.1, 0.2])
    for sym in ([True], [True, False, True]):
        with pytest.raises(ValueError, match=r"symmetric must have 2 entries \(one per diameter\), got"):
            M.per_class_table(*args, symmetric=sym)


def _one_image_problem(C=3, N=4, n=2):
    gen = torch.Generator().manual_seed(4)
    R, t = rotations(N, 9)[None], torch.randn(1, N, 3, generator=gen, dtype=torch.float64)
    out = {"pred_logits": torch.randn(1, N, C + 1, generator=gen), "pred_rotation": R, "pred_translation": t}
    tgt = [{"labels": torch.arange(n), "rotation": R[0, :n], "translation": t[0, :n]}]
    return out, tgt, torch.randn(C, 20, 3, generator=gen, dtype=torch.float64), [False, True, False][:C]


def test_instance_errors_rejects_inputs_that_do_not_fit_together():
    out, tgt, pts, sym = _one_image_problem()
    M.instance_errors(out, tgt, pts, sym)  # fits
    # (P, 3) points used to index points as classes: a silently wrong error per instance
    with pytest.raises(ValueError, match=r"model_points must have shape \(C, P, 3\) = \(3, P, 3\)"):
        M.instance_errors(out, tgt, pts[0], sym)
    with pytest.raises(ValueError, match=r"model_points must have shape \(C, P, 3\) = \(3, P, 3\)"):
        M.instance_errors(out, tgt, pts[:2], sym)
    with pytest.raises(ValueError, match=r"symmetric must have shape \(C,\) = \(3,\)"):  # was an IndexError
        M.instance_errors(out, tgt, pts, sym[:1])
    # a label outside [0, C) was silently a missing detection
    for bad in (3, -1):
        with pytest.raises(ValueError, match=r"targets\[0\]\['labels'\] must be class ids in \[0, 3\)"):
            M.instance_errors(out, [dict(tgt[0], labels=torch.tensor([0, bad]))], pts, sym)
    with pytest.raises(ValueError, match=r"targets\[0\]\['rotation'\] must have shape \(n, 3, 3\) = \(2, 3, 3\)"):
        M.instance_errors(out, [dict(tgt[0], rotation=tgt[0]["rotation"][:1])], pts, sym)  # was an IndexError
    with pytest.raises(ValueError, match=r"targets\[0\]\['translation'\] must have shape \(n, 3\) = \(2, 3\)"):
        M.instance_errors(out, [dict(tgt[0], translation=tgt[0]["translation"][:, :2])], pts, sym)


def test_auc_refuses_negative_errors_none_and_an_infinite_threshold():
    """Errors are distances: a negative one (a bug upstream) would score above 1. ``None`` is not
    an empty list, and an infinite threshold has no area to normalise by."""
    assert M.auc([0.01, 0.05]) == pytest.approx(M.auc(torch.tensor([0.01, 0.05])))
    with pytest.raises(ValueError, match=r"must be >= 0, got \[-0\.5\]"):
        M.auc([0.01, -0.5])
    with pytest.raises(TypeError, match="got None"):
        M.auc(None)
    with pytest.raises(ValueError, match="finite number > 0"):
        M.auc([0.01], max_threshold=math.inf)
