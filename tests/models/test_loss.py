"""Tests for detr3d.models.loss: the focal loss, the criterion's normalisation, NaN handling and that it trains."""

from __future__ import annotations

import math

import pytest
import torch

from detr3d.boxes import encode_boxes
from detr3d.models.loss import SetCriterion, sigmoid_focal_loss
from detr3d.models.matcher import HungarianMatcher


def _targets(gen: torch.Generator, sizes: list[int]) -> list[dict[str, torch.Tensor]]:
    out = []
    for m in sizes:
        boxes = torch.cat(
            [
                torch.rand(m, 3, generator=gen) * 40 - 20,
                torch.rand(m, 3, generator=gen) * 3 + 0.5,
                torch.rand(m, 1, generator=gen) * 6 - 3,
                torch.randn(m, 2, generator=gen),
            ],
            dim=1,
        )
        out.append({"gt_boxes": boxes, "gt_labels": torch.randint(0, 10, (m,), generator=gen)})
    return out


def _outputs(gen: torch.Generator, layers: int, b: int, q: int, requires_grad: bool = False):
    outs = []
    for _ in range(layers):
        cls_logits = torch.randn(b, q, 10, generator=gen).requires_grad_(requires_grad)
        box_code = torch.randn(b, q, 10, generator=gen).requires_grad_(requires_grad)
        outs.append({"cls_logits": cls_logits, "box_code": box_code})
    return outs


def test_focal_loss_matches_elementwise_formula():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(50, generator=gen, dtype=torch.float64) * 3
    targets = (torch.rand(50, generator=gen) < 0.3).double()
    got = sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=2.0)
    for x, t, loss in zip(logits.tolist(), targets.tolist(), got.tolist(), strict=True):
        p = 1 / (1 + math.exp(-x))
        expected = -0.25 * (1 - p) ** 2 * math.log(p) if t == 1 else -0.75 * p**2 * math.log(1 - p)
        assert loss == pytest.approx(expected, rel=1e-9)


def test_keys_and_total():
    gen = torch.Generator().manual_seed(1)
    losses = SetCriterion()(_outputs(gen, 3, 2, 8), _targets(gen, [3, 2]))
    assert set(losses) == {"loss", *(f"loss_{k}.{i}" for k in ("cls", "bbox") for i in range(3))}
    parts = sum(v for k, v in losses.items() if k != "loss")
    assert torch.allclose(losses["loss"], parts)
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())


def test_single_layer_against_direct_computation():
    gen = torch.Generator().manual_seed(2)
    outputs = _outputs(gen, 1, 2, 6)
    targets = _targets(gen, [2, 3])
    losses = SetCriterion()(outputs, targets)
    cls_logits, box_code = outputs[0]["cls_logits"], outputs[0]["box_code"]
    matcher = HungarianMatcher()
    code_weights = torch.tensor([1.0] * 8 + [0.2, 0.2])
    focal, l1 = 0.0, 0.0
    for b, t in enumerate(targets):
        gt_code = encode_boxes(t["gt_boxes"])
        pred_idx, gt_idx = matcher.match(cls_logits[b], box_code[b], t["gt_labels"], gt_code)
        onehot = torch.zeros(6, 10)
        onehot[pred_idx, t["gt_labels"][gt_idx]] = 1
        focal += sigmoid_focal_loss(cls_logits[b], onehot).sum()
        l1 += ((box_code[b, pred_idx] - gt_code[gt_idx]).abs() * code_weights).sum()
    assert torch.allclose(losses["loss_cls.0"], 2.0 * focal / 5)
    assert torch.allclose(losses["loss_bbox.0"], 0.25 * l1 / 5)


def test_num_boxes_reduce_divides_both_losses():
    gen = torch.Generator().manual_seed(3)
    outputs, targets = _outputs(gen, 2, 1, 5), _targets(gen, [2])
    plain = SetCriterion()(outputs, targets)
    seen = []

    def fake_all_reduce_mean(num: torch.Tensor) -> torch.Tensor:
        seen.append(float(num))
        return num * 4  # as if the other ranks held more boxes

    reduced = SetCriterion()(outputs, targets, num_boxes_reduce=fake_all_reduce_mean)
    assert seen == [2.0]
    for key in plain:
        assert torch.allclose(reduced[key], plain[key] / 4)


