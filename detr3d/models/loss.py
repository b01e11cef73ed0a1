"""The set criterion of the original DETR3D head: per decoder layer, Hungarian matching, then sigmoid focal
classification loss over all queries and weighted L1 on the matched box codes; every layer counts.

Differences from the original, on purpose:
- Non-finite target entries (NaN velocity) are masked out of the L1 elementwise; the original drops the whole
  box from the L1, we keep its centre/size/yaw supervision.
- No ``nan_to_num`` on the losses: a NaN here is a bug or a divergence and should be seen.
- The GIoU term of the original config has weight 0 and is left out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from detr3d.boxes import BOX_DIM, CODE_DIM, encode_boxes
from detr3d.models.matcher import HungarianMatcher


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    """Elementwise sigmoid focal loss (mmdet's py_sigmoid_focal_loss, no reduction), any shape.

    ``targets`` in {0, 1} (float) of the same shape as ``logits``; positives weigh ``alpha (1 - p)^gamma``,
    negatives ``(1 - alpha) p^gamma``, times the binary cross-entropy.
    """
    p = logits.sigmoid()
    pt = (1 - p) * targets + p * (1 - targets)
    weight = (alpha * targets + (1 - alpha) * (1 - targets)) * pt.pow(gamma)
    return F.binary_cross_entropy_with_logits(logits, targets, reduction="none") * weight


class SetCriterion(nn.Module):
    """DETR3D training loss over the outputs of every decoder layer."""

    def __init__(
        self,
        num_classes: int = 10,
        matcher: HungarianMatcher | None = None,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        cls_weight: float = 2.0,
        l1_weight: float = 0.25,
        code_weights: Sequence[float] = (1, 1, 1, 1, 1, 1, 1, 1, 0.2, 0.2),
    ) -> None:
        super().__init__()
        if len(code_weights) != CODE_DIM:
            raise ValueError(f"code_weights: expected {CODE_DIM} numbers, got {len(code_weights)}")
        self.num_classes = num_classes
        self.matcher = matcher if matcher is not None else HungarianMatcher()
        self.focal_alpha = focal_alpha
        self.focal_gamma = focal_gamma
        self.cls_weight = cls_weight
        self.l1_weight = l1_weight
        self.register_buffer(
            "code_weights", torch.tensor(code_weights, dtype=torch.float32), persistent=False
        )

    def forward(
        self,
        layer_outputs: list[dict[str, torch.Tensor]],
        targets: list[dict[str, torch.Tensor]],
        num_boxes_reduce: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Losses ``loss_cls.{i}``, ``loss_bbox.{i}`` per layer i and their sum ``loss``.

        layer_outputs: per decoder layer ``cls_logits (B, Q, C)`` and ``box_code (B, Q, 10)`` (centres in
        metres). targets: per batch element ``gt_boxes (M, 9)`` and ``gt_labels (M,)``. Both losses are divided
        by the number of matched pairs in the batch, sum of min(Q, M) = the number of ground-truth boxes when
        Q >= M, clamped to at least 1 after ``num_boxes_reduce`` (e.g. an all-reduce mean over ranks).
        """
        if not layer_outputs:
            raise ValueError("layer_outputs: expected at least one decoder layer")
        batch, num_queries = _check_outputs(layer_outputs, self.num_classes)
        device = layer_outputs[0]["cls_logits"].device
        gt_labels, gt_codes = _prepare_targets(targets, batch, self.num_classes, device)
        num_boxes = self._num_boxes(gt_labels, num_queries, device, num_boxes_reduce)
        losses: dict[str, torch.Tensor] = {}
        for i, out in enumerate(layer_outputs):
            loss_cls, loss_bbox = self._layer_loss(out["cls_logits"], out["box_code"], gt_labels, gt_codes)
            losses[f"loss_cls.{i}"] = loss_cls / num_boxes
            losses[f"loss_bbox.{i}"] = loss_bbox / num_boxes
        losses["loss"] = torch.stack(list(losses.values())).sum()
        return losses

    @staticmethod
    def _num_boxes(
        gt_labels: list[torch.Tensor],
        num_queries: int,
        device: torch.device,
        reduce: Callable[[torch.Tensor], torch.Tensor] | None,
    ) -> torch.Tensor:
        """The normaliser: matched pairs in the batch, optionally reduced over ranks, at least 1."""
        count = sum(min(num_queries, len(labels)) for labels in gt_labels)
        num = torch.tensor(float(count), device=device)
        if reduce is not None:
            num = reduce(num)
        return num.clamp(min=1.0)

    def _layer_loss(
        self,
        cls_logits: torch.Tensor,
        box_code: torch.Tensor,
        gt_labels: list[torch.Tensor],
        gt_codes: list[torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Un-normalised, weighted (focal sum, L1 sum) of one layer over the batch."""
        cls_targets = torch.zeros_like(cls_logits)
        matched_pred, matched_gt = [], []
        for b, (labels, codes) in enumerate(zip(gt_labels, gt_codes, strict=True)):
            pred_idx, gt_idx = self.matcher.match(cls_logits[b], box_code[b], labels, codes)
            cls_targets[b, pred_idx, labels[gt_idx]] = 1.0
            matched_pred.append(box_code[b, pred_idx])
            matched_gt.append(codes[gt_idx])
        focal = sigmoid_focal_loss(cls_logits, cls_targets, self.focal_alpha, self.focal_gamma).sum()
        l1 = _masked_l1(torch.cat(matched_pred), torch.cat(matched_gt), self.code_weights)
        return self.cls_weight * focal, self.l1_weight * l1


def _masked_l1(pred: torch.Tensor, target: torch.Tensor, code_weights: torch.Tensor) -> torch.Tensor:
    """Sum of ``code_weights * |pred - target|`` over finite target entries; pred, target ``(K, 10)``.

    Non-finite targets are replaced before the subtraction (not after) so no NaN reaches the backward pass.
    """
    finite = torch.isfinite(target)
    safe_target = torch.where(finite, target, torch.zeros_like(target))
    weights = code_weights.to(pred.dtype) * finite.to(pred.dtype)
    return ((pred - safe_target).abs() * weights).sum()


def _check_outputs(layer_outputs: list[dict[str, torch.Tensor]], num_classes: int) -> tuple[int, int]:
    """Check every layer's shapes agree; returns (B, Q)."""
    first = layer_outputs[0]
    if "cls_logits" not in first or "box_code" not in first:
        raise ValueError("layer_outputs: each entry needs 'cls_logits' and 'box_code'")
    batch, num_queries = first["cls_logits"].shape[:2]
    for i, out in enumerate(layer_outputs):
        cls_logits, box_code = out.get("cls_logits"), out.get("box_code")
        if cls_logits is None or cls_logits.shape != (batch, num_queries, num_classes):
            raise ValueError(
                f"layer_outputs[{i}]['cls_logits']: expected ({batch}, {num_queries}, {num_classes}), "
                f"got {None if cls_logits is None else tuple(cls_logits.shape)}"
            )
        if box_code is None or box_code.shape != (batch, num_queries, CODE_DIM):
            raise ValueError(
                f"layer_outputs[{i}]['box_code']: expected ({batch}, {num_queries}, {CODE_DIM}), "
                f"got {None if box_code is None else tuple(box_code.shape)}"
            )
    return batch, num_queries


def _prepare_targets(
    targets: list[dict[str, torch.Tensor]], batch: int, num_classes: int, device: torch.device
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Validate targets and encode their boxes on ``device``; returns per-element labels (M,) and codes (M, 10)."""
    if len(targets) != batch:
        raise ValueError(f"targets: expected {batch} entries (one per batch element), got {len(targets)}")
    labels_out, codes_out = [], []
    for i, t in enumerate(targets):
        boxes = torch.as_tensor(t["gt_boxes"], dtype=torch.float32, device=device)
        labels = torch.as_tensor(t["gt_labels"], device=device)
        if boxes.dim() != 2 or boxes.shape[1] != BOX_DIM:
            raise ValueError(f"targets[{i}]['gt_boxes']: expected (M, {BOX_DIM}), got {tuple(boxes.shape)}")
        if labels.shape != (boxes.shape[0],) or labels.dtype.is_floating_point:
            raise ValueError(
                f"targets[{i}]['gt_labels']: expected integer ({boxes.shape[0]},), "
                f"got {labels.dtype} {tuple(labels.shape)}"
            )
        if len(labels) and (int(labels.min()) < 0 or int(labels.max()) >= num_classes):
            raise ValueError(f"targets[{i}]['gt_labels']: expected indices in [0, {num_classes})")
        if not torch.isfinite(boxes[:, :7]).all() or not (boxes[:, 3:6] > 0).all():
            raise ValueError(f"targets[{i}]['gt_boxes']: centre and yaw must be finite and sizes positive")
        labels_out.append(labels.long())
        codes_out.append(encode_boxes(boxes))
    return labels_out, codes_out
