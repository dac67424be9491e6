"""posehead.geometry: rotations, boxes, box keypoints, projection."""

import itertools

import numpy as np
import pytest
import torch
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from posehead import geometry as G

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False, width=64)


def random_rotations(n: int, seed: int) -> torch.Tensor:
    return torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())


def random_K(n: int, gen: torch.Generator) -> torch.Tensor:
    K = torch.zeros(n, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = 400 + 400 * torch.rand(n, generator=gen, dtype=torch.float64)
    K[:, 1, 1] = 400 + 400 * torch.rand(n, generator=gen, dtype=torch.float64)
    K[:, 0, 1] = torch.randn(n, generator=gen, dtype=torch.float64)  # small skew
    K[:, 0, 2] = 300 + 50 * torch.rand(n, generator=gen, dtype=torch.float64)
    K[:, 1, 2] = 200 + 50 * torch.rand(n, generator=gen, dtype=torch.float64)
    K[:, 2, 2] = 1
    return K


# --------------------------------------------------------------------------- rotations


@given(st.lists(finite, min_size=6, max_size=6))
def test_rot6d_gives_a_rotation_and_round_trips(v):
    x = torch.tensor(v, dtype=torch.float64)
    a1, a2 = x[:3], x[3:]
    # outside this domain (|a1| or a2's part orthogonal to a1 below eps) no rotation is defined
    assume(a1.norm() > 1e-3 and a2.norm() > 1e-3 and torch.linalg.cross(a1, a2).norm() > 1e-3 * a1.norm() * a2.norm())
    R = G.rot6d_to_matrix(x)
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-10, rtol=0)
    assert torch.det(R).item() == pytest.approx(1.0, abs=1e-10)
    # first column is the normalised a1; second lies in span(a1, a2)
    torch.testing.assert_close(R[:, 0], a1 / a1.norm())
    assert torch.dot(torch.linalg.cross(a1, a2), R[:, 1]).abs().item() < 1e-8 * (1 + a1.norm() * a2.norm())
    torch.testing.assert_close(G.rot6d_to_matrix(G.matrix_to_rot6d(R)), R, atol=1e-12, rtol=0)


@given(st.integers(0, 2**31 - 1))
def test_matrix_to_rot6d_round_trip_on_random_rotations(seed):
    R = random_rotations(8, seed).reshape(2, 4, 3, 3)  # leading dims
    six = G.matrix_to_rot6d(R)
    assert six.shape == (2, 4, 6)
    torch.testing.assert_close(G.rot6d_to_matrix(six), R, atol=1e-12, rtol=0)


def test_rot6d_gradients_are_finite():
    x = torch.randn(16, 6, dtype=torch.float64, requires_grad=True)
    G.rot6d_to_matrix(x).sum().backward()
    assert torch.isfinite(x.grad).all()
    assert torch.autograd.gradcheck(G.rot6d_to_matrix, (torch.randn(3, 6, dtype=torch.float64, requires_grad=True),))


def test_transform_points_matches_matrix_product():
    R = random_rotations(5, 1)
    t = torch.randn(5, 3, dtype=torch.float64)
    p = torch.randn(5, 7, 3, dtype=torch.float64)
    expect = torch.einsum("bij,bpj->bpi", R, p) + t[:, None]
    torch.testing.assert_close(G.transform_points(p, R, t), expect)
    # shared points broadcast over a batch of poses
    torch.testing.assert_close(G.transform_points(p[0], R, t), torch.einsum("bij,pj->bpi", R, p[0]) + t[:, None])


# --------------------------------------------------------------------------- boxes


def random_boxes_cxcywh(*shape: int, gen: torch.Generator) -> torch.Tensor:
    c = torch.rand(*shape, 2, generator=gen, dtype=torch.float64)
    wh = 0.05 + 0.5 * torch.rand(*shape, 2, generator=gen, dtype=torch.float64)
    return torch.cat((c, wh), -1)


def test_box_conversion_round_trip():
    gen = torch.Generator().manual_seed(0)
    b = random_boxes_cxcywh(3, 5, gen=gen)
    xyxy = G.box_cxcywh_to_xyxy(b)
    assert (xyxy[..., 2:] > xyxy[..., :2]).all()
    torch.testing.assert_close(G.box_xyxy_to_cxcywh(xyxy), b)


