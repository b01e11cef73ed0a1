"""Training and evaluation loops: optimiser and schedule, the resumable train loop, prediction and the metric.

- `TrainConfig` / `ModelConfig`: plain dataclasses; checkpoints store them as dicts (``asdict``), so a
  checkpoint loads with ``torch.load(..., weights_only=True)``.
- `build_optimizer`: AdamW, the backbone's trainable parameters at ``lr * backbone_lr_mult``.
- `lr_at` / `build_scheduler`: linear warm-up (mmcv style, from ``warmup_ratio``) times cosine annealing to
  ``min_lr_ratio``, as a ``LambdaLR`` whose state is checkpointed.
- `train`: the loop (DataLoader + collate, augmentation, forward, `SetCriterion` over all layers, backward,
  gradient clipping, step). Resumable exactly: the sample order is a function of ``(seed, epoch)``, the
  augmentation of ``(seed, step)``, and the global torch RNG (dropout) is saved in the checkpoint.
- `predict`, `ground_truth`, `evaluate_model`: nuScenes result dicts and the metric of `detr3d.evaluation.metric`,
  per decoder layer (DETR3D Table 2) and on the camera-overlap subset (DETR3D Table 4) on request.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from detr3d.boxes import POST_CENTER_RANGE, boxes_to_result_dicts, decode_predictions
from detr3d.datasets.sample import collate
from detr3d.datasets.transforms import TrainAugmentation
from detr3d.evaluation.metric import evaluate, evaluate_subset
from detr3d.models.loss import SetCriterion
from detr3d.training import distributed

__all__ = [
    "CheckpointError",
    "ModelConfig",
    "NonFiniteLossError",
    "TrainConfig",
    "build_model",
    "build_optimizer",
    "build_scheduler",
    "cameras_seeing",
    "evaluate_model",
    "ground_truth",
    "load_checkpoint",
    "lr_at",
    "predict",
    "save_checkpoint",
    "seconds_per_step",
    "spread_reference_points",
    "train",
]

CHECKPOINT_NAME = "last.pth"
LOG_NAME = "log.jsonl"
CHECKPOINT_FORMAT = "detr3d-train-v1"
REFERENCE_INITS = ("paper", "uniform")
PRECISIONS = ("float32", "bfloat16")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable or not a detr3d training checkpoint; names the file."""


class NonFiniteLossError(FloatingPointError):
    """Training met a NaN/inf loss or gradient norm; the last good checkpoint was left in place."""


# ------------------------------------------------------------------------------------------------ configs


