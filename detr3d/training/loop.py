"""The resumable training loop: resume, loader, steps, logging and checkpoints, on one process or as one
rank of a torchrun job.

Resumable exactly: the sample order is a function of ``(seed, epoch)`` (`SampleStream`), the augmentation
of ``(seed, step)``, and the global torch RNG (dropout) is saved in the checkpoint.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from detr3d.config import ModelConfig, TrainConfig
from detr3d.datasets.sample import collate, to_device
from detr3d.datasets.transforms import TrainAugmentation
from detr3d.models.dense_head import DenseCriterion
from detr3d.models.loss import SetCriterion
from detr3d.training import distributed
from detr3d.training.budget import fitted_total_steps
from detr3d.training.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_NAME,
    CheckpointError,
    dataset_info,
    load_checkpoint,
    save_checkpoint,
)
from detr3d.training.logs import open_log
from detr3d.training.optim import build_optimizer, build_scheduler, restart_schedule_at
from detr3d.training.step import Criteria, NonFiniteLossError, StepResult, train_step
from detr3d.training.stream import SampleStream, mix

__all__ = ["train"]


@dataclass
class _Progress:
    """Where training stands; what a checkpoint restores besides the states of the model and optimiser."""

    step: int = 0
    samples_seen: int = 0
    train_s: float = 0.0


def _resume(
    path: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LambdaLR,
    cfg: TrainConfig,
) -> tuple[_Progress, dict[str, Any] | None]:
    """Load ``path`` into the model, optimiser, scheduler and the torch RNG; the schedule continues as
    ``cfg`` says at the stored step. Returns the progress and the checkpoint's model config."""
    ckpt = load_checkpoint(path)
    try:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
    except (RuntimeError, ValueError, KeyError) as err:
        raise CheckpointError(f"checkpoint {str(path)!r}: does not fit this model/config ({err})") from err
    step = int(ckpt["step"])
    restart_schedule_at(optimizer, scheduler, step, cfg)
    torch.set_rng_state(ckpt["rng"]["torch"])
    progress = _Progress(
        step, int(ckpt.get("samples_seen", step * cfg.batch_size)), float(ckpt.get("train_s", 0.0))
    )
    return progress, ckpt.get("model_config")


def _loader(dataset: Any, cfg: TrainConfig, start: int) -> torch.utils.data.DataLoader:
    """Batches of this rank from sample ``start`` of the seeded endless stream."""
    ctx = distributed.context()
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=SampleStream(len(dataset), cfg.seed, start, ctx.rank, ctx.world_size, cfg.batch_size),
        collate_fn=collate,
        num_workers=cfg.num_workers,
        generator=torch.Generator().manual_seed(mix(cfg.seed, 1)),
    )


def _train_record(result: StepResult, progress: _Progress, window: tuple[int, float]) -> dict[str, Any]:
    """The log.jsonl line of a step: the losses (averaged over ranks: the loss of the combined batch),
    learning rate, gradient norm and throughput since the previous line."""
    last = result.num_layers - 1
    names = {"loss": "loss", "loss_cls": f"loss_cls.{last}", "loss_bbox": f"loss_bbox.{last}"}
    if "loss_dense" in result.losses:
        names["loss_dense"] = "loss_dense"
    values = distributed.all_reduce_mean(torch.stack([result.losses[k].detach() for k in names.values()]))
    samples, seconds = window
    return {
        "event": "train",
        "step": progress.step,
        **dict(zip(names, values.tolist(), strict=True)),
        "lr": result.lr,
        "grad_norm": result.grad_norm,
        "samples_per_s": samples / max(seconds, 1e-9),
        "samples_seen": progress.samples_seen,
        "train_s": progress.train_s,
        "time": time.time(),
    }