def test_giou_properties():
    gen = torch.Generator().manual_seed(1)
    a = G.box_cxcywh_to_xyxy(random_boxes_cxcywh(6, gen=gen))
    b = G.box_cxcywh_to_xyxy(random_boxes_cxcywh(9, gen=gen))
    g = G.generalized_box_iou(a, b)
    iou, _ = G.box_iou(a, b)
    assert g.shape == (6, 9)
    assert (g <= iou + 1e-12).all() and (g >= -1).all() and (g <= 1).all()
    torch.testing.assert_close(G.generalized_box_iou(b, a), g.T)  # symmetric
    torch.testing.assert_close(torch.diagonal(G.generalized_box_iou(a, a)), torch.ones(6, dtype=torch.float64))
    # elementwise == diagonal of pairwise
    torch.testing.assert_close(
        G.elementwise_generalized_box_iou(a, b[:6]), torch.diagonal(G.generalized_box_iou(a, b[:6]))
    )
    # leading dims: batched == per batch
    A = G.box_cxcywh_to_xyxy(random_boxes_cxcywh(2, 4, gen=gen))
    Bx = G.box_cxcywh_to_xyxy(random_boxes_cxcywh(2, 3, gen=gen))
    batched = G.generalized_box_iou(A, Bx)
    for i in range(2):
        torch.testing.assert_close(batched[i], G.generalized_box_iou(A[i], Bx[i]))


def test_giou_of_distant_boxes_tends_to_minus_one_and_matches_hand_value():
    a = torch.tensor([[0.0, 0.0, 1.0, 1.0]], dtype=torch.float64)
    b = torch.tensor([[1000.0, 1000.0, 1001.0, 1001.0]], dtype=torch.float64)
    assert G.generalized_box_iou(a, b).item() < -0.999
    # two unit squares side by side with a gap of 1: IoU 0, hull 3, union 2 → -1/3
    c = torch.tensor([[2.0, 0.0, 3.0, 1.0]], dtype=torch.float64)
    assert G.generalized_box_iou(a, c).item() == pytest.approx(-1 / 3)
    # half-overlapping: inter 0.5, union 1.5, hull 1.5 → IoU 1/3
    d = torch.tensor([[0.5, 0.0, 1.5, 1.0]], dtype=torch.float64)
    assert G.generalized_box_iou(a, d).item() == pytest.approx(1 / 3)


# --------------------------------------------------------------------------- keypoints


def test_box_keypoints_layout():
    gen = torch.Generator().manual_seed(2)
    lo = -torch.rand(4, 3, generator=gen, dtype=torch.float64)
    hi = torch.rand(4, 3, generator=gen, dtype=torch.float64)
    kp = G.box_keypoints(lo, hi)
    assert kp.shape == (4, 32, 3) and G.NUM_BOX_KEYPOINTS == 32
    corners = kp[:, :8]
    # the 8 corners are exactly the 8 combinations of min/max, in bit order (x: bit 2, y: bit 1, z: bit 0)
    for i, bits in enumerate(itertools.product((0, 1), repeat=3)):
        expect = torch.where(torch.tensor(bits, dtype=torch.bool), hi, lo)
        torch.testing.assert_close(corners[:, i], expect)
    # each edge joins corners differing in exactly one coordinate; all 12 such pairs appear once
    pairs = {frozenset(e) for e in G.BOX_EDGES}
    assert len(pairs) == 12 and all(bin(a ^ b).count("1") == 1 for a, b in G.BOX_EDGES)
    for a_i, p_i, q_i, b_i in G.EDGE_KEYPOINT_INDICES:
        a, p, q, b = kp[:, a_i], kp[:, p_i], kp[:, q_i], kp[:, b_i]
        torch.testing.assert_close(p, a + (b - a) / 3)
        torch.testing.assert_close(q, a + 2 * (b - a) / 3)
    # all 32 keypoints are distinct
    assert torch.cdist(kp, kp).add(torch.eye(32, dtype=torch.float64) * 10).amin() > 1e-6
    # from-corners on projected corners == corners-first only for the corners themselves
    torch.testing.assert_close(G.box_keypoints_from_corners(corners), kp)


