"""One optimiser step: forward (optionally under bfloat16 autocast), the losses, the non-finite checks,
backward, clipping, the update."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from detr3d.config import PRECISIONS
from detr3d.models.dense_head import DenseCriterion
from detr3d.models.loss import SetCriterion
from detr3d.training import distributed

__all__ = ["Criteria", "NonFiniteLossError", "StepResult", "forward", "losses_of", "train_step"]


class NonFiniteLossError(FloatingPointError):
    """Training met a NaN/inf loss or gradient norm; the last good checkpoint was left in place."""


@dataclass
class Criteria:
    """The losses of a training step: the set loss of every decoder layer, plus ``dense_weight`` times the
    dense head's loss when the model has one."""

    set_loss: SetCriterion
    dense_loss: DenseCriterion
    dense_weight: float


@dataclass
class StepResult:
    losses: dict[str, torch.Tensor]
    loss: float
    grad_norm: float
    lr: float
    num_layers: int


def forward(model: nn.Module, batch: Mapping[str, Any], precision: str) -> list[dict[str, torch.Tensor]]:
    """The model's per-layer outputs for a batch; with ``precision="bfloat16"`` under autocast, returned in
    float32 so that matching and losses run in float32."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {PRECISIONS}, got {precision!r}")
    with torch.autocast(batch["images"].device.type, dtype=torch.bfloat16, enabled=precision == "bfloat16"):
        outputs = model(batch["images"], batch["lidar2img"], batch["image_size"])
    if precision != "float32":
        outputs = [{k: v.float() for k, v in o.items()} for o in outputs]
    return outputs


def losses_of(
    outputs: list[dict[str, torch.Tensor]],
    batch: Mapping[str, Any],
    criteria: Criteria,
    num_reduce: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """The set loss of every layer, plus the dense head's loss when the model has one; total in "loss"."""
    targets = [
        {"gt_boxes": b, "gt_labels": lab}
        for b, lab in zip(batch["gt_boxes"], batch["gt_labels"], strict=True)
    ]
    losses = criteria.set_loss(outputs, targets, num_boxes_reduce=num_reduce)
    if "dense_logits" in outputs[-1]:
        losses["loss_dense"] = criteria.dense_loss(
            outputs[-1]["dense_logits"],
            batch["gt_boxes"],
            batch["gt_labels"],
            batch["lidar2img"],
            batch["image_size"],
            num_reduce,
        )
        losses["loss"] = losses["loss"] + criteria.dense_weight * losses["loss_dense"]
    return losses


def _nan_message(what: str, value: float, step: int, where: Any, path: Path, saved: int | None) -> str:
    """The error text: what went non-finite, where, and which checkpoint is left."""
    bad = (
        list(where)
        if isinstance(where, list)
        else [k for k, v in where.items() if not math.isfinite(float(v.detach()))]
    )
    if saved is not None:
        kept = f"the last good checkpoint {str(path)!r} (step {saved}) was kept"
    else:
        kept = "no checkpoint had been written yet"
    detail = f" in {', '.join(bad[:6])}" if bad else ""
    return (
        f"training stopped: non-finite {what} ({value}) at step {step}{detail}; {kept}. "
        "Lower the learning rate or check the data."
    )


def train_step(
    model: nn.Module,
    batch: Mapping[str, Any],
    criteria: Criteria,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    *,
    precision: str,
    grad_clip: float,
    step: int,
    checkpoint_path: Path,
    last_saved: int | None,
) -> StepResult:
    """Forward, losses, backward, clip, update. Raises `NonFiniteLossError` (on every rank at once, so
    none is left waiting in a collective) before any parameter changes when an output, the loss or the
    gradient norm is not finite."""
    ctx = distributed.context()
    num_reduce = distributed.all_reduce_mean if ctx.enabled else None
    outputs = forward(model, batch, precision)
    bad = [
        f"{key}.{i}"
        for i, o in enumerate(outputs)
        for key in ("cls_logits", "box_code")
        if not bool(torch.isfinite(o[key].detach()).all())
    ]
    losses, loss_value = {}, math.nan
    # Outputs are checked first: the Hungarian matcher would fail on NaN costs less clearly.
    if not bad:
        losses = losses_of(outputs, batch, criteria, num_reduce)
        loss_value = float(losses["loss"].detach())
    if distributed.all_reduce_max(bool(bad) or not math.isfinite(loss_value)):
        if bad:
            what, detail = "model output", bad
        elif not math.isfinite(loss_value):
            what, detail = "loss", losses
        else:
            what, detail = "loss of another rank", []
        raise NonFiniteLossError(_nan_message(what, loss_value, step, detail, checkpoint_path, last_saved))
    params = [p for group in optimizer.param_groups for p in group["params"]]
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, grad_clip))
    if not math.isfinite(grad_norm):
        raise NonFiniteLossError(
            _nan_message("gradient norm", grad_norm, step, losses, checkpoint_path, last_saved)
        )
    lr = optimizer.param_groups[0]["lr"]
    optimizer.step()
    scheduler.step()
    return StepResult(losses, loss_value, grad_norm, lr, len(outputs))
