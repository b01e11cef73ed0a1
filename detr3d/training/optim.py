"""The optimiser and the learning-rate schedule of the original DETR3D config (AdamW, linear warm-up, cosine)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from detr3d.config import TrainConfig

__all__ = ["base_lr", "build_optimizer", "build_scheduler", "lr_at", "restart_schedule_at"]


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters: group "backbone" (``model.backbone``) at ``lr * backbone_lr_mult``,
    group "rest" at ``lr``; weight decay on every parameter, as the original config.

    The fused kernel (one call per parameter instead of about ten elementwise ops): on CPU PyTorch would
    take the per-op loop, measured 2.5x slower for the demo's 214 tensors at 1 thread and 5x at 2 threads
    on a loaded 2-core machine. It rounds differently from the loop (updates differ by ~1e-7 of their
    norm per step, docs/training_speed.md). It reads a gradient in its parameter's memory layout, which
    autograd's gradients always have (a channels-last weight gets a channels-last gradient).
    """
    backbone = getattr(model, "backbone", None)
    backbone_ids = {id(p) for p in backbone.parameters()} if backbone is not None else set()
    params = [p for p in model.parameters() if p.requires_grad]
    rest = [p for p in params if id(p) not in backbone_ids]
    bb = [p for p in params if id(p) in backbone_ids]
    groups = [{"params": rest, "lr": cfg.lr, "name": "rest"}]
    if bb:
        groups.append({"params": bb, "lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"})
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)


def base_lr(group: Mapping[str, Any], cfg: TrainConfig) -> float:
    """The learning rate of an optimiser group of `build_optimizer` before the schedule's factor."""
    return cfg.lr * (cfg.backbone_lr_mult if group.get("name") == "backbone" else 1.0)


def lr_at(step: int, cfg: TrainConfig) -> float:
    """The learning-rate multiplier at ``step`` (0-based; the lr of a group is its base lr times this).

    Cosine annealing from 1 at step 0 to ``min_lr_ratio`` at ``total_steps`` (constant after), multiplied
    during the first ``warmup_steps`` by mmcv's linear warm-up ``1 - (1 - step / warmup) (1 - warmup_ratio)``
    (the original: 500 iterations from 1/3).
    """
    progress = min(max(step, 0), cfg.total_steps) / cfg.total_steps
    factor = cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    if step < cfg.warmup_steps:
        factor *= 1.0 - (1.0 - step / cfg.warmup_steps) * (1.0 - cfg.warmup_ratio)
    return factor


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """``LambdaLR`` with `lr_at` of ``cfg`` (read at each step, so a refitted ``total_steps`` applies);
    step it once per optimiser step."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_at(step, cfg))


def restart_schedule_at(
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LambdaLR,
    step: int,
    cfg: TrainConfig,
) -> None:
    """After loading a checkpoint: put every group on the schedule of *this* ``cfg`` at ``step`` (identical
    to the stored learning rates when the config is unchanged; a resumed run may change lr or length)."""
    scheduler.base_lrs = [base_lr(group, cfg) for group in optimizer.param_groups]
    for group, lr in zip(optimizer.param_groups, scheduler.base_lrs, strict=True):
        group["initial_lr"] = lr
        group["lr"] = lr * lr_at(step, cfg)
    scheduler._last_lr = [group["lr"] for group in optimizer.param_groups]