def test_cross_ratio_of_thirds_is_four_thirds_in_3d_and_after_projection():
    line = torch.tensor([0.0, 1 / 3, 2 / 3, 1.0], dtype=torch.float64)[:, None] * torch.tensor(
        [[1.0, 2.0]], dtype=torch.float64
    )
    assert G.cross_ratio(line, eps=0).item() == pytest.approx(4 / 3, rel=1e-12)
    assert G.CROSS_RATIO_TARGET == pytest.approx(4 / 3)
    gen = torch.Generator().manual_seed(3)
    lo = -0.05 - 0.1 * torch.rand(6, 3, generator=gen, dtype=torch.float64)
    hi = 0.05 + 0.1 * torch.rand(6, 3, generator=gen, dtype=torch.float64)
    kp = G.box_keypoints(lo, hi)
    R, t = (
        random_rotations(6, 4),
        torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        + 0.1 * torch.randn(6, 3, generator=gen, dtype=torch.float64),
    )
    uv = G.project(G.transform_points(kp, R, t), random_K(6, gen))  # [6, 32, 2]
    normalised = uv / torch.tensor([640.0, 480.0], dtype=torch.float64)  # anisotropic scaling
    edges = torch.tensor(G.EDGE_KEYPOINT_INDICES)
    for pts in (kp, uv, normalised):
        cr = G.cross_ratio(pts[:, edges], eps=0)  # [6, 12]
        torch.testing.assert_close(cr, torch.full_like(cr, 4 / 3), rtol=1e-9, atol=0)
    # an uneven spacing is detected
    uneven = torch.tensor([0.0, 0.2, 0.7, 1.0], dtype=torch.float64)[:, None]
    assert abs(G.cross_ratio(uneven).item() - 4 / 3) > 0.1


def test_cross_ratio_gradient_finite_when_points_coincide():
    p = torch.zeros(2, 4, 2, requires_grad=True)
    G.cross_ratio(p).sum().backward()
    assert torch.isfinite(p.grad).all()


# --------------------------------------------------------------------------- camera


def test_project_backproject_round_trip():
    gen = torch.Generator().manual_seed(5)
    K = random_K(7, gen)
    X = torch.randn(7, 3, dtype=torch.float64, generator=gen) * 0.3
    X[:, 2] = 0.5 + 1.5 * torch.rand(7, generator=gen, dtype=torch.float64)
    uv = G.project(X[:, None], K)[:, 0]  # [7, 2]
    # against the explicit pinhole formula
    hom = torch.einsum("bij,bj->bi", K, X)
    torch.testing.assert_close(uv, hom[:, :2] / hom[:, 2:])
    torch.testing.assert_close(G.backproject(uv, X[:, 2], K), X)
    # and the other way round: pixels → 3D → pixels
    uv2 = torch.rand(7, 2, generator=gen, dtype=torch.float64) * 600
    z = 0.3 + torch.rand(7, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(G.project(G.backproject(uv2, z, K)[:, None], K)[:, 0], uv2)


@pytest.mark.parametrize(
    "fn,args",
    [
        (G.rot6d_to_matrix, (torch.zeros(3, 5),)),
        (G.matrix_to_rot6d, (torch.zeros(3, 3, 2),)),
        (G.box_cxcywh_to_xyxy, (torch.zeros(2, 3),)),
        (G.project, (torch.zeros(4, 2), torch.eye(3))),
        (G.backproject, (torch.zeros(4, 2), torch.ones(5), torch.eye(3))),
        (G.cross_ratio, (torch.zeros(3, 2),)),
        (G.box_keypoints_from_corners, (torch.zeros(7, 3),)),
    ],
)
def test_bad_shapes_raise_value_error_naming_the_expected_shape(fn, args):
    with pytest.raises(ValueError, match=r"shape"):
        fn(*args)


def test_float32_inputs_work():
    R = G.rot6d_to_matrix(torch.randn(4, 6))
    assert R.dtype == torch.float32 and np.isfinite(R.numpy()).all()
