"""The ``detr3d`` command: ``train``, ``evaluate``, ``predict`` and ``demo`` on the embedded dataset.

``main(argv)`` returns the exit code (0 success, 2 bad input such as a missing or corrupt checkpoint,
3 training diverged), so it also runs in-process (tests). Checkpoints are ``DIR/last.pth`` files written by
`detr3d.engine.train`; they carry the model and dataset configuration, so ``evaluate`` and ``predict`` only
need ``--checkpoint``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from detr3d import nuscenes_cli
from detr3d.datasets.synthetic import DEFAULT_NUM_SAMPLES, SyntheticNuScenes
from detr3d.engine import (
    PRECISIONS,
    CheckpointError,
    ModelConfig,
    NonFiniteLossError,
    TrainConfig,
    build_model,
    evaluate_model,
    load_checkpoint,
    predict,
    seconds_per_step,
    train,
)
from detr3d.evaluation.metric import format_table
from detr3d.training import distributed

__all__ = ["main"]

SUBMISSION_META = {
    "use_camera": True,
    "use_lidar": False,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}
DEFAULT_IMAGE_SCALE = 0.14  # SyntheticNuScenes' default
#: The demo's image scale: 320x180 images (padded 320x192) where the CPU computes bfloat16 natively (a step
#: then costs about what 160x90 costs in float32, and objects have 4x the pixels: mAP after 8 minutes 0.019
#: against 0.012), else 160x90 (padded 160x96), ~2x the steps of the dataset's default 0.14 in the same time.
DEMO_IMAGE_SCALE = 0.1
DEMO_IMAGE_SCALE_BF16 = 0.2
#: The demo's training defaults (measured on the 2-core box with short runs): from scratch the
#: backbone gets the full lr, a higher lr (1e-3) and a short warm-up leave DETR's class-prior phase sooner,
#: and no augmentation (GridMask/photometric distortion slow early learning; ``--augment`` turns it on).
DEMO_TRAIN: dict[str, Any] = {
    "checkpoint_every": 200,
    "backbone_lr_mult": 1.0,
    "lr": 1e-3,
    "warmup_steps": 50,
    "photometric": False,
    "grid_mask": False,
}


class UsageError(ValueError):
    """A bad combination of arguments; reported as ``detr3d: error: ...``, exit code 2."""


# --------------------------------------------------------------------------------------------- helpers


def _auto_threads() -> int:
    """Intra-op threads: the cores not already busy (1-minute load average), at least 1.

    On a shared machine oversubscription is very costly for PyTorch's OpenMP kernels (measured on the
    2-core dev box under load 5: one thread 0.8 s/step, two threads 4-17 s/step).
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = 0.0
    # torchrun's processes on this machine share its cores (and each other's load is not yet visible).
    local_world = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1))
    if local_world > 1:
        return max(1, cores // local_world)
    return max(1, min(cores, int(cores - load + 0.5)))


def _set_threads(threads: int | None) -> int:
    n = threads if threads else _auto_threads()
    torch.set_num_threads(n)
    return n


def _write_json(path: Path, obj: Any) -> None:
    """JSON with NaN as null (strict JSON), written atomically."""
    from detr3d.engine import _json_safe

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(_json_safe(obj), f, indent=1, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)


def _dataset(split: str, num_samples: int | None, image_scale: float, seed: int) -> SyntheticNuScenes:
    return SyntheticNuScenes(split, num_samples=num_samples, image_scale=image_scale, seed=seed)


def _dataset_of(
    args: argparse.Namespace, split: str, num_samples: int | None, image_scale: float | None, seed: int
) -> Any:
    """The embedded dataset, or with ``--data nuscenes`` the nuScenes root's split (image_scale None: as stored)."""
    if getattr(args, "data", "synthetic") == "nuscenes":
        return nuscenes_cli.dataset_from_args(args, split, image_scale)
    return _dataset(split, num_samples, image_scale or DEFAULT_IMAGE_SCALE, seed)


def _model_from_checkpoint(path: str) -> tuple[torch.nn.Module, dict[str, Any]]:
    ckpt = load_checkpoint(path)
    if not ckpt.get("model_config"):
        raise CheckpointError(f"checkpoint {path!r}: has no model_config; cannot rebuild the model")
    try:
        model = build_model(ckpt["model_config"])
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, ValueError, TypeError) as err:
        raise CheckpointError(
            f"checkpoint {path!r}: the weights do not fit its model_config ({err})"
        ) from err
    return model.eval(), ckpt