def train(
    model: nn.Module,
    dataset: torch.utils.data.Dataset,
    cfg: TrainConfig,
    out_dir: str | os.PathLike,
    resume: bool = False,
    time_budget_s: float | None = None,
    callback: Callable[[dict[str, Any]], Any] | None = None,
    *,
    model_config: ModelConfig | Mapping[str, Any] | None = None,
    augmentation: TrainAugmentation | None = None,
    criterion: nn.Module | None = None,
    fit_schedule_to_budget: bool = False,
) -> dict[str, Any]:
    """Train ``model`` on ``dataset`` up to ``cfg.total_steps`` optimiser steps; returns a summary dict.

    Writes ``out_dir/last.pth`` (model, optimizer, scheduler, step, configs, RNG state; atomically) every
    ``cfg.checkpoint_every`` steps and when stopping, and ``out_dir/log.jsonl``. ``resume=True`` continues
    from ``out_dir/last.pth``, giving the same parameters as an uninterrupted run. ``time_budget_s`` stops
    (and saves) before a step that would end past the budget (this call's training time only).
    ``callback(info)`` runs after every step with ``info`` = step, loss, lr, samples_seen, train_s, model;
    a truthy return stops (and saves). ``model_config`` is stored in the checkpoint so `evaluate`/`predict`
    can rebuild the model; ``augmentation`` defaults to `TrainAugmentation.default` of ``cfg``;
    ``criterion`` replaces the set loss. ``fit_schedule_to_budget`` (with ``time_budget_s``) re-estimates
    ``total_steps`` from the measured step time after 10, 25, 50, 100 steps, then every 100, so that the
    schedule ends when the budget does; the checkpoint stores the refitted schedule.

    Under `torchrun` every rank calls this with the same arguments: the model is wrapped in
    DistributedDataParallel, ``cfg.batch_size`` is per rank, the loss normaliser is reduced over ranks,
    stops are agreed on by all ranks and only rank 0 writes files.

    Raises `NonFiniteLossError` on a NaN/inf loss or gradient norm, before any parameter changes and
    without touching last.pth. Returns step, total_steps, reason ("completed", "time_budget",
    "callback"), checkpoint, loss, samples_seen, train_s, samples_per_s.
    """
    ctx = distributed.context()
    if fit_schedule_to_budget and time_budget_s is None:
        raise ValueError("fit_schedule_to_budget: needs time_budget_s")
    cfg = dataclasses.replace(cfg)  # refitted below; the caller's config is left alone
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_NAME
    if isinstance(model_config, ModelConfig):
        model_config = asdict(model_config)
    augment = augmentation or TrainAugmentation.default(cfg.photometric, cfg.grid_mask)
    criteria = Criteria(
        criterion if criterion is not None else SetCriterion(),
        DenseCriterion(dense_depth_weight=cfg.dense_depth_weight),
        cfg.dense_weight,
    )
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg)
    progress, last_saved = _Progress(), None
    if resume:
        progress, stored_model_config = _resume(ckpt_path, model, optimizer, scheduler, cfg)
        model_config = model_config if model_config is not None else stored_model_config
        last_saved = progress.step

    def checkpoint() -> None:
        nonlocal last_saved
        last_saved = progress.step
        if not ctx.is_main:
            return
        payload = {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "step": progress.step,
            "samples_seen": progress.samples_seen,
            "train_s": progress.train_s,
            "train_config": asdict(cfg),
            "model_config": dict(model_config) if model_config is not None else None,
            "dataset": dataset_info(dataset),
            "rng": {"torch": torch.get_rng_state()},
        }
        save_checkpoint(payload, ckpt_path)

    forward_model = torch.nn.parallel.DistributedDataParallel(model) if ctx.enabled else model
    log = open_log(out, cfg.tensorboard, writer=ctx.is_main)
    log.write(
        {
            "event": "resume" if resume else "start",
            "step": progress.step,
            "time": time.time(),
            "train_config": asdict(cfg),
            "model_config": model_config,
        }
    )
    bar = tqdm(
        total=cfg.total_steps,
        initial=progress.step,
        disable=not (cfg.progress and ctx.is_main),
        dynamic_ncols=True,
        unit="step",
    )
    reason, loss_value, window_samples, window_s, step_s = "completed", math.nan, 0, 0.0, None
    session_s, session_steps, refit_at = 0.0, 0, 10  # this call's training (the budget counts it only)
    model.train()
    device = next(model.parameters()).device
    batches = iter(_loader(dataset, cfg, progress.samples_seen))
    try:
        while progress.step < cfg.total_steps:
            over_budget = time_budget_s is not None and session_s + (step_s or 0.0) > time_budget_s
            if distributed.all_reduce_max(over_budget):  # every rank stops at the same step
                reason = "time_budget"
                break
            t0 = time.perf_counter()
            batch = next(batches)
            aug_parts = (cfg.seed, progress.step, 2) + ((ctx.rank,) if ctx.enabled else ())
            batch = to_device(augment(batch, torch.Generator().manual_seed(mix(*aug_parts))), device)
            result = train_step(
                forward_model,
                batch,
                criteria,
                optimizer,
                scheduler,
                precision=cfg.precision,
                grad_clip=cfg.grad_clip,
                step=progress.step,
                checkpoint_path=ckpt_path,
                last_saved=last_saved,
            )
            loss_value = result.loss
            n = len(batch["gt_boxes"]) * ctx.world_size
            step_s = time.perf_counter() - t0
            progress.step += 1
            progress.samples_seen += n
            progress.train_s += step_s
            session_steps += 1
            session_s += step_s
            window_samples, window_s = window_samples + n, window_s + step_s
            bar.update(1)
            bar.set_postfix(loss=f"{loss_value:.3f}", lr=f"{result.lr:.2e}", sps=f"{n / step_s:.2f}")
            if progress.step % cfg.log_every == 0 or progress.step == cfg.total_steps:
                log.write(_train_record(result, progress, (window_samples, window_s)))
                window_samples, window_s = 0, 0.0
            if fit_schedule_to_budget and session_steps == refit_at:
                cfg.total_steps = fitted_total_steps(progress.step, session_steps, session_s, time_budget_s)
                # The scheduler already set the next step's lr on the old length: the next step too
                # runs on the refitted schedule.
                restart_schedule_at(optimizer, scheduler, progress.step, cfg)
                bar.total = cfg.total_steps
                bar.refresh()
                refit_at = {10: 25, 25: 50, 50: 100}.get(refit_at, refit_at + 100)
            if progress.step % cfg.checkpoint_every == 0:
                checkpoint()
            if callback is not None:
                info = {
                    "step": progress.step,
                    "loss": loss_value,
                    "lr": result.lr,
                    "samples_seen": progress.samples_seen,
                    "train_s": progress.train_s,
                    "model": model,
                }
                if distributed.all_reduce_max(bool(callback(info))):
                    reason = "callback"
                    break
        if last_saved != progress.step:
            checkpoint()
        log.write(
            {
                "event": "stop",
                "reason": reason,
                "step": progress.step,
                "train_s": progress.train_s,
                "time": time.time(),
            }
        )
    except NonFiniteLossError as err:
        log.write({"event": "error", "step": progress.step, "message": str(err), "time": time.time()})
        raise
    finally:
        bar.close()
        log.close()
        del batches
    return {
        "step": progress.step,
        "total_steps": cfg.total_steps,
        "reason": reason,
        "checkpoint": str(ckpt_path),
        "loss": loss_value,
        "samples_seen": progress.samples_seen,
        "train_s": progress.train_s,
        "samples_per_s": progress.samples_seen / progress.train_s if progress.train_s > 0 else math.nan,
    }
