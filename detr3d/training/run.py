"""A training run as a `Config` describes it: the dataset, the model, the schedule (fixed, from epochs, or
fitted to a time budget), the resolved ``config.json``, then `train`. ``detr3d train`` and ``detr3d demo``
are this function."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import torch

from detr3d.config import CONFIG_NAME, Config, load_config, save_config, threads_to_use
from detr3d.datasets.build import build_dataset
from detr3d.datasets.transforms import TrainAugmentation
from detr3d.models.detector import Detr3D, build_model
from detr3d.training import distributed
from detr3d.training.budget import seconds_per_step
from detr3d.training.checkpoint import CHECKPOINT_NAME, CheckpointError, load_checkpoint, resolve_device
from detr3d.training.logs import summary_writer
from detr3d.training.loop import train
from detr3d_ops._messages import shown

__all__ = ["resume_config", "run_training"]


def resume_config(out: str | Path, overrides: list[str]) -> Config:
    """The config of the run in ``out`` (its ``config.json``) with ``overrides`` applied, for ``--resume``;
    the model must stay the checkpoint's, and a fixed schedule must end after the checkpoint's step."""
    out = Path(out)
    ckpt = load_checkpoint(out / CHECKPOINT_NAME)
    if not (out / CONFIG_NAME).is_file():
        raise CheckpointError(
            f"run {str(out)!r}: has no {CONFIG_NAME} next to {CHECKPOINT_NAME}; cannot resume"
        )
    config = load_config(out / CONFIG_NAME, overrides)
    if dataclasses.asdict(config.model) != ckpt.get("model_config"):
        raise ValueError(
            f"--resume: the model of {str(out / CHECKPOINT_NAME)!r} cannot change; drop the model.* overrides"
        )
    step, total = ckpt.get("step"), config.train.total_steps
    if config.run.epochs is None and isinstance(step, int) and step >= total:
        raise ValueError(
            f"--resume: the run in {str(out)!r} is already at step {step}, and train.total_steps is {total}: "
            f"nothing to train; give --steps N with N > {step} to train further"
        )
    return config


def _check_batch_fits_in_memory(batch_size: int, dataset: Any) -> None:
    """Refuse a batch whose images alone exceed the machine's memory: it could never be collected (the sample
    stream is endless, so a batch larger than the split is fine, but 2**62 samples were collected forever)."""
    images = dataset[0]["images"]
    batch_bytes = batch_size * images.numel() * images.element_size()
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if batch_bytes > memory:
        raise ValueError(
            f"train.batch_size: {shown(batch_size)} samples of {images.numel() * images.element_size() / 2**20:.1f} "
            f"MiB of images each need more than this machine's {memory / 2**30:.0f} GiB of memory"
        )


def run_training(
    config: Config, resume: bool = False, quiet: bool = False
) -> tuple[Detr3D, dict[str, Any], Config]:
    """Train as ``config`` says, in ``config.run.out`` (resuming its last.pth when ``resume``). Returns the
    trained model, the summary of `train` and the resolved config (``train.total_steps`` as run), which is
    also written to ``OUT/config.json``."""
    torch.set_num_threads(threads_to_use(config.run.threads, "run.threads"))
    cfg = config.train
    if cfg.tensorboard:
        summary_writer()  # a missing package is an error before the run folder gets its files
    if quiet:
        cfg = dataclasses.replace(cfg, progress=False)
    dataset = build_dataset(config.data, config.model.normalization, seed=cfg.seed)
    _check_batch_fits_in_memory(cfg.batch_size, dataset)
    if config.run.epochs is not None:
        cfg = dataclasses.replace(
            cfg, total_steps=max(1, math.ceil(config.run.epochs * len(dataset) / cfg.batch_size))
        )
    torch.manual_seed(cfg.seed)
    model = build_model(config.model).to(resolve_device(config.run.device))
    budget = config.run.time_budget_s
    fit = config.run.fit_schedule_to_budget and not resume
    if fit:
        augment = TrainAugmentation.default(cfg.photometric, cfg.grid_mask)
        per_step = seconds_per_step(
            model, dataset, cfg.batch_size, precision=cfg.precision, augmentation=augment
        )
        cfg = dataclasses.replace(cfg, total_steps=max(1, int(budget / per_step)))
    config = dataclasses.replace(config, train=cfg)
    out = Path(config.run.out)
    if distributed.context().is_main:  # under torchrun, one writer
        save_config(config, out / CONFIG_NAME)
    summary = train(
        model,
        dataset,
        cfg,
        out,
        resume=resume,
        time_budget_s=budget,
        model_config=config.model,
        fit_schedule_to_budget=fit,
    )
    config = dataclasses.replace(config, train=dataclasses.replace(cfg, total_steps=summary["total_steps"]))
    if distributed.context().is_main:
        save_config(config, out / CONFIG_NAME)
    return model, summary, config