def _eval_dataset(args: argparse.Namespace, ckpt: dict[str, Any]) -> SyntheticNuScenes:
    info = ckpt.get("dataset") or {}
    scale = args.image_scale if args.image_scale is not None else info.get("image_scale", DEFAULT_IMAGE_SCALE)
    seed = args.seed if args.seed is not None else info.get("seed", 0)
    if getattr(args, "data", "synthetic") == "nuscenes":
        scale = args.image_scale if args.image_scale is not None else info.get("image_scale")
    return _dataset_of(args, args.split, args.num_samples, scale, seed)


def _summary_line(result: dict[str, Any]) -> str:
    car = result["per_class"]["car"]
    return f"mAP {result['mAP']:.4f}  NDS {result['NDS']:.4f}  car AP@2m {car['AP@2.0']:.4f}"


def _print_result(result: dict[str, Any]) -> None:
    print(format_table(result))
    if "per_layer" in result:
        print("\nPer decoder layer:")
        for i, r in enumerate(result["per_layer"]):
            print(f"  layer {i}: {_summary_line(r)}")
    if "overlap" in result:
        print("\nOverlap region (centres seen by >= 2 cameras):")
        print(format_table(result["overlap"]))
    print(f"\n{_summary_line(result)}  ({result['num_samples']} samples)")


# ----------------------------------------------------------------------------------------- arguments


def _add_model_args(p: argparse.ArgumentParser) -> None:
    demo = ModelConfig.cpu_demo()
    g = p.add_argument_group("model (defaults: the CPU configuration, ResNet-18 from scratch)")
    g.add_argument(
        "--depth", type=int, choices=(18, 34, 50, 101), help=f"ResNet depth (default {demo.depth})"
    )
    g.add_argument("--queries", type=int, help=f"object queries (default {demo.num_queries})")
    g.add_argument("--layers", type=int, help=f"decoder layers (default {demo.num_layers})")
    g.add_argument("--embed-dims", type=int, help=f"feature/query width (default {demo.embed_dims})")
    g.add_argument(
        "--proposal-queries",
        type=int,
        help=f"extra queries from the dense head's peaks (default {demo.proposal_queries}; 0: the paper's)",
    )


def _add_train_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("training")
    g.add_argument(
        "--image-scale",
        type=float,
        help=f"dataset image scale (default {DEFAULT_IMAGE_SCALE}; demo {DEMO_IMAGE_SCALE_BF16} with native "
        f"bfloat16, else {DEMO_IMAGE_SCALE})",
    )
    g.add_argument("--num-samples", type=int, help=f"train samples (default {DEFAULT_NUM_SAMPLES['train']})")
    g.add_argument("--batch-size", type=int, help="samples per step (default 1)")
    g.add_argument("--lr", type=float, help=f"learning rate (default 2e-4; demo {DEMO_TRAIN['lr']:g})")
    g.add_argument(
        "--backbone-lr-mult", type=float, help="backbone lr multiplier (default 1.0: from scratch)"
    )
    g.add_argument(
        "--warmup-steps",
        type=int,
        help=f"linear warm-up steps (default min(500, steps / 10); demo {DEMO_TRAIN['warmup_steps']})",
    )
    g.add_argument("--seed", type=int, help="seed of the data order, augmentation and init (default 0)")
    g.add_argument("--num-workers", type=int, help="DataLoader workers (default 0)")
    g.add_argument("--log-every", type=int, help="steps between log.jsonl lines (default 10)")
    g.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (default 200)")
    g.add_argument(
        "--no-augment", action="store_true", help="no photometric distortion or GridMask (the demo's default)"
    )
    g.add_argument("--augment", action="store_true", help="demo: photometric distortion and GridMask on")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.add_argument(
        "--precision",
        choices=PRECISIONS,
        help="float32 (default) or bfloat16: CPU autocast of the forward (the sampling op and losses in float32)",
    )
    g.add_argument(
        "--tensorboard", action="store_true", help="also write TensorBoard scalars to OUT/tensorboard"
    )


