"""posehead.matcher.HungarianMatcher against brute force, batching and edge cases."""

import itertools

import pytest
import torch

from posehead.geometry import box_cxcywh_to_xyxy, generalized_box_iou
from posehead.matcher import HungarianMatcher


def random_problem(B, N, C, sizes, seed):
    gen = torch.Generator().manual_seed(seed)
    outputs = {
        "pred_logits": torch.randn(B, N, C + 1, generator=gen),
        "pred_boxes": torch.cat(
            (torch.rand(B, N, 2, generator=gen), 0.05 + 0.4 * torch.rand(B, N, 2, generator=gen)), -1
        ),
    }
    targets = []
    for n in sizes:
        boxes = torch.cat((torch.rand(n, 2, generator=gen), 0.05 + 0.4 * torch.rand(n, 2, generator=gen)), -1)
        targets.append({"labels": torch.randint(0, C, (n,), generator=gen), "boxes": boxes})
    return outputs, targets


def cost_matrix(logits, boxes, t, w=(1.0, 5.0, 2.0)):
    """The DETR cost for one image, written out element by element."""
    prob = logits.softmax(-1)
    N, n = len(boxes), len(t["labels"])
    C = torch.zeros(N, n, dtype=torch.float64)
    for i in range(N):
        for j in range(n):
            giou = generalized_box_iou(box_cxcywh_to_xyxy(boxes[i : i + 1]), box_cxcywh_to_xyxy(t["boxes"][j : j + 1]))[
                0, 0
            ]
            C[i, j] = -w[0] * prob[i, t["labels"][j]] + w[1] * (boxes[i] - t["boxes"][j]).abs().sum() - w[2] * giou
    return C


def brute_force(C):
    """Minimum total cost over all injective maps target → prediction."""
    N, n = C.shape
    best = None
    for perm in itertools.permutations(range(N), n):
        cost = sum(C[perm[j], j].item() for j in range(n))
        if best is None or cost < best - 1e-9:
            best = cost
    return best


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("N,n", [(3, 3), (5, 3), (6, 1), (4, 4)])
def test_matches_brute_force_optimum(seed, N, n):
    outputs, targets = random_problem(1, N, 4, [n], seed)
    ((i, j),) = HungarianMatcher()(outputs, targets)
    assert i.dtype == j.dtype == torch.int64 and len(i) == len(j) == n
    assert len(set(i.tolist())) == n and sorted(j.tolist()) == list(range(n))
    assert bool((i[1:] > i[:-1]).all())  # prediction indices come sorted, as documented
    C = cost_matrix(outputs["pred_logits"][0], outputs["pred_boxes"][0], targets[0])
    assert C[i, j].sum().item() == pytest.approx(brute_force(C), abs=1e-5)


def test_weights_change_the_cost_as_documented():
    outputs, targets = random_problem(1, 5, 3, [4], 11)
    for w in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (2.0, 3.0, 0.5)]:
        ((i, j),) = HungarianMatcher(*w)(outputs, targets)
        C = cost_matrix(outputs["pred_logits"][0], outputs["pred_boxes"][0], targets[0], w)
        assert C[i, j].sum().item() == pytest.approx(brute_force(C), abs=1e-5)


def test_single_and_batched_matching_agree():
    sizes = [3, 0, 5, 1]
    outputs, targets = random_problem(4, 7, 5, sizes, 3)
    matcher = HungarianMatcher()
    batched = matcher(outputs, targets)
    for b in range(4):
        single = matcher({k: v[b : b + 1] for k, v in outputs.items()}, [targets[b]])[0]
        assert torch.equal(single[0], batched[b][0]) and torch.equal(single[1], batched[b][1])
        assert sorted(batched[b][1].tolist()) == list(range(sizes[b]))  # its own targets, no padded column


def test_empty_targets():
    outputs, targets = random_problem(3, 6, 4, [0, 0, 0], 0)
    result = HungarianMatcher()(outputs, targets)
    assert len(result) == 3
    for i, j in result:
        assert i.shape == j.shape == (0,) and i.dtype == torch.int64


def test_more_targets_than_predictions_matches_every_prediction():
    outputs, targets = random_problem(1, 3, 4, [5], 7)
    ((i, j),) = HungarianMatcher()(outputs, targets)
    assert sorted(i.tolist()) == [0, 1, 2] and len(set(j.tolist())) == 3


def test_perfect_predictions_are_matched_to_their_targets():
    gen = torch.Generator().manual_seed(5)
    outputs, targets = random_problem(1, 8, 6, [5], 5)
    perm = torch.randperm(8, generator=gen)[:5]  # predictions perm[j] are exactly target j
    outputs["pred_boxes"][0, perm] = targets[0]["boxes"]
    outputs["pred_logits"][0, perm] = -10.0
    outputs["pred_logits"][0, perm, targets[0]["labels"]] = 10.0
    ((i, j),) = HungarianMatcher()(outputs, targets)
    assert torch.equal(perm[j], i)


def test_no_gradient_is_recorded():
    outputs, targets = random_problem(2, 4, 3, [2, 2], 1)
    outputs = {k: v.requires_grad_() for k, v in outputs.items()}
    HungarianMatcher()(outputs, targets)  # must not raise nor build a graph
    assert all(v.grad is None for v in outputs.values())


def test_bad_inputs_raise_value_error():
    outputs, targets = random_problem(2, 4, 3, [2, 2], 1)
    m = HungarianMatcher()
    with pytest.raises(ValueError, match="one target dict per image"):
        m(outputs, targets[:1])
    with pytest.raises(ValueError, match="pred_boxes"):
        m({"pred_logits": outputs["pred_logits"], "pred_boxes": outputs["pred_boxes"][:, :3]}, targets)
    with pytest.raises(ValueError, match="missing"):
        m(outputs, [{"labels": t["labels"]} for t in targets])
    with pytest.raises(ValueError, match=r"boxes.*\(n_i, 4\)"):
        m(outputs, [{"labels": t["labels"], "boxes": t["boxes"][:, :3]} for t in targets])
    with pytest.raises(ValueError, match="non-zero"):
        HungarianMatcher(0, 0, 0)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "2", [1.0], True, None])
def test_a_cost_that_is_not_a_finite_number_at_least_zero_is_named(bad):
    # a string used to fail deep in the cost matrix, NaN in scipy's assignment ("matrix contains
    # invalid numeric entries"), and a negative cost was accepted (it inverts the matching)
    for name in ("cost_class", "cost_bbox", "cost_giou"):
        with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0"):
            HungarianMatcher(**{name: bad})
