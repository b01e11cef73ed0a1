"""Fitting the schedule to a time budget: the step time measured before training and while it runs."""

from __future__ import annotations

import copy
import time
from typing import Any

import numpy as np
import torch
from torch import nn

from detr3d.config import TrainConfig
from detr3d.datasets.sample import collate, to_device
from detr3d.datasets.transforms import TrainAugmentation
from detr3d.models.dense_head import DenseCriterion
from detr3d.models.loss import SetCriterion
from detr3d.training import distributed
from detr3d.training.optim import build_optimizer
from detr3d.training.step import Criteria, forward, losses_of

__all__ = ["fitted_total_steps", "seconds_per_step"]


def seconds_per_step(
    model: nn.Module,
    dataset: Any,
    batch_size: int = 1,
    steps: int = 3,
    precision: str = "float32",
    augmentation: TrainAugmentation | None = None,
) -> float:
    """Estimated wall time of one training step: the median of ``steps`` whole steps (loading the batch,
    augmentation, forward in ``precision``, losses, backward, clipping, an AdamW step) on a copy of the
    model, after one warm-up step."""
    probe = copy.deepcopy(model).train()
    criteria = Criteria(SetCriterion(), DenseCriterion(), 1.0)
    optimizer = build_optimizer(probe, TrainConfig())
    augment = augmentation or TrainAugmentation.default(False, False)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    device = params[0].device
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        batch = collate([dataset[(i * batch_size + j) % len(dataset)] for j in range(batch_size)])
        batch = to_device(augment(batch, torch.Generator().manual_seed(i)), device)
        losses = losses_of(forward(probe, batch, precision), batch, criteria)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 35.0)
        optimizer.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def fitted_total_steps(step: int, session_steps: int, session_s: float, budget_s: float) -> int:
    """The schedule length that ends with the budget at the measured mean step time; the same on all ranks
    (the slowest rank's time decides: every rank waits for it in the gradient all-reduce anyway)."""
    per_step = distributed.all_reduce_max(session_s / session_steps)
    return max(step + 1, step + int(max(budget_s - session_s, 0.0) / per_step))