@dataclass
class TrainConfig:
    """Optimisation settings (defaults: the original DETR3D config, except the step counts and batch size).

    ``total_steps`` is the schedule length (the cosine ends there, training stops there);
    ``warmup_steps`` linear warm-up from ``warmup_ratio * lr``; ``checkpoint_every`` writes last.pth every
    so many steps (and always at the end); ``log_every`` a log.jsonl line every so many steps;
    ``dense_weight`` the weight of the auxiliary centre-heatmap loss (used only by models with a dense head);
    ``dense_depth_support`` where its depth is supervised (`centre_heatmap_targets`: 1 = the centre pixels,
    0.5 = also their neighbours whose Gaussian is at least 0.5); ``dense_depth_weight`` the weight of its
    depth L1 against its heatmap focal loss (`centre_heatmap_loss`; see the default's comment);
    ``precision`` "bfloat16" runs the forward under CPU autocast (convolutions and linears in bfloat16, the
    sampling op and the losses in float32; parameters, gradients and optimiser state stay float32);
    ``tensorboard`` also writes the log's scalars to ``out_dir/tensorboard`` (needs the tensorboard package).
    """

    lr: float = 2e-4
    weight_decay: float = 0.01
    backbone_lr_mult: float = 0.1
    grad_clip: float = 35.0
    warmup_steps: int = 500
    warmup_ratio: float = 1.0 / 3.0
    total_steps: int = 10_000
    min_lr_ratio: float = 1e-3
    batch_size: int = 1
    num_workers: int = 0
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    photometric: bool = True
    grid_mask: bool = True
    progress: bool = True
    dense_weight: float = 1.0
    dense_depth_support: float = 1.0
    # 5, not the plain sum's 1: on the embedded data (20-minute runs) it cut the dense head's relative depth
    # error from 9% to 7% and the cars' error along the ray by a fifth (car AP@2m 0.35-0.41 -> 0.43-0.53,
    # three runs each; README); the proposals' 3D points and the decoder's features rest on that depth.
    dense_depth_weight: float = 5.0
    precision: str = "float32"
    tensorboard: bool = False

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {PRECISIONS}, got {self.precision!r}")
        positive = ("lr", "total_steps", "batch_size", "log_every", "checkpoint_every")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        for name in (
            "weight_decay",
            "backbone_lr_mult",
            "warmup_steps",
            "num_workers",
            "seed",
            "dense_weight",
            "dense_depth_weight",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a non-negative number, got {value!r}")
        if not (isinstance(self.grad_clip, int | float) and self.grad_clip > 0):
            raise ValueError(f"grad_clip: expected a positive number, got {self.grad_clip!r}")
        if not (isinstance(self.dense_depth_support, int | float) and 0.0 < self.dense_depth_support <= 1.0):
            raise ValueError(
                f"dense_depth_support: expected a number in (0, 1], got {self.dense_depth_support!r}"
            )
        if not 0.0 < self.warmup_ratio <= 1.0:
            raise ValueError(f"warmup_ratio: expected a number in (0, 1], got {self.warmup_ratio!r}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio: expected a number in [0, 1], got {self.min_lr_ratio!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> TrainConfig:
        """Inverse of ``asdict``; unknown keys are an error (a checkpoint from another version)."""
        return _from_dict(cls, values)


@dataclass
class ModelConfig:
    """Arguments of `detr3d.models.detector.build_detr3d`, plus ``norm_eval`` of the backbone's BatchNorms.

    The defaults are the paper's R50 setup (pretrained-weight style: frozen stem + layer1, frozen BN).
    `ModelConfig.cpu_demo` is the configuration that learns from scratch on two CPU cores.
    """

    depth: int = 50
    num_queries: int = 900
    num_layers: int = 6
    embed_dims: int = 256
    num_points: int = 1
    frozen_stages: int = 1
    norm: str = "frozen"
    norm_eval: bool = True
    style: str = "pytorch"
    reference_init: str = "paper"
    dense_head: bool = False  # the auxiliary image-space loss of detr3d.models.dense_head (not in the paper)
    dropout: float = 0.1  # of the decoder layers (attention, cross-attention output, FFN)
    # extra queries from the dense head's heatmap peaks (detr3d.models.proposals; not in the paper)
    proposal_queries: int = 0
    # yaw and velocity regressed relative to the viewing ray (Detr3DHead; not in the paper)
    ray_relative_heading: bool = False
    # the dense head also predicts the ray-relative heading, and proposals start from it (not in the paper)
    dense_heading: bool = False

    def __post_init__(self) -> None:
        if (
            isinstance(self.proposal_queries, bool)
            or not isinstance(self.proposal_queries, int)
            or self.proposal_queries < 0
        ):
            raise ValueError(f"proposal_queries: expected a non-negative int, got {self.proposal_queries!r}")
        if self.proposal_queries and not self.dense_head:
            raise ValueError("proposal_queries: needs dense_head=true (the proposals are its heatmap peaks)")
        if self.dense_heading and not self.dense_head:
            raise ValueError("dense_heading: needs dense_head=true (it adds channels to the dense head)")
        if not (isinstance(self.dropout, int | float) and 0.0 <= self.dropout < 1.0):
            raise ValueError(f"dropout: expected a number in [0, 1), got {self.dropout!r}")
        if self.reference_init not in REFERENCE_INITS:
            raise ValueError(
                f"reference_init: expected one of {REFERENCE_INITS}, got {self.reference_init!r}"
            )

    @classmethod
    def cpu_demo(cls, **overrides: Any) -> ModelConfig:
        """The demo's smaller DETR3D, trained from scratch on 1-2 CPU cores: ResNet-18 (no frozen stages,
        BatchNorm in train mode), 150 queries, 3 decoder layers, 128 dims, query priors spread over the BEV
        range (``reference_init="uniform"``), and the auxiliary centre-heatmap loss (``dense_head``: it
        stands in for the FCOS3D-pretrained backbone the paper starts from; 8 minutes of training reach
        mAP 0.012 / NDS 0.105 with it against 0.0008 / 0.043 without), and 100 more queries per sample
        from its heatmap peaks (``proposal_queries``, detr3d.models.proposals: 8 minutes reach mAP 0.12 / NDS 0.17
        with them against 0.019 / 0.100 without). The paper's decoder, only smaller, plus those two
        additions; chosen by short measured runs (bfloat16, 320x192 images, 60 val samples)."""
        values: dict[str, Any] = dict(
            depth=18,
            num_queries=150,
            num_layers=3,
            embed_dims=128,
            frozen_stages=-1,
            norm="batch",
            norm_eval=False,
            reference_init="uniform",
            dense_head=True,
            proposal_queries=100,
        )
        values.update(overrides)
        return cls(**values)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ModelConfig:
        return _from_dict(cls, values)


def _from_dict(cls: type, values: Mapping[str, Any]) -> Any:
    if not isinstance(values, Mapping):
        raise ValueError(f"{cls.__name__}: expected a dict, got {type(values).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {unknown}")
    return cls(**dict(values))


def build_model(config: ModelConfig | Mapping[str, Any]) -> nn.Module:
    """The `Detr3D` of a `ModelConfig` (or its dict), in train mode."""
    from detr3d.models.detector import build_detr3d  # late import: the model is only needed here

    cfg = config if isinstance(config, ModelConfig) else ModelConfig.from_dict(config)
    kwargs = asdict(cfg)
    norm_eval = kwargs.pop("norm_eval")
    reference_init = kwargs.pop("reference_init")
    model = build_detr3d(**kwargs)
    model.backbone.norm_eval = norm_eval
    if reference_init == "uniform":
        spread_reference_points(model.head)
    return model.train()


@torch.no_grad()
def spread_reference_points(head: nn.Module, seed: int = 1, margin: float = 0.05) -> None:
    """Re-initialise ``head.reference_points`` (the Linear from query_pos to the priors) so the initial
    reference points lie (as nearly as a linear map of the query embedding allows) uniformly in the BEV
    square ``[margin, 1 - margin]^2`` at normalised height 0.5 (about 1 m above the lidar-frame ground).

    The paper's init (xavier weight, zero bias) leaves them at sigmoid(N(0, ~1.4^2)), bunched at the centre
    and the corners; this is an explicit option (`ModelConfig.reference_init`), used by the CPU demo, where it
    lowers the loss measurably early in training. Least-squares fit of the weight (bias 0); exact when
    ``num_queries <= embed_dims``. Deterministic: targets from ``seed``, the embedding as initialised.
    """
    query_pos = head._split_queries()[0].detach()
    gen = torch.Generator().manual_seed(seed)
    xy = torch.rand(query_pos.shape[0], 2, generator=gen) * (1.0 - 2.0 * margin) + margin
    target = torch.cat((xy, torch.full_like(xy[:, :1], 0.5)), 1)
    logits = torch.log(target / (1.0 - target))
    head.reference_points.weight.copy_(torch.linalg.lstsq(query_pos, logits).solution.T)
    head.reference_points.bias.zero_()


# ------------------------------------------------------------------------------------ optimiser, schedule


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters: group "backbone" (``model.backbone``) at ``lr * backbone_lr_mult``,
    group "rest" at ``lr``; weight decay on every parameter, as the original config."""
    backbone = getattr(model, "backbone", None)
    backbone_ids = {id(p) for p in backbone.parameters()} if backbone is not None else set()
    params = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
    rest = [p for _, p in params if id(p) not in backbone_ids]
    bb = [p for _, p in params if id(p) in backbone_ids]
    groups = [{"params": rest, "lr": cfg.lr, "name": "rest"}]
    if bb:
        groups.append({"params": bb, "lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"})
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


def _base_lr(group: Mapping[str, Any], cfg: TrainConfig) -> float:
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
    """``LambdaLR`` with `lr_at`; step it once per optimiser step."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_at(step, cfg))


# ------------------------------------------------------------------------------------------- checkpoints


def _write_payload(payload: dict[str, Any], f: Any) -> None:
    """Serialise into an open binary file (a seam for the crash-safety test)."""
    torch.save(payload, f)


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``payload`` to ``path`` atomically: a temp file in the same directory, fsync, ``os.replace``.

    A crash at any point leaves either the previous file or the new one, never a partial file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            _write_payload(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A training checkpoint written by `train` (``weights_only=True``); `CheckpointError` naming the file
    when it is missing, unreadable, or not such a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r}: no such file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, pickle errors, ... all mean "not usable"
        raise CheckpointError(
            f"checkpoint {str(path)!r}: cannot be read ({type(err).__name__}: {err})"
        ) from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT or "model" not in ckpt:
        raise CheckpointError(f"checkpoint {str(path)!r}: not a detr3d training checkpoint")
    return ckpt


def _dataset_info(dataset: Any) -> dict[str, Any]:
    """What is needed to rebuild the dataset (plain values only)."""
    info: dict[str, Any] = {"class": type(dataset).__name__}
    for key in ("split", "image_scale", "num_samples", "seed", "samples_per_scene"):
        value = getattr(dataset, key, None)
        if isinstance(value, bool | int | float | str):
            info[key] = value
    return info


# ------------------------------------------------------------------------------------------------- train


def _mix(*parts: int) -> int:
    """A 63-bit seed from integers (SeedSequence hashing: nearby inputs give unrelated seeds)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint64)[0]) >> 1


class _SampleStream(torch.utils.data.Sampler[int]):
    """Endless sample indices: epoch e is a permutation drawn from ``(seed, e)``; starts at sample ``start``
    of that global stream.

    With ``world_size`` ranks (the role of DistributedSampler in an endless, exactly resumable stream):
    each step consumes ``world_size * batch_size`` consecutive samples of the global stream and rank r gets
    the r-th block of ``batch_size``, so the ranks together see exactly the batches of one process with
    ``batch_size * world_size``.
    """

    def __init__(
        self,
        num_samples: int,
        seed: int,
        start: int = 0,
        rank: int = 0,
        world_size: int = 1,
        batch_size: int = 1,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank: expected 0 <= rank < world_size={world_size}, got {rank}")
        self.num_samples, self.seed, self.start = num_samples, seed, start
        self.rank, self.world_size, self.batch_size = rank, world_size, batch_size

    def __iter__(self) -> Iterator[int]:
        epoch, offset = divmod(self.start, self.num_samples)
        position = 0  # samples of the global stream since ``start``
        while True:
            gen = torch.Generator().manual_seed(_mix(self.seed, epoch, 0))
            for index in torch.randperm(self.num_samples, generator=gen)[offset:].tolist():
                if (position // self.batch_size) % self.world_size == self.rank:
                    yield index
                position += 1
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:  # pragma: no cover - endless; DataLoader does not need it
        raise TypeError("an endless sampler has no length")


def _targets(batch: dict[str, Any]) -> list[dict[str, torch.Tensor]]:
    return [
        {"gt_boxes": b, "gt_labels": lab}
        for b, lab in zip(batch["gt_boxes"], batch["gt_labels"], strict=True)
    ]


class _TensorBoardLog:
    """The numeric fields of the "train" records as TensorBoard scalars (``train/loss`` ...) per step."""

    def __init__(self, path: Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as err:
            raise ImportError(
                "tensorboard: TrainConfig.tensorboard / --tensorboard needs the tensorboard package "
                f"(pip install tensorboard); {err}"
            ) from err
        self.writer = SummaryWriter(log_dir=str(path))

    def write(self, record: dict[str, Any]) -> None:
        if record.get("event") != "train":
            return
        for key, value in record.items():
            if (
                key not in ("event", "step", "time")
                and isinstance(value, int | float)
                and math.isfinite(value)
            ):
                self.writer.add_scalar(f"train/{key}", value, record["step"])
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class _Logs:
    """Every record to each of several logs."""

    def __init__(self, *logs: Any) -> None:
        self.logs = logs

    def write(self, record: dict[str, Any]) -> None:
        for log in self.logs:
            log.write(record)

    def close(self) -> None:
        for log in self.logs:
            log.close()


class _NullLog:
    """The log of ranks other than 0: writes nothing."""

    def write(self, record: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


class _JsonLog:
    """Append-only JSON lines, flushed per line (NaN becomes null)."""

    def __init__(self, path: Path) -> None:
        self.file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed by train()

    def write(self, record: dict[str, Any]) -> None:
        self.file.write(json.dumps(_json_safe(record)) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def _json_safe(value: Any) -> Any:
    """Recursively: NaN/inf -> None, numpy scalars/arrays and tensors -> Python values, tuples -> lists."""
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, torch.Tensor | np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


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
    from ``out_dir/last.pth`` (parameters, optimiser, scheduler, step, RNG), giving the same parameters as an
    uninterrupted run. ``time_budget_s`` stops (and saves) before a step that would end past the budget;
    the budget counts this call's training loop only (not the callback, not earlier runs). ``callback(info)`` runs after every step
    with ``info`` = step, loss, lr, samples_seen, train_s, model; a truthy return stops (and saves).
    ``model_config`` is stored in the checkpoint so `evaluate`/`predict` can rebuild the model;
    ``augmentation`` defaults to `TrainAugmentation.default` with ``cfg.photometric``/``cfg.grid_mask``.
    ``fit_schedule_to_budget`` (with ``time_budget_s``): re-estimate ``total_steps`` from the measured step
    time as training goes (after 10, 25, 50, 100 steps, then every 100), so that the warm-up + cosine
    schedule ends when the budget does even if the machine is slower or faster than a probe said; the
    checkpoint stores the refitted schedule.

    Under `torchrun` (a process group initialised, see detr3d.training.distributed) every rank calls this with the
    same arguments: the model is wrapped in DistributedDataParallel, ``cfg.batch_size`` is per rank, the
    loss normaliser is reduced over ranks, stops are agreed on by all ranks and only rank 0 writes files.

    Raises `NonFiniteLossError` on a NaN/inf loss or gradient norm, before any parameter changes and
    without touching last.pth. Returns step, reason ("completed", "time_budget", "callback"), checkpoint,
    loss, samples_per_s, train_s.
    """
    ctx = distributed.context()
    if fit_schedule_to_budget:
        if time_budget_s is None:
            raise ValueError("fit_schedule_to_budget: needs time_budget_s")
        cfg = dataclasses.replace(cfg)  # refitted below; the caller's config is left alone
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_NAME
    if isinstance(model_config, ModelConfig):
        model_config = asdict(model_config)
    augment = augmentation or TrainAugmentation.default(cfg.photometric, cfg.grid_mask)
    criterion = criterion if criterion is not None else SetCriterion()
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg)
    step, train_s, samples_seen = 0, 0.0, 0
    if resume:
        ckpt = load_checkpoint(ckpt_path)
        try:
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
        except (RuntimeError, ValueError, KeyError) as err:
            raise CheckpointError(
                f"checkpoint {str(ckpt_path)!r}: does not fit this model/config ({err})"
            ) from err
        step, train_s = int(ckpt["step"]), float(ckpt.get("train_s", 0.0))
        # The schedule of *this* cfg at the resumed step (identical to the stored lr when cfg is unchanged).
        scheduler.base_lrs = [_base_lr(group, cfg) for group in optimizer.param_groups]
        for group, base_lr in zip(optimizer.param_groups, scheduler.base_lrs, strict=True):
            group["initial_lr"] = base_lr
            group["lr"] = base_lr * lr_at(step, cfg)
        scheduler._last_lr = [group["lr"] for group in optimizer.param_groups]
        samples_seen = int(ckpt.get("samples_seen", step * cfg.batch_size))
        torch.set_rng_state(ckpt["rng"]["torch"])
        if model_config is None:
            model_config = ckpt.get("model_config")
    last_saved = step if resume else None

    def checkpoint() -> None:
        nonlocal last_saved
        last_saved = step
        if not ctx.is_main:
            return
        payload = {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "step": step,
            "samples_seen": samples_seen,
            "train_s": train_s,
            "train_config": asdict(cfg),
            "model_config": dict(model_config) if model_config is not None else None,
            "dataset": _dataset_info(dataset),
            "rng": {"torch": torch.get_rng_state()},
        }
        save_checkpoint(payload, ckpt_path)

    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=_SampleStream(len(dataset), cfg.seed, samples_seen, ctx.rank, ctx.world_size, cfg.batch_size),
        collate_fn=collate,
        num_workers=cfg.num_workers,
        generator=torch.Generator().manual_seed(_mix(cfg.seed, 1)),
    )
    params = [p for group in optimizer.param_groups for p in group["params"]]
    forward = model
    num_reduce = None
    if ctx.enabled:
        forward = torch.nn.parallel.DistributedDataParallel(model)
        num_reduce = distributed.all_reduce_mean
    log: Any = _NullLog()
    if ctx.is_main:
        log = _JsonLog(out / LOG_NAME)
        if cfg.tensorboard:
            try:
                log = _Logs(log, _TensorBoardLog(out / "tensorboard"))
            except ImportError:
                log.close()
                raise
    log.write(
        {
            "event": "resume" if resume else "start",
            "step": step,
            "time": time.time(),
            "train_config": asdict(cfg),
            "model_config": model_config,
        }
    )
    bar = tqdm(
        total=cfg.total_steps,
        initial=step,
        disable=not (cfg.progress and ctx.is_main),
        dynamic_ncols=True,
        unit="step",
    )
    reason, loss_value, window_samples, window_s, step_s = "completed", math.nan, 0, 0.0, None
    session_s = 0.0  # training time of this call (the budget); train_s also counts resumed-from runs
    session_steps, refit_at = 0, 10
    model.train()
    batches = iter(loader)
    try:
        while step < cfg.total_steps:
            over_budget = time_budget_s is not None and session_s + (step_s or 0.0) > time_budget_s
            if distributed.all_reduce_max(over_budget):  # every rank stops at the same step
                reason = "time_budget"
                break
            t0 = time.perf_counter()
            batch = next(batches)
            aug_seed = _mix(cfg.seed, step, 2) if not ctx.enabled else _mix(cfg.seed, step, 2, ctx.rank)
            batch = augment(batch, torch.Generator().manual_seed(aug_seed))
            outputs = _forward(forward, batch, cfg.precision)
            bad = [
                f"{key}.{i}"
                for i, o in enumerate(outputs)
                for key in ("cls_logits", "box_code")
                if not bool(torch.isfinite(o[key].detach()).all())
            ]
            losses, loss_value = {}, math.nan
            # Outputs are checked first: the Hungarian matcher would fail on NaN costs less clearly.
            if not bad:
                losses = _losses(
                    outputs,
                    batch,
                    criterion,
                    cfg.dense_weight,
                    num_reduce,
                    cfg.dense_depth_support,
                    cfg.dense_depth_weight,
                )
                loss_value = float(losses["loss"].detach())
            # All ranks raise together (a rank that skipped backward would leave the others in DDP's all-reduce).
            if distributed.all_reduce_max(bool(bad) or not math.isfinite(loss_value)):
                if bad:
                    what, detail = "model output", bad
                elif not math.isfinite(loss_value):
                    what, detail = "loss", losses
                else:
                    what, detail = "loss of another rank", {"rank": ctx.rank}
                raise NonFiniteLossError(_nan_message(what, loss_value, step, detail, ckpt_path, last_saved))
            loss = losses["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
            if not math.isfinite(grad_norm):
                raise NonFiniteLossError(
                    _nan_message("gradient norm", grad_norm, step, losses, ckpt_path, last_saved)
                )
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            scheduler.step()
            step += 1
            session_steps += 1
            n = len(batch["gt_boxes"]) * ctx.world_size
            samples_seen += n
            step_s = time.perf_counter() - t0
            train_s += step_s
            session_s += step_s
            window_samples, window_s = window_samples + n, window_s + step_s
            bar.update(1)
            bar.set_postfix(loss=f"{loss_value:.3f}", lr=f"{lr:.2e}", sps=f"{n / step_s:.2f}")
            if step % cfg.log_every == 0 or step == cfg.total_steps:
                last = len(outputs) - 1
                names = {"loss": "loss", "loss_cls": f"loss_cls.{last}", "loss_bbox": f"loss_bbox.{last}"}
                if "loss_dense" in losses:
                    names["loss_dense"] = "loss_dense"
                # Over ranks, the mean of the rank losses is the loss of the combined batch (one normaliser).
                values = distributed.all_reduce_mean(
                    torch.stack([losses[k].detach() for k in names.values()])
                )
                log.write(
                    {
                        "event": "train",
                        "step": step,
                        **dict(zip(names, values.tolist(), strict=True)),
                        "lr": lr,
                        "grad_norm": grad_norm,
                        "samples_per_s": window_samples / max(window_s, 1e-9),
                        "samples_seen": samples_seen,
                        "train_s": train_s,
                        "time": time.time(),
                    }
                )
                window_samples, window_s = 0, 0.0
            if fit_schedule_to_budget and session_steps == refit_at:
                cfg.total_steps = _fitted_total_steps(step, session_steps, session_s, time_budget_s)
                bar.total = cfg.total_steps
                bar.refresh()
                refit_at = {10: 25, 25: 50, 50: 100}.get(refit_at, refit_at + 100)
            if step % cfg.checkpoint_every == 0:
                checkpoint()
            if callback is not None:
                info = {
                    "step": step,
                    "loss": loss_value,
                    "lr": lr,
                    "samples_seen": samples_seen,
                    "train_s": train_s,
                    "model": model,
                }
                if distributed.all_reduce_max(bool(callback(info))):
                    reason = "callback"
                    break
        if last_saved != step:
            checkpoint()
        log.write({"event": "stop", "reason": reason, "step": step, "train_s": train_s, "time": time.time()})
    except NonFiniteLossError as err:
        log.write({"event": "error", "step": step, "message": str(err), "time": time.time()})
        raise
    finally:
        bar.close()
        log.close()
        del batches
    return {
        "step": step,
        "total_steps": cfg.total_steps,
        "reason": reason,
        "checkpoint": str(ckpt_path),
        "loss": loss_value,
        "samples_seen": samples_seen,
        "train_s": train_s,
        "samples_per_s": samples_seen / train_s if train_s > 0 else math.nan,
    }


def _fitted_total_steps(step: int, session_steps: int, session_s: float, budget_s: float) -> int:
    """The schedule length that ends with the budget at the measured mean step time; the same on all ranks
    (the slowest rank's time decides: every rank waits for it in the gradient all-reduce anyway)."""
    per_step = distributed.all_reduce_max(session_s / session_steps)
    return max(step + 1, step + int(max(budget_s - session_s, 0.0) / per_step))


def _forward(model: nn.Module, batch: Mapping[str, Any], precision: str) -> list[dict[str, torch.Tensor]]:
    """The model's per-layer outputs for a batch; with ``precision="bfloat16"`` under autocast, returned in
    float32 so that matching and losses run in float32."""
    with torch.autocast(batch["images"].device.type, dtype=torch.bfloat16, enabled=precision == "bfloat16"):
        outputs = model(batch["images"], batch["lidar2img"], batch["image_size"])
    if precision != "float32":
        outputs = [{k: v.float() for k, v in o.items()} for o in outputs]
    return outputs


def _losses(
    outputs: list[dict[str, torch.Tensor]],
    batch: Mapping[str, Any],
    criterion: nn.Module,
    dense_weight: float,
    num_reduce: Callable[[torch.Tensor], torch.Tensor] | None = None,
    dense_depth_support: float = 1.0,
    dense_depth_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """The set loss of every layer, plus the dense head's loss when the model has one; total in "loss"."""
    losses = criterion(outputs, _targets(batch), num_boxes_reduce=num_reduce)
    if "dense_logits" in outputs[-1]:
        dense_logits, num_classes = outputs[-1]["dense_logits"], outputs[-1]["cls_logits"].shape[-1]
        losses["loss_dense"] = _dense_loss(
            dense_logits, batch, num_classes, num_reduce, dense_depth_support, dense_depth_weight
        )
        losses["loss"] = losses["loss"] + dense_weight * losses["loss_dense"]
    return losses


def _dense_loss(
    dense_logits: torch.Tensor,
    batch: Mapping[str, Any],
    num_classes: int,
    num_reduce: Callable[[torch.Tensor], torch.Tensor] | None = None,
    depth_support: float = 1.0,
    depth_loss_weight: float = 1.0,
) -> torch.Tensor:
    """The auxiliary centre-heatmap loss of a batch (detr3d.models.dense_head)."""
    from detr3d.models.dense_head import centre_heatmap_loss, centre_heatmap_targets  # with the model: late

    heatmap, depth, depth_weight, heading = centre_heatmap_targets(
        batch["gt_boxes"],
        batch["gt_labels"],
        batch["lidar2img"],
        batch["image_size"],
        dense_logits.shape[-2:],
        num_classes=num_classes,
        depth_support=depth_support,
    )
    return centre_heatmap_loss(
        dense_logits,
        heatmap,
        depth,
        depth_weight,
        heading,
        depth_loss_weight=depth_loss_weight,
        num_reduce=num_reduce,
    )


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
    model, after one warm-up step. Used to fit a schedule (``total_steps``) into a time budget."""
    probe = copy.deepcopy(model).train()
    criterion = SetCriterion()
    optimizer = build_optimizer(probe, TrainConfig())
    augment = augmentation or TrainAugmentation.default(False, False)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        batch = collate([dataset[(i * batch_size + j) % len(dataset)] for j in range(batch_size)])
        batch = augment(batch, torch.Generator().manual_seed(i))
        losses = _losses(_forward(probe, batch, precision), batch, criterion, 1.0)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 35.0)
        optimizer.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def _nan_message(
    what: str, value: float, step: int, where: dict | list, path: Path, saved: int | None
) -> str:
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


# ------------------------------------------------------------------------------------------- inference


def _lidar2global(meta: Mapping[str, Any]) -> np.ndarray | None:
    if "ego2global" not in meta or "lidar2ego" not in meta:
        return None
    return np.asarray(meta["ego2global"], dtype=np.float64) @ np.asarray(meta["lidar2ego"], dtype=np.float64)


def _ego_position(meta: Mapping[str, Any], frame: str) -> list[float]:
    """The ego (vehicle) origin in the result frame: what the metric measures class ranges from."""
    if frame == "global":
        return np.asarray(meta["ego2global"], dtype=np.float64)[:3, 3].tolist()
    lidar2ego = np.asarray(meta.get("lidar2ego", np.eye(4)), dtype=np.float64)
    return (-lidar2ego[:3, :3].T @ lidar2ego[:3, 3]).tolist()


def _check_frame(frame: str) -> None:
    if frame not in ("lidar", "global"):
        raise ValueError(f"frame: expected 'lidar' or 'global', got {frame!r}")


def _to_dicts(
    det: Mapping[str, torch.Tensor], meta: Mapping[str, Any], frame: str, ego_translation: bool
) -> list[dict[str, Any]]:
    token = meta["sample_token"]
    if frame == "global":
        transform = _lidar2global(meta)
        if transform is None:
            raise ValueError(f"sample {token!r}: frame='global' needs meta 'lidar2ego' and 'ego2global'")
    else:
        transform = None
    dicts = boxes_to_result_dicts(det["boxes"], det["scores"], det["labels"], transform, sample_token=token)
    if ego_translation:
        ego = _ego_position(meta, frame)
        for d in dicts:
            d["ego_translation"] = ego
    return dicts


def _loader(dataset: Any, batch_size: int, num_workers: int) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=num_workers
    )


@torch.no_grad()
def _infer(
    model: nn.Module,
    dataset: Any,
    batch_size: int,
    max_num: int,
    all_layers: bool,
    num_workers: int,
    progress: bool,
    post_center_range: Sequence[float] | None,
) -> Iterator[tuple[dict[str, Any], list[dict[str, torch.Tensor]], dict[str, Any]]]:
    """Per sample: (meta, decoded detections per layer (last only unless all_layers), sample extras)."""
    was_training = model.training
    model.eval()
    try:
        for batch in tqdm(_loader(dataset, batch_size, num_workers), disable=not progress, desc="inference"):
            outputs = model(batch["images"], batch["lidar2img"], batch["image_size"])
            chosen = outputs if all_layers else outputs[-1:]
            per_layer = [
                decode_predictions(o["cls_logits"], o["box_code"], max_num, None, post_center_range)
                for o in chosen
            ]
            for b, meta in enumerate(batch["meta"]):
                extras = {
                    "gt_boxes": batch["gt_boxes"][b],
                    "gt_labels": batch["gt_labels"][b],
                    "gt_attributes": batch["gt_attributes"][b],
                    "lidar2img": batch["lidar2img"][b],
                    "image_size": batch["image_size"],
                }
                yield meta, [layer[b] for layer in per_layer], extras
    finally:
        model.train(was_training)


def predict(
    model: nn.Module,
    dataset: Any,
    batch_size: int = 1,
    *,
    frame: str = "lidar",
    max_num: int = 300,
    ego_translation: bool | None = None,
    num_workers: int = 0,
    progress: bool = False,
) -> dict[str, list[dict[str, Any]]]:
    """``{sample_token: [result dict]}`` of the last decoder layer (NMS-free decode, top ``max_num``).

    ``frame="lidar"``: boxes in the LIDAR_TOP frame, with ``ego_translation`` (the ego origin in that frame)
    for `detr3d.evaluation.metric.evaluate`; ``frame="global"``: converted with meta ``ego2global @ lidar2ego`` for
    nuScenes submission files (no ``ego_translation`` unless asked: the devkit computes its own).
    """
    _check_frame(frame)
    with_ego = (frame == "lidar") if ego_translation is None else ego_translation
    results = {}
    for meta, dets, _ in _infer(
        model, dataset, batch_size, max_num, False, num_workers, progress, POST_CENTER_RANGE
    ):
        results[meta["sample_token"]] = _to_dicts(dets[-1], meta, frame, with_ego)
    return results


def _gt_dicts(
    boxes: torch.Tensor, labels: torch.Tensor, attributes: torch.Tensor, meta: Mapping[str, Any], frame: str
) -> list[dict[str, Any]]:
    """Ground-truth result dicts of one sample, with num_pts / num_cams_visible when meta has them."""
    token = meta["sample_token"]
    transform = _lidar2global(meta) if frame == "global" else None
    if frame == "global" and transform is None:
        raise ValueError(f"sample {token!r}: frame='global' needs meta 'lidar2ego' and 'ego2global'")
    dicts = boxes_to_result_dicts(
        boxes, torch.zeros(len(boxes)), labels, transform, attributes=attributes, sample_token=token
    )
    ego = _ego_position(meta, frame)
    extra = {key: np.asarray(meta[key]).tolist() for key in ("num_pts", "num_cams_visible") if key in meta}
    for i, d in enumerate(dicts):
        del d["detection_score"]
        d["ego_translation"] = ego
        for key, values in extra.items():
            d[key] = int(values[i])
    return dicts


def ground_truth(dataset: Any, frame: str = "lidar") -> dict[str, list[dict[str, Any]]]:
    """``{sample_token: [result dict]}`` of the dataset's gt boxes, with ``num_pts`` (the metric drops boxes
    with 0), ``num_cams_visible`` when the sample's meta has them, and ``ego_translation`` in ``frame``.

    Iterates the full samples (the pixel counts come from rendering); use the gt that `evaluate_model`
    collects on its inference pass to avoid a second pass.
    """
    _check_frame(frame)
    out = {}
    for i in range(len(dataset)):
        s = dataset[i]
        out[s["meta"]["sample_token"]] = _gt_dicts(
            s["gt_boxes"], s["gt_labels"], s["gt_attributes"], s["meta"], frame
        )
    return out


def cameras_seeing(
    centres: np.ndarray | torch.Tensor,
    lidar2img: np.ndarray | torch.Tensor,
    image_size: Sequence[int],
    eps: float = 1e-5,
) -> np.ndarray:
    """(K,) how many cameras see each lidar-frame centre ``(K, 3)``: depth > eps and the projection inside
    the ``image_size`` (h, w) picture of ``lidar2img`` ``(N, 4, 4)``."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    mats = np.asarray(lidar2img, dtype=np.float64)
    homo = np.concatenate([c, np.ones((len(c), 1))], axis=1)
    proj = np.einsum("nij,kj->nki", mats, homo)  # (N, K, 4)
    depth = proj[..., 2]
    safe = np.where(depth > eps, depth, 1.0)
    u, v = proj[..., 0] / safe, proj[..., 1] / safe
    h, w = image_size
    inside = (depth > eps) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return inside.sum(axis=0)


def evaluate_model(
    model: nn.Module,
    dataset: Any,
    batch_size: int = 1,
    *,
    per_layer: bool = False,
    overlap: bool = False,
    overlap_gt: str = "auto",
    max_num: int = 300,
    num_workers: int = 0,
    progress: bool = False,
    eval_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The nuScenes metric (`detr3d.evaluation.metric.evaluate`, lidar frame) of the last decoder layer on ``dataset``.

    One inference pass; the ground truth comes from the same samples. Extra keys:
    ``per_layer`` (when asked): a list of metric dicts, one per decoder layer (DETR3D Table 2);
    ``overlap`` (when asked): the metric on boxes whose centres at least 2 cameras see (DETR3D Table 4).
    Predictions qualify by projecting their centres with the sample's lidar2img into the unpadded image;
    ground truth by meta ``num_cams_visible >= 2`` (cameras with visible pixels of the box) when
    ``overlap_gt="auto"`` and the meta has it, else (or with ``overlap_gt="centre"``) by the same
    projection. Also ``num_samples``.
    """
    if overlap_gt not in ("auto", "centre"):
        raise ValueError(f"overlap_gt: expected 'auto' or 'centre', got {overlap_gt!r}")
    kwargs = dict(eval_kwargs or {})
    gt: dict[str, list] = {}
    layers: list[dict[str, list]] = []
    for meta, dets, extras in _infer(
        model, dataset, batch_size, max_num, per_layer, num_workers, progress, POST_CENTER_RANGE
    ):
        token = meta["sample_token"]
        gt[token] = _gt_dicts(extras["gt_boxes"], extras["gt_labels"], extras["gt_attributes"], meta, "lidar")
        if not layers:
            layers = [{} for _ in dets]
        for i, det in enumerate(dets):
            layers[i][token] = _to_dicts(det, meta, "lidar", True)
        if overlap:  # centre visibility, vectorised per sample, kept on the dicts for the subset filter
            size = tuple(meta.get("image_size_unpadded", extras["image_size"]))
            for dicts, boxes in ((gt[token], extras["gt_boxes"]), (layers[-1][token], dets[-1]["boxes"])):
                counts = cameras_seeing(np.asarray(boxes)[:, :3], extras["lidar2img"], size)
                for d, count in zip(dicts, counts.tolist(), strict=True):
                    d["num_cams_centre"] = count
    result = evaluate(gt, layers[-1], **kwargs)
    result["num_samples"] = len(gt)
    if per_layer:
        result["per_layer"] = [evaluate(gt, preds, **kwargs) for preds in layers]
    if overlap:

        def gt_keep(token: str, box: Mapping) -> bool:
            if overlap_gt == "auto" and "num_cams_visible" in box:
                return box["num_cams_visible"] >= 2
            return box["num_cams_centre"] >= 2

        def pred_keep(token: str, box: Mapping) -> bool:
            return box["num_cams_centre"] >= 2

        result["overlap"] = evaluate_subset(gt, layers[-1], gt_keep, pred_keep, **kwargs)
    return result