def _add_threads(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: the idle cores)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="detr3d", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train on the embedded dataset (train split)")
    p.add_argument("--out", default="runs/train", help="run directory: last.pth, log.jsonl")
    p.add_argument("--steps", type=int, help="total optimiser steps (the schedule length; default 2000)")
    p.add_argument("--time-budget", type=float, help="stop (and save) after this many seconds of training")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pth (its model and config)")
    p.add_argument(
        "--config",
        help="JSON config (a file or a shipped name: demo, detr3d_r50_nuscenes, detr3d_r101_nuscenes); "
        "it gives the defaults, explicit flags override it",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value (JSON literal, else a string), e.g. model.num_queries=300; repeatable",
    )
    p.add_argument(
        "--split",
        help="training split (embedded data: train; nuScenes: an official split, default mini_train)",
    )
    _add_model_args(p)
    _add_train_args(p)
    _add_threads(p)

    for name, text in (("evaluate", "the nuScenes metric of a checkpoint"), ("predict", "a submission file")):
        p = sub.add_parser(name, help=text)
        p.add_argument("--checkpoint", required=True, help="a last.pth written by train/demo")
        p.add_argument("--split", default="val", help="train/val (embedded) or an official nuScenes split")
        p.add_argument("--num-samples", type=int, help="samples of the split (default: all)")
        p.add_argument("--image-scale", type=float, help="default: the checkpoint's training scale")
        p.add_argument("--seed", type=int, help="dataset seed (default: the checkpoint's)")
        p.add_argument("--batch-size", type=int, default=1)
        p.add_argument("--max-num", type=int, default=300, help="boxes kept per sample (NMS-free top-k)")
        _add_threads(p)
    sub.choices["evaluate"].add_argument("--per-layer", action="store_true", help="every decoder layer too")
    sub.choices["evaluate"].add_argument("--overlap", action="store_true", help="the >= 2 cameras subset too")
    sub.choices["evaluate"].add_argument(
        "--overlap-gt",
        default="auto",
        choices=("auto", "centre"),
        help="gt in the subset: auto = seen (pixels) by >= 2 cameras when known, centre = centre projection",
    )
    sub.choices["evaluate"].add_argument(
        "--output", help="metrics JSON (default: CHECKPOINT_DIR/metrics_SPLIT.json)"
    )
    sub.choices["predict"].add_argument("--output", default="results.json", help="nuScenes submission JSON")
    sub.choices["predict"].add_argument(
        "--frame", default="global", choices=("global", "lidar"), help="global for nuScenes submissions"
    )

    p = sub.add_parser("demo", help="train within a time budget, then evaluate on the val split")
    p.add_argument("--minutes", type=float, default=20.0, help="training time budget (default 20)")
    p.add_argument("--out", default="runs/demo", help="run directory: last.pth, log.jsonl, metrics.json")
    p.add_argument("--val-samples", type=int, help=f"val samples (default {DEFAULT_NUM_SAMPLES['val']})")
    _add_model_args(p)
    _add_train_args(p)
    _add_threads(p)
    _add_visualize_parser(sub)
    nuscenes_cli.add_subcommands(sub)
    for name in ("train", "evaluate", "predict", "visualize"):
        nuscenes_cli.add_dataset_args(sub.choices[name])  # --data/--root/--version/--normalization
    return parser