def test_loss_decreases_when_optimising_free_parameters():
    gen = torch.Generator().manual_seed(4)
    targets = _targets(gen, [3])
    outputs = _outputs(gen, 2, 1, 10, requires_grad=True)
    params = [t for out in outputs for t in out.values()]
    optimiser = torch.optim.Adam(params, lr=0.5)
    criterion = SetCriterion()
    history = []
    for _ in range(40):
        loss = criterion(outputs, targets)["loss"]
        history.append(loss.item())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert history[-1] < 0.2 * history[0]


def test_nan_velocity_is_masked_elementwise():
    gen = torch.Generator().manual_seed(5)
    targets = _targets(gen, [2])
    targets[0]["gt_boxes"][0, 7:] = float("nan")
    outputs = _outputs(gen, 1, 1, 4, requires_grad=True)
    losses = SetCriterion()(outputs, targets)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    grad = outputs[0]["box_code"].grad
    assert torch.isfinite(grad).all()
    pred_idx, gt_idx = HungarianMatcher().match(
        outputs[0]["cls_logits"][0],
        outputs[0]["box_code"][0],
        targets[0]["gt_labels"],
        encode_boxes(targets[0]["gt_boxes"]),
    )
    nan_query = int(pred_idx[gt_idx == 0])
    ok_query = int(pred_idx[gt_idx == 1])
    assert (grad[0, nan_query, 8:] == 0).all()
    assert (grad[0, nan_query, :8] != 0).all()  # centre/size/yaw still supervised
    assert (grad[0, ok_query, 8:] != 0).all()


def test_no_ground_truth_gives_only_classification_loss():
    gen = torch.Generator().manual_seed(6)
    outputs = _outputs(gen, 2, 2, 5, requires_grad=True)
    empty = {"gt_boxes": torch.zeros(0, 9), "gt_labels": torch.zeros(0, dtype=torch.int64)}
    losses = SetCriterion()(outputs, [empty, dict(empty)])
    assert losses["loss_bbox.0"] == 0 and losses["loss_bbox.1"] == 0
    # normaliser clamps to 1: the focal loss against all-background targets, summed
    expected = 2.0 * sigmoid_focal_loss(outputs[0]["cls_logits"], torch.zeros(2, 5, 10)).sum()
    assert torch.allclose(losses["loss_cls.0"], expected)
    losses["loss"].backward()
    assert torch.isfinite(outputs[0]["cls_logits"].grad).all()
    assert (outputs[0]["box_code"].grad == 0).all()


def test_mixed_empty_and_full_batch():
    gen = torch.Generator().manual_seed(7)
    targets = _targets(gen, [0, 3])
    losses = SetCriterion()(_outputs(gen, 1, 2, 6), targets)
    assert torch.isfinite(losses["loss"]) and losses["loss_bbox.0"] > 0


def test_criterion_validates():
    gen = torch.Generator().manual_seed(8)
    outputs, targets = _outputs(gen, 1, 1, 4), _targets(gen, [2])
    criterion = SetCriterion()
    with pytest.raises(ValueError, match="targets"):
        criterion(outputs, targets + targets)
    bad = [{"gt_boxes": targets[0]["gt_boxes"].clone(), "gt_labels": targets[0]["gt_labels"]}]
    bad[0]["gt_boxes"][0, 3] = 0.0
    with pytest.raises(ValueError, match=r"gt_boxes"):
        criterion(outputs, bad)
    with pytest.raises(ValueError, match=r"gt_labels"):
        criterion(outputs, [{"gt_boxes": targets[0]["gt_boxes"], "gt_labels": torch.tensor([0, 12])}])
    with pytest.raises(ValueError, match=r"box_code"):
        criterion([{"cls_logits": outputs[0]["cls_logits"], "box_code": torch.zeros(1, 4, 9)}], targets)
    with pytest.raises(ValueError, match="layer_outputs"):
        criterion([], targets)
    with pytest.raises(ValueError, match="code_weights"):
        SetCriterion(code_weights=(1.0,) * 9)
