"""One-to-one assignment of queries to ground-truth boxes (the original HungarianAssigner3D).

Cost = cls_weight * focal cost (mmdet FocalLossCost) + reg_weight * L1 over the first 8 code entries
(mmdet BBoxL1Cost; velocity is left out of the cost, as in the original), solved exactly by
``scipy.optimize.linear_sum_assignment``.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from detr3d.boxes import CODE_DIM

#: Code entries that enter the regression cost: centre, log sizes, sin/cos yaw (not velocity).
REG_COST_DIMS = 8
_EPS = 1e-12


def focal_cost(cls_logits: torch.Tensor, gt_labels: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """mmdet's FocalLossCost without weight: logits ``(Q, C)``, labels ``(M,)`` -> cost ``(Q, M)``.

    The cost of giving query q the label c is the focal loss of calling it positive minus that of calling it
    negative, so that only the difference to the background assumption counts.
    """
    p = cls_logits.sigmoid()
    neg = -(1 - p + _EPS).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + _EPS).log() * alpha * (1 - p).pow(gamma)
    return pos[:, gt_labels] - neg[:, gt_labels]


class HungarianMatcher:
    """Hungarian matching of predictions to ground truth, one batch element at a time."""

    def __init__(
        self, cls_weight: float = 2.0, reg_weight: float = 0.25, alpha: float = 0.25, gamma: float = 2.0
    ) -> None:
        self.cls_weight = cls_weight
        self.reg_weight = reg_weight
        self.alpha = alpha
        self.gamma = gamma

    def cost(
        self, cls_logits: torch.Tensor, box_code: torch.Tensor, gt_labels: torch.Tensor, gt_code: torch.Tensor
    ) -> torch.Tensor:
        """The assignment cost ``(Q, M)``; inputs as in `match`, no validation."""
        cls_cost = focal_cost(cls_logits, gt_labels, self.alpha, self.gamma)
        reg_cost = torch.cdist(box_code[:, :REG_COST_DIMS], gt_code[:, :REG_COST_DIMS], p=1)
        return self.cls_weight * cls_cost + self.reg_weight * reg_cost

    @torch.no_grad()
    def match(
        self,
        cls_logits: torch.Tensor,
        box_code: torch.Tensor,
        gt_labels: torch.Tensor,
        gt_code: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Assign queries to ground truth; returns ``(pred_idx (K,), gt_idx (K,))`` int64, K = min(Q, M).

        cls_logits ``(Q, C)``, box_code ``(Q, 10)``, gt_labels ``(M,)`` in [0, C), gt_code ``(M, 10)`` (the
        encoded ground truth; entries 8-9, the velocity, may be NaN and are not used). Non-finite entries among
        gt_code's first 8 raise ValueError (a box with a non-positive size); so do non-finite costs, which can
        only come from non-finite predictions. Pairs are sorted by pred_idx.
        """
        _check_inputs(cls_logits, box_code, gt_labels, gt_code)
        device = cls_logits.device
        num_queries, num_gt = cls_logits.shape[0], gt_labels.shape[0]
        if num_queries == 0 or num_gt == 0:
            empty = torch.zeros(0, dtype=torch.int64, device=device)
            return empty, empty.clone()
        dtype = torch.promote_types(cls_logits.dtype, torch.float32)  # half precision is too coarse here
        cost = self.cost(cls_logits.to(dtype), box_code.to(dtype), gt_labels, gt_code.to(dtype))
        cost_np = cost.cpu().numpy().astype(np.float64)
        if not np.isfinite(cost_np).all():
            raise ValueError("cls_logits, box_code: non-finite predictions give a non-finite matching cost")
        rows, cols = linear_sum_assignment(cost_np)
        return (
            torch.as_tensor(rows, dtype=torch.int64, device=device),
            torch.as_tensor(cols, dtype=torch.int64, device=device),
        )


def _check_inputs(
    cls_logits: torch.Tensor, box_code: torch.Tensor, gt_labels: torch.Tensor, gt_code: torch.Tensor
) -> None:
    if cls_logits.dim() != 2:
        raise ValueError(f"cls_logits: expected (Q, C), got shape {tuple(cls_logits.shape)}")
    num_queries, num_classes = cls_logits.shape
    if box_code.shape != (num_queries, CODE_DIM):
        raise ValueError(f"box_code: expected ({num_queries}, {CODE_DIM}), got shape {tuple(box_code.shape)}")
    if gt_labels.dim() != 1 or gt_labels.dtype.is_floating_point:
        raise ValueError(
            f"gt_labels: expected an integer (M,) tensor, got {gt_labels.dtype} {tuple(gt_labels.shape)}"
        )
    num_gt = gt_labels.shape[0]
    if gt_code.shape != (num_gt, CODE_DIM):
        raise ValueError(f"gt_code: expected ({num_gt}, {CODE_DIM}), got shape {tuple(gt_code.shape)}")
    if num_gt == 0:
        return
    if int(gt_labels.min()) < 0 or int(gt_labels.max()) >= num_classes:
        raise ValueError(f"gt_labels: expected indices in [0, {num_classes}), got {gt_labels.tolist()}")
    if not torch.isfinite(gt_code[:, :REG_COST_DIMS]).all():
        raise ValueError("gt_code: non-finite entries among the first 8 (centre, log size, sin/cos yaw)")