def _model_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The model settings given explicitly on the command line."""
    return {
        key: value
        for key, value in (
            ("depth", args.depth),
            ("num_queries", args.queries),
            ("num_layers", args.layers),
            ("embed_dims", args.embed_dims),
            ("proposal_queries", args.proposal_queries),
        )
        if value is not None
    }


def _model_config(args: argparse.Namespace) -> ModelConfig:
    return ModelConfig.cpu_demo(**_model_flags(args))


def _train_config(args: argparse.Namespace, base: dict[str, Any], total_steps: int | None) -> TrainConfig:
    """TrainConfig from ``base`` (a stored config or the defaults) with the explicitly given flags on top."""
    values = dict(base)
    if total_steps is not None:
        values["total_steps"] = total_steps
    for flag, key in (
        ("batch_size", "batch_size"),
        ("lr", "lr"),
        ("backbone_lr_mult", "backbone_lr_mult"),
        ("warmup_steps", "warmup_steps"),
        ("seed", "seed"),
        ("num_workers", "num_workers"),
        ("log_every", "log_every"),
        ("checkpoint_every", "checkpoint_every"),
        ("precision", "precision"),
    ):
        if getattr(args, flag) is not None:
            values[key] = getattr(args, flag)
    if "warmup_steps" not in values:
        values["warmup_steps"] = min(500, max(1, values["total_steps"] // 10))
    if args.no_augment and args.augment:
        raise UsageError("--augment and --no-augment: give one of them")
    if args.no_augment:
        values["photometric"] = values["grid_mask"] = False
    if args.augment:
        values["photometric"] = values["grid_mask"] = True
    if args.tensorboard:
        values["tensorboard"] = True
    values["progress"] = not args.quiet
    return TrainConfig.from_dict(values)


def _check_positive(args: argparse.Namespace, names: Sequence[str]) -> None:
    for name in names:
        value = getattr(args, name, None)
        if value is not None and not value > 0:
            raise UsageError(f"--{name.replace('_', '-')}: expected a positive number, got {value}")


# ------------------------------------------------------------------------------------------ commands


def _cmd_train(args: argparse.Namespace) -> int:
    _check_positive(args, ("steps", "time_budget", "image_scale", "num_samples", "batch_size", "lr"))
    if getattr(args, "config", None) or getattr(args, "set", None):
        return _cmd_train_config(args)
    out = Path(args.out)
    if args.resume:
        ckpt = load_checkpoint(out / "last.pth")
        stored_model = ckpt.get("model_config")
        if not stored_model:
            raise CheckpointError(f"checkpoint {str(out / 'last.pth')!r}: has no model_config")
        clash = {
            k: (v, stored_model.get(k)) for k, v in _model_flags(args).items() if stored_model.get(k) != v
        }
        if clash:
            raise UsageError(f"--resume: the checkpoint's model differs from the flags {clash}; drop them")
        model_cfg = ModelConfig.from_dict(stored_model)
        cfg = _train_config(args, ckpt["train_config"], args.steps)
        info = ckpt.get("dataset") or {}
        scale = args.image_scale or info.get("image_scale", DEFAULT_IMAGE_SCALE)
        num_samples = args.num_samples or info.get("num_samples")
        del ckpt
    else:
        model_cfg = _model_config(args)
        # The CLI's model is trained from scratch: the backbone gets the full learning rate by default.
        cfg = _train_config(args, {"checkpoint_every": 200, "backbone_lr_mult": 1.0}, args.steps or 2000)
        scale, num_samples = args.image_scale or DEFAULT_IMAGE_SCALE, args.num_samples
    nuscenes = getattr(args, "data", "synthetic") == "nuscenes"
    split = args.split or ("mini_train" if nuscenes else "train")
    dataset = _dataset_of(args, split, num_samples, args.image_scale if nuscenes else scale, cfg.seed)
    torch.manual_seed(cfg.seed)
    model = build_model(model_cfg)
    if distributed.context().is_main:  # under torchrun, one writer
        _write_run_config(args, out, model_cfg, cfg, dataset, split)
    summary = train(
        model, dataset, cfg, out, resume=args.resume, time_budget_s=args.time_budget, model_config=model_cfg
    )
    print(
        f"step {summary['step']}/{cfg.total_steps} ({summary['reason']}), loss {summary['loss']:.4f}, "
        f"{summary['samples_per_s']:.2f} samples/s; checkpoint {summary['checkpoint']}"
    )
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    _check_positive(args, ("num_samples", "image_scale", "batch_size", "max_num"))
    model, ckpt = _model_from_checkpoint(args.checkpoint)
    dataset = _eval_dataset(args, ckpt)
    result = evaluate_model(
        model,
        dataset,
        args.batch_size,
        per_layer=args.per_layer,
        overlap=args.overlap,
        overlap_gt=args.overlap_gt,
        max_num=args.max_num,
        progress=True,
    )
    result["checkpoint"] = {"path": str(args.checkpoint), "step": ckpt.get("step")}
    result["dataset"] = {"split": args.split, "num_samples": len(dataset), "image_scale": dataset.image_scale}
    _print_result(result)
    output = Path(args.output) if args.output else Path(args.checkpoint).parent / f"metrics_{args.split}.json"
    _write_json(output, result)
    print(f"metrics written to {output}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    _check_positive(args, ("num_samples", "image_scale", "batch_size", "max_num"))
    if args.max_num > 500:
        raise UsageError("--max-num: nuScenes submissions allow at most 500 boxes per sample")
    model, ckpt = _model_from_checkpoint(args.checkpoint)
    dataset = _eval_dataset(args, ckpt)
    results = predict(model, dataset, args.batch_size, frame=args.frame, max_num=args.max_num, progress=True)
    if getattr(args, "data", "synthetic") == "nuscenes":
        nuscenes_cli.write_submission(results, args.output, sample_tokens=dataset.sample_tokens)
    else:
        _write_json(Path(args.output), {"meta": dict(SUBMISSION_META), "results": results})
    print(f"{sum(len(v) for v in results.values())} boxes of {len(results)} samples written to {args.output}")
    return 0


def demo_precision() -> str:
    """bfloat16 autocast where the CPU computes bfloat16 natively (AVX512-BF16 or AMX: measured 1.3x per
    step at the demo's image size and 2.2x at twice the size), else float32 (emulated bfloat16 is slower)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            flags = f.read()
    except OSError:
        return "float32"
    return "bfloat16" if ("avx512_bf16" in flags or "amx_bf16" in flags) else "float32"


def demo_image_scale(precision: str) -> float:
    """The demo's image scale for a training precision (see DEMO_IMAGE_SCALE_BF16)."""
    return DEMO_IMAGE_SCALE_BF16 if precision == "bfloat16" else DEMO_IMAGE_SCALE


def _cmd_demo(args: argparse.Namespace) -> int:
    _check_positive(args, ("minutes", "image_scale", "num_samples", "val_samples", "batch_size", "lr"))
    out = Path(args.out)
    model_cfg = _model_config(args)
    precision = args.precision or demo_precision()
    scale = args.image_scale or demo_image_scale(precision)
    seed = args.seed or 0
    train_set = _dataset("train", args.num_samples, scale, seed)
    val_set = _dataset("val", args.val_samples, scale, seed)
    torch.manual_seed(seed)
    model = build_model(model_cfg)
    budget = args.minutes * 60.0
    cfg = _train_config(args, {**DEMO_TRAIN, "precision": precision}, None)
    per_step = seconds_per_step(model, train_set, cfg.batch_size, precision=cfg.precision)
    steps = max(1, int(budget / per_step))
    cfg = dataclasses.replace(cfg, total_steps=steps)
    proposals = f" + {model_cfg.proposal_queries} proposal" if model_cfg.proposal_queries else ""
    print(
        f"demo: {model_cfg.depth}-layer ResNet, {model_cfg.num_queries}{proposals} queries, "
        f"{model_cfg.num_layers} layers, "
        f"images {train_set.image_size}, {cfg.precision}, {torch.get_num_threads()} threads; "
        f"~{per_step:.2f} s/step -> schedule of ~{steps} steps for {args.minutes:g} min (refitted as it runs)"
    )
    summary = train(
        model, train_set, cfg, out, time_budget_s=budget, model_config=model_cfg, fit_schedule_to_budget=True
    )
    cfg = dataclasses.replace(cfg, total_steps=summary["total_steps"])
    print(
        f"trained {summary['step']} steps ({summary['samples_seen']} samples, {summary['reason']}) in "
        f"{summary['train_s'] / 60:.1f} min: {summary['samples_per_s']:.2f} samples/s"
    )
    result = evaluate_model(model, val_set, per_layer=True, progress=not args.quiet)
    result["train"] = summary
    result["model_config"] = asdict(model_cfg)
    result["train_config"] = asdict(cfg)
    _print_result(result)
    _write_json(out / "metrics.json", result)
    print(f"checkpoint {summary['checkpoint']}, metrics {out / 'metrics.json'}")
    return 0


# ------------------------------------------------------------------------- train --config, visualize


def _explicit(args: argparse.Namespace, name: str, default: Any = None) -> bool:
    """Whether flag ``name`` was given (its value differs from the parser default)."""
    return getattr(args, name, default) != default


def _write_run_config(
    args: argparse.Namespace, out: Path, model_cfg: ModelConfig, cfg: TrainConfig, dataset: Any, split: str
) -> None:
    """OUT/config.json: the resolved configuration of a flags-only run (``train --config`` reads it back)."""
    from detr3d.config import CONFIG_NAME, Config, DataConfig, RunConfig, save_config

    nuscenes = getattr(args, "data", "synthetic") == "nuscenes"
    scale = getattr(dataset, "image_scale", None)
    data = DataConfig(
        dataset="nuscenes" if nuscenes else "synthetic",
        root=getattr(args, "root", None),
        version=getattr(args, "version", None) or "v1.0-mini",
        split=split,
        image_scale=float(scale) if scale is not None else None,
        num_samples=None if nuscenes else len(dataset),
        normalization=getattr(args, "normalization", None),
    )
    run = RunConfig(out=str(out), time_budget_s=args.time_budget, threads=args.threads or 0)
    save_config(Config(model_cfg, data, cfg, run), out / CONFIG_NAME)


def _cmd_train_config(args: argparse.Namespace) -> int:
    """``train --config FILE [--set K=V ...]``: the file (default the shipped demo.json) with the overrides
    gives the defaults; explicit flags win; the resolved config goes to OUT/config.json."""
    import dataclasses
    import math

    from detr3d.config import CONFIG_NAME, build_dataset, load_config, save_config

    if args.resume:
        raise UsageError("--config/--set: not with --resume (a resumed run keeps its checkpoint's config)")
    conf = load_config(args.config or "demo", args.set)
    model_cfg = dataclasses.replace(conf.model, **_model_flags(args))
    data_flags = {
        "dataset": args.data if _explicit(args, "data", "synthetic") else None,
        "root": args.root,
        "version": args.version if _explicit(args, "version", "v1.0-mini") else None,
        "split": args.split,
        "image_scale": args.image_scale,
        "num_samples": args.num_samples,
        "normalization": args.normalization,
    }
    data = dataclasses.replace(conf.data, **{k: v for k, v in data_flags.items() if v is not None})
    cfg = _train_config(args, dataclasses.asdict(conf.train), args.steps)
    cfg = dataclasses.replace(cfg, progress=conf.train.progress and not args.quiet)
    dataset = build_dataset(data, seed=cfg.seed)
    if conf.run.epochs is not None and args.steps is None:
        steps = max(1, math.ceil(conf.run.epochs * len(dataset) / cfg.batch_size))
        cfg = dataclasses.replace(cfg, total_steps=steps)
    run = dataclasses.replace(
        conf.run,
        out=args.out if _explicit(args, "out", "runs/train") else conf.run.out,
        time_budget_s=args.time_budget if args.time_budget is not None else conf.run.time_budget_s,
        threads=args.threads or conf.run.threads,
    )
    if run.threads and not args.threads:
        torch.set_num_threads(run.threads)
    conf = dataclasses.replace(conf, model=model_cfg, data=data, train=cfg, run=run)
    out = Path(run.out)
    out.mkdir(parents=True, exist_ok=True)
    if distributed.context().is_main:  # under torchrun, one writer
        save_config(conf, out / CONFIG_NAME)
    torch.manual_seed(cfg.seed)
    model = build_model(model_cfg)
    summary = train(model, dataset, cfg, out, time_budget_s=run.time_budget_s, model_config=model_cfg)
    print(
        f"step {summary['step']}/{cfg.total_steps} ({summary['reason']}), loss {summary['loss']:.4f}, "
        f"{summary['samples_per_s']:.2f} samples/s; checkpoint {summary['checkpoint']}, "
        f"config {out / CONFIG_NAME}"
    )
    return 0


def _add_visualize_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("visualize", help="PNGs of one sample: BEV per decoder layer and the six cameras")
    p.add_argument("--checkpoint", required=True, help="a last.pth written by train/demo")
    p.add_argument("--split", default="val", help="train/val (embedded) or an official nuScenes split")
    p.add_argument("--index", type=int, default=0, help="sample index in the split (default 0)")
    p.add_argument("--out-dir", default="viz", help="output folder (default viz/)")
    p.add_argument("--score-threshold", type=float, default=0.3, help="boxes drawn from this score (0.3)")
    p.add_argument("--max-num", type=int, default=300, help="boxes decoded per layer (NMS-free top-k)")
    p.add_argument("--layer", type=int, default=-1, help="decoder layer of the camera view (default last)")
    p.add_argument("--bev-range", type=float, default=51.2, help="BEV half-width in metres (default 51.2)")
    p.add_argument("--dpi", type=float, default=100, help="resolution of the camera view (default 100)")
    p.add_argument("--bev-dpi", type=float, default=80, help="resolution of the BEV (default 80)")
    p.add_argument("--num-samples", type=int, help="samples of the split (default: all)")
    p.add_argument("--image-scale", type=float, help="default: the checkpoint's training scale")
    p.add_argument("--seed", type=int, help="dataset seed (default: the checkpoint's)")
    _add_threads(p)


def _cmd_visualize(args: argparse.Namespace) -> int:
    _check_positive(args, ("num_samples", "image_scale", "max_num", "bev_range", "dpi", "bev_dpi"))
    from detr3d.viz import visualize

    model, ckpt = _model_from_checkpoint(args.checkpoint)
    dataset = _eval_dataset(args, ckpt)
    if not -len(dataset) <= args.index < len(dataset):
        raise UsageError(f"--index: {args.index} out of range for {len(dataset)} samples of {args.split!r}")
    index = args.index % len(dataset)
    paths = visualize(
        model,
        dataset,
        index,
        args.out_dir,
        score_threshold=args.score_threshold,
        max_num=args.max_num,
        layer=args.layer,
        bev_range=args.bev_range,
        dpi=args.dpi,
        bev_dpi=args.bev_dpi,
        prefix=f"{args.split}_{index}",
    )
    print(f"bird's-eye view {paths['bev']}, camera view {paths['cameras']}")
    return 0


def _run_distributed(args: argparse.Namespace) -> int:
    """One rank of a `torchrun` job: join the process group, train, leave it (also on errors)."""
    if args.command != "train":
        raise UsageError(f"{args.command}: runs in one process; under torchrun only 'train' is distributed")
    ctx = distributed.init_from_env()
    try:
        if not ctx.is_main:  # one rank prints; the others keep quiet (their errors still reach stderr)
            with contextlib.redirect_stdout(io.StringIO()):
                return _cmd_train(args)
        return _cmd_train(args)
    finally:
        distributed.shutdown()


_COMMANDS = {"train": _cmd_train, "evaluate": _cmd_evaluate, "predict": _cmd_predict, "demo": _cmd_demo}
_COMMANDS["visualize"] = _cmd_visualize
_COMMANDS.update(nuscenes_cli.COMMANDS)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code. Under `torchrun`, ``train`` runs as one rank of a
    distributed job (detr3d.training.distributed); the other commands refuse to run with WORLD_SIZE > 1."""
    args = _parser().parse_args(argv)
    _set_threads(getattr(args, "threads", None))
    try:
        if distributed.world_size_from_env() > 1:
            return _run_distributed(args)
        return _COMMANDS[args.command](args)
    except (CheckpointError, UsageError) as err:
        print(f"detr3d: error: {err}", file=sys.stderr)
        return 2
    except NonFiniteLossError as err:
        print(f"detr3d: error: {err}", file=sys.stderr)
        return 3
    except (ImportError, FileNotFoundError) as err:  # a missing optional extra or data file
        print(f"detr3d: error: {err}", file=sys.stderr)
        return 2
    except ValueError as err:  # validation errors of datasets/configs: a message, not a traceback
        print(f"detr3d: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
