"""Tests for detr3d.models.matcher: the cost against mmdet's formulas and the assignment against brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from detr3d.models.matcher import HungarianMatcher


def _case(seed: int, q: int, m: int, c: int = 10):
    gen = torch.Generator().manual_seed(seed)
    cls_logits = torch.randn(q, c, generator=gen, dtype=torch.float64) * 2
    box_code = torch.randn(q, 10, generator=gen, dtype=torch.float64)
    gt_labels = torch.randint(0, c, (m,), generator=gen)
    gt_code = torch.randn(m, 10, generator=gen, dtype=torch.float64)
    return cls_logits, box_code, gt_labels, gt_code


def _elementwise_cost(cls_logits, box_code, gt_labels, gt_code, alpha=0.25, gamma=2.0, wc=2.0, wr=0.25):
    """The mmdet FocalLossCost + BBoxL1Cost, one (query, gt) pair at a time."""
    q, m = cls_logits.shape[0], gt_labels.shape[0]
    cost = np.zeros((q, m))
    for i in range(q):
        for j in range(m):
            p = 1 / (1 + math.exp(-float(cls_logits[i, gt_labels[j]])))
            neg = -math.log(1 - p + 1e-12) * (1 - alpha) * p**gamma
            pos = -math.log(p + 1e-12) * alpha * (1 - p) ** gamma
            l1 = float((box_code[i, :8] - gt_code[j, :8]).abs().sum())
            cost[i, j] = wc * (pos - neg) + wr * l1
    return cost


def test_cost_matches_elementwise_formula():
    args = _case(0, 5, 3)
    np.testing.assert_allclose(HungarianMatcher().cost(*args).numpy(), _elementwise_cost(*args), rtol=1e-10)


@pytest.mark.parametrize(("q", "m"), [(1, 1), (3, 2), (4, 4), (6, 4), (5, 1), (6, 3), (3, 4), (2, 4)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_match_is_optimal_against_brute_force(q, m, seed):
    args = _case(100 * seed + 10 * q + m, q, m)
    cost = _elementwise_cost(*args)
    pred_idx, gt_idx = HungarianMatcher().match(*args)
    k = min(q, m)
    assert pred_idx.dtype == gt_idx.dtype == torch.int64
    assert len(pred_idx) == len(gt_idx) == k
    assert len(set(pred_idx.tolist())) == k and len(set(gt_idx.tolist())) == k
    got = cost[pred_idx.numpy(), gt_idx.numpy()].sum()
    if q >= m:
        best = min(cost[list(perm), range(m)].sum() for perm in itertools.permutations(range(q), m))
    else:
        best = min(cost[range(q), list(perm)].sum() for perm in itertools.permutations(range(m), q))
    assert got == pytest.approx(best, rel=1e-9, abs=1e-9)


def test_custom_weights_change_the_assignment_cost():
    args = _case(7, 4, 3)
    matcher = HungarianMatcher(cls_weight=1.0, reg_weight=2.0, alpha=0.5, gamma=1.0)
    expected = _elementwise_cost(*args, alpha=0.5, gamma=1.0, wc=1.0, wr=2.0)
    np.testing.assert_allclose(matcher.cost(*args).numpy(), expected, rtol=1e-10)


def test_nan_velocity_does_not_poison_the_cost():
    cls_logits, box_code, gt_labels, gt_code = _case(3, 6, 3)
    clean = HungarianMatcher().match(cls_logits, box_code, gt_labels, gt_code)
    gt_code[:, 8:] = float("nan")
    nan_vel = HungarianMatcher().match(cls_logits, box_code, gt_labels, gt_code)
    assert all(torch.equal(a, b) for a, b in zip(clean, nan_vel, strict=True))


def test_no_ground_truth_gives_empty_results():
    cls_logits, box_code, _, _ = _case(4, 6, 0)
    pred_idx, gt_idx = HungarianMatcher().match(
        cls_logits, box_code, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 10)
    )
    assert pred_idx.shape == gt_idx.shape == (0,)
    assert pred_idx.dtype == gt_idx.dtype == torch.int64


def test_match_runs_without_grad():
    cls_logits, box_code, gt_labels, gt_code = _case(5, 4, 2)
    cls_logits.requires_grad_(True)
    pred_idx, _ = HungarianMatcher().match(cls_logits, box_code, gt_labels, gt_code)
    assert not pred_idx.requires_grad


def test_match_validates():
    cls_logits, box_code, gt_labels, gt_code = _case(6, 4, 2)
    matcher = HungarianMatcher()
    bad = gt_code.clone()
    bad[0, 2] = -float("inf")  # log of a zero size
    with pytest.raises(ValueError, match="gt_code"):
        matcher.match(cls_logits, box_code, gt_labels, bad)
    with pytest.raises(ValueError, match="gt_labels"):
        matcher.match(cls_logits, box_code, torch.tensor([0, 10]), gt_code)
    with pytest.raises(ValueError, match="box_code"):
        matcher.match(cls_logits, box_code[:3], gt_labels, gt_code)
    with pytest.raises(ValueError, match="gt_code"):
        matcher.match(cls_logits, box_code, gt_labels, gt_code[:, :9])
    nan_pred = box_code.clone()
    nan_pred[1, 0] = float("nan")
    with pytest.raises(ValueError, match="box_code"):
        matcher.match(cls_logits, nan_pred, gt_labels, gt_code)
