"""The ``detr3d`` command: flags in, library calls out.

``train`` and ``demo`` run a `Config` (a shipped or given JSON file, ``--set`` overrides, and flags that are
shorthands for config keys, `CONFIG_FLAGS`); ``demo`` is ``train --config demo`` followed by the evaluation
on the val split. ``evaluate``, ``predict`` and ``visualize`` read a checkpoint; ``prepare-synthetic-nuscenes``,
``nuscenes-eval`` and ``convert-checkpoint`` serve the nuScenes path; ``export`` writes an ONNX graph
(``predict --runtime`` and ``evaluate --runtime`` run it). ``main(argv)`` returns the exit code
(0 success, 2 bad input, 3 training diverged), so it also runs in-process.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from detr3d.config import (
    DATASETS,
    DEVICES,
    NORMALIZATIONS,
    PRECISIONS,
    Config,
    DataConfig,
    ModelConfig,
    load_config,
    section_from_dict,
    shipped_configs,
    threads_to_use,
)
from detr3d.convert import BOX_CONVENTIONS, convert_checkpoint_file
from detr3d.datasets.build import DEFAULT_SYNTHETIC_SCALE, build_dataset
from detr3d.datasets.export import export_nuscenes
from detr3d.datasets.rig import padded_size, scaled_image_size
from detr3d.evaluation.devkit import SUBMISSION_META, run_official_eval, summary_to_result, write_submission
from detr3d.evaluation.inference import evaluate_model, predict
from detr3d.evaluation.metric import format_table
from detr3d.io import check_output_path, write_json
from detr3d.training import distributed
from detr3d.training.checkpoint import CheckpointError, model_from_checkpoint, resolve_device, save_model
from detr3d.training.run import resume_config, run_training
from detr3d.training.step import NonFiniteLossError
from detr3d.viz import visualize
from detr3d_ops._messages import shown

__all__ = ["CONFIG_FLAGS", "main"]

#: Flags that are shorthands for config keys: (flag, type, key, help). ``--steps`` also clears
#: ``run.epochs`` and the schedule fitted to a time budget (a fixed length was asked for).
CONFIG_FLAGS: tuple[tuple[str, type, str, str], ...] = (
    ("--out", str, "run.out", "run directory: last.pth, log.jsonl, config.json"),
    ("--steps", int, "train.total_steps", "optimiser steps (a fixed schedule length)"),
    ("--time-budget", float, "run.time_budget_s", "stop (and save) after this many seconds of training"),
    ("--depth", int, "model.depth", "ResNet depth"),
    ("--queries", int, "model.num_queries", "learned object queries"),
    ("--layers", int, "model.num_layers", "decoder layers"),
    ("--embed-dims", int, "model.embed_dims", "feature / query width"),
    ("--num-proposals", int, "model.num_proposals", "queries from the dense head's peaks (0: the paper's)"),
    ("--split", str, "data.split", "training split (embedded: train; nuScenes: e.g. mini_train, train)"),
    ("--image-scale", float, "data.image_scale", "image scale of 1600x900"),
    ("--num-samples", int, "data.num_samples", "samples of the embedded training split"),
    ("--batch-size", int, "train.batch_size", "samples per step and process"),
    ("--lr", float, "train.lr", "learning rate"),
    ("--backbone-lr-mult", float, "train.backbone_lr_mult", "backbone learning-rate multiplier"),
    ("--warmup-steps", int, "train.warmup_steps", "linear warm-up steps"),
    ("--seed", int, "train.seed", "seed of the data order, augmentation and init"),
    ("--num-workers", int, "train.num_workers", "DataLoader workers"),
    ("--log-every", int, "train.log_every", "steps between log.jsonl lines"),
    ("--checkpoint-every", int, "train.checkpoint_every", "steps between checkpoints"),
    ("--precision", str, "train.precision", f"one of {PRECISIONS}: bfloat16 autocasts the forward"),
    ("--data", str, "data.dataset", f"one of {DATASETS}"),
    ("--root", str, "data.root", "nuScenes root (holds VERSION/, samples/, maps/)"),
    ("--version", str, "data.version", "nuScenes table folder, e.g. v1.0-mini"),
    (
        "--normalization",
        str,
        "model.normalization",
        f"one of {NORMALIZATIONS}: the input convention of the weights",
    ),
    ("--device", str, "run.device", f"one of {DEVICES}"),
)


class UsageError(ValueError):
    """A bad combination of arguments; reported as ``detr3d: error: ...``, exit code 2."""


def _add_threads(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--threads",
        type=int,
        help="torch threads: 0 is every core this process may use (its CPU affinity; under torchrun, "
        "divided among the local ranks), more than that is an error (default: train/demo the config's "
        "run.threads, the other commands 0)",
    )


# ------------------------------------------------------------------------------------------- train, demo


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value (JSON literal, else a string), e.g. model.num_queries=300; repeatable",
    )
    g = p.add_argument_group("shorthands for config keys (defaults: the config's)")
    for flag, kind, key, text in CONFIG_FLAGS:
        g.add_argument(flag, type=kind, dest=key, help=f"{text} ({key})")
    g.add_argument(
        "--skip-bad-samples",
        action="store_true",
        help="nuScenes: drop samples with missing images, replace undecodable ones (data.skip_bad_samples)",
    )
    g.add_argument("--cbgs", action="store_true", help="class-balanced grouping and sampling (data.cbgs)")
    g.add_argument("--augment", action="store_true", help="photometric distortion and GridMask on")
    g.add_argument("--no-augment", action="store_true", help="photometric distortion and GridMask off")
    g.add_argument(
        "--tensorboard", action="store_true", help="also write TensorBoard scalars to OUT/tensorboard"
    )
    _add_threads(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` values, then the shorthand flags given, as ``KEY=VALUE`` overrides (flags win)."""
    out = list(args.set)
    for _, _, key, _ in CONFIG_FLAGS:
        value = getattr(args, key)
        if value is not None:
            out.append(f"{key}={json.dumps(value)}")
    if getattr(args, "train.total_steps") is not None:  # a fixed length: neither epochs nor the budget fit
        out += ["run.epochs=null", "run.fit_schedule_to_budget=false"]
    if args.augment and args.no_augment:
        raise UsageError("--augment and --no-augment: give one of them")
    for flag, value in ((args.augment, "true"), (args.no_augment, "false")):
        if flag:
            out += [f"train.photometric={value}", f"train.grid_mask={value}"]
    if args.tensorboard:
        out.append("train.tensorboard=true")
    if args.skip_bad_samples:
        out.append("data.skip_bad_samples=true")
    if args.cbgs:
        out.append("data.cbgs=true")
    if args.threads is not None:
        out.append(f"run.threads={args.threads}")
    return out


def _training_config(args: argparse.Namespace, config_name: str, extra: Sequence[str] = ()) -> Config:
    """The config ``train`` / ``demo`` run: ``--config`` (else ``config_name``) or, with ``--resume``, the
    run's config.json, then ``extra`` and the flags. An error about a key that a shorthand flag set names
    the flag too, e.g. ``--image-scale (data.image_scale): expected ...``."""
    try:
        if getattr(args, "resume", False):
            if args.config:
                raise UsageError("--config: not with --resume (a resumed run keeps its config.json)")
            out = getattr(args, "run.out")
            out = load_config(config_name).run.out if out is None else out
            return resume_config(check_output_path(out, "--out", folder=True), [*_overrides(args), *extra])
        return load_config(getattr(args, "config", None) or config_name, [*extra, *_overrides(args)])
    except ValueError as err:
        given = {key: f"{flag} ({key})" for flag, _, key, _ in CONFIG_FLAGS if getattr(args, key) is not None}
        raise _naming_the_flag(err, given) from err


def _naming_the_flag(err: ValueError, names: dict[str, str]) -> ValueError:
    """``err``, its leading ``KEY: ...`` renamed ``names[KEY]: ...`` (e.g. ``--image-scale
    (data.image_scale)``): the user typed the flag, the config's check names the key."""
    key = str(err).partition(":")[0]
    return ValueError(f"{names[key]}{str(err)[len(key) :]}") if key in names else err


def _print_summary(summary: dict[str, Any], config: Config) -> None:
    print(
        f"step {summary['step']}/{summary['total_steps']} ({summary['reason']}), loss {summary['loss']:.4f}, "
        f"{summary['samples_per_s']:.2f} samples/s in {summary['train_s'] / 60:.1f} min; "
        f"checkpoint {summary['checkpoint']}, config {Path(config.run.out) / 'config.json'}"
    )


def _cmd_train(args: argparse.Namespace) -> int:
    config = _training_config(args, "demo")
    check_output_path(config.run.out, "--out", folder=True)
    _, summary, config = run_training(config, resume=args.resume, quiet=args.quiet)
    _print_summary(summary, config)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    extra = [f"run.time_budget_s={args.minutes * 60.0}"] if args.minutes is not None else []
    if args.val_samples is not None:
        extra.append(f"data.val_samples={args.val_samples}")
    config = _training_config(args, "demo", extra)
    check_output_path(config.run.out, "--out", folder=True)
    m, data = config.model, config.data
    print(
        f"demo (detr3d/configs/demo.json): ResNet-{m.depth}, {m.num_queries} + {m.num_proposals} proposal "
        f"queries, {m.num_layers} layers, image scale {data.image_scale}, {config.train.precision}, "
        f"{threads_to_use(config.run.threads, 'run.threads')} threads, "
        f"budget {config.run.time_budget_s or 0:.0f} s"
    )
    model, summary, config = run_training(config, quiet=args.quiet)
    _print_summary(summary, config)
    val = build_dataset(config.data, config.model.normalization, val=True, seed=config.train.seed)
    result = evaluate_model(model, val, per_layer=True, progress=not args.quiet)
    result.update(train=summary, config=config.to_dict())
    _print_result(result)
    path = write_json(Path(config.run.out) / "metrics.json", result)
    print(f"checkpoint {summary['checkpoint']}, metrics {path}")
    return 0


# ------------------------------------------------------------------------------ evaluate, predict, visualize


def _add_checkpoint_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="a last.pth written by train/demo, or a converted one")
    p.add_argument("--split", default="val", help="val/train (embedded) or an official nuScenes split")
    p.add_argument("--num-samples", type=int, help="samples of the embedded split (default: all)")
    p.add_argument("--image-scale", type=float, help="default: the checkpoint's")
    p.add_argument("--seed", type=int, help="embedded dataset seed (default: the checkpoint's)")
    p.add_argument("--max-num", type=int, default=300, help="boxes kept per sample (NMS-free top-k)")
    p.add_argument("--data", default="synthetic", choices=DATASETS, help="dataset (default synthetic)")
    p.add_argument("--root", help="nuScenes root (holds VERSION/, samples/, maps/)")
    p.add_argument("--version", default="v1.0-mini", help="nuScenes table folder (default v1.0-mini)")
    p.add_argument(
        "--normalization",
        choices=NORMALIZATIONS,
        help="the input convention of the weights: the checkpoint records it; a different value is an error",
    )
    p.add_argument("--device", default="cpu", choices=DEVICES, help="where the model runs (default cpu)")
    p.add_argument(
        "--skip-bad-samples",
        action="store_true",
        help="drop samples with missing images and replace undecodable ones (counted; default: an error)",
    )
    _add_threads(p)


def _add_runtime_args(p: argparse.ArgumentParser) -> None:
    """``--runtime`` / ``--onnx`` of ``predict`` and ``evaluate`` (read by `_predictor`)."""
    p.add_argument(
        "--runtime",
        default="torch",
        choices=("torch", "onnxruntime", "openvino", "aoti"),
        help="what runs the model: torch (the checkpoint, default) or the exported --onnx file, in batches "
        "of its batch size; the checkpoint still gives the dataset settings and normalisation",
    )
    p.add_argument(
        "--onnx",
        help="the file of detr3d export: the .onnx graph (--runtime onnxruntime/openvino) or, for --runtime "
        "aoti, the .pt2 package of --format aoti",
    )


def _predictor(args: argparse.Namespace) -> tuple[Any, dict[str, Any], int]:
    """(what runs the model, the checkpoint, the inference batch size): the checkpoint's model on
    ``--device`` in batches of 1, or with ``--runtime`` the ``--onnx`` graph (`RuntimeModel`, CPU) in batches
    of the graph's own batch size (the last partial batch is padded inside and the padding dropped)."""
    if args.runtime == "torch":
        if args.onnx is not None:
            raise UsageError("--onnx: give --runtime onnxruntime, openvino or aoti too")
        model, ckpt = _checkpoint_model(args)
        return model, ckpt, 1
    if args.onnx is None:
        raise UsageError(
            f"--runtime {args.runtime}: needs --onnx MODEL.onnx (written by detr3d export; for aoti the "
            "MODEL.pt2 of detr3d export --format aoti)"
        )
    if args.device != "cpu":
        raise UsageError(f"--device {args.device}: --runtime {args.runtime} runs on the CPU; drop --device")
    from detr3d.export.runtime import RuntimeModel

    _, ckpt = _checkpoint_model(args)  # the checks of the checkpoint and of --normalization, as for torch
    model = RuntimeModel(args.onnx, args.runtime, threads=torch.get_num_threads())
    return model, ckpt, model.batch_size or 1  # a symbolic batch (a graph not of detr3d export): 1


def _checked_positive(args: argparse.Namespace, names: Sequence[str]) -> None:
    """The flags ``names`` (dests), where given, are positive and fit int64 (they become sizes, indices)."""
    for name in names:
        value = getattr(args, name, None)
        if value is not None and not 0 < value < 2**63:
            raise UsageError(
                f"--{name.replace('_', '-')}: expected a positive number below 2**63, got {shown(value)}"
            )


def _recorded_normalization(ckpt: dict[str, Any]) -> str:
    """The input normalisation a checkpoint's model config records (its ModelConfig default if absent)."""
    return section_from_dict(ModelConfig, ckpt["model_config"], "model_config").normalization


def _checkpoint_model(args: argparse.Namespace) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The checkpoint's model on ``--device``; ``--normalization`` may only repeat what it records."""
    model, ckpt = model_from_checkpoint(args.checkpoint)
    recorded = _recorded_normalization(ckpt)
    if args.normalization is not None and args.normalization != recorded:
        raise UsageError(
            f"--normalization {args.normalization}: the checkpoint {args.checkpoint!r} records {recorded!r} "
            "(the convention its weights were trained with); drop the flag"
        )
    return model.to(resolve_device(args.device)), ckpt


def _eval_dataset(args: argparse.Namespace, ckpt: dict[str, Any]) -> Any:
    """The split to evaluate on: the flags, else what the checkpoint was trained on (image scale, seed),
    in the normalisation the checkpoint records."""
    _checked_positive(args, ("num_samples", "image_scale", "max_num"))
    info = ckpt.get("dataset") or {}
    nuscenes = args.data == "nuscenes"
    scale = args.image_scale or info.get("image_scale", None if nuscenes else DEFAULT_SYNTHETIC_SCALE)
    try:
        data = DataConfig(
            dataset=args.data,
            root=args.root,
            version=args.version,
            val_split=args.split,
            image_scale=scale,
            val_samples=args.num_samples,
            skip_bad_samples=args.skip_bad_samples,
        )
    except ValueError as err:
        given = {"image_scale": "--image-scale"} if args.image_scale is not None else {}
        raise _naming_the_flag(err, given) from err
    seed = args.seed if args.seed is not None else info.get("seed", 0)
    return build_dataset(data, _recorded_normalization(ckpt), val=True, seed=seed)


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


def _cmd_evaluate(args: argparse.Namespace) -> int:
    if args.per_layer and args.runtime != "torch":
        raise UsageError(
            f"--per-layer: not with --runtime {args.runtime} (the graph has the last layer only)"
        )
    model, ckpt, batch_size = _predictor(args)
    suffix = "" if args.runtime == "torch" else f"_{args.runtime}"
    default = Path(args.checkpoint).parent / f"metrics_{args.split}{suffix}.json"
    output = check_output_path(default if args.output is None else args.output, "--output")
    dataset = _eval_dataset(args, ckpt)
    result = evaluate_model(
        model,
        dataset,
        batch_size,
        per_layer=args.per_layer,
        overlap=args.overlap,
        overlap_gt=args.overlap_gt,
        max_num=args.max_num,
        progress=True,
    )
    result["checkpoint"] = {"path": str(args.checkpoint), "step": ckpt.get("step")}
    result["dataset"] = {"split": args.split, "num_samples": len(dataset), "image_scale": dataset.image_scale}
    if args.runtime != "torch":
        result["runtime"] = {"name": args.runtime, "onnx": str(args.onnx), "batch_size": batch_size}
    _print_result(result)
    write_json(output, result)
    print(f"metrics written to {output}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    if args.max_num > 500:
        raise UsageError("--max-num: nuScenes submissions allow at most 500 boxes per sample")
    check_output_path(args.output, "--output")
    model, ckpt, batch_size = _predictor(args)
    dataset = _eval_dataset(args, ckpt)
    results = predict(model, dataset, batch_size, frame=args.frame, max_num=args.max_num, progress=True)
    if args.data == "nuscenes":
        write_submission(results, args.output, sample_tokens=dataset.sample_tokens)
    else:
        write_json(args.output, {"meta": dict(SUBMISSION_META), "results": results})
    print(f"{sum(len(v) for v in results.values())} boxes of {len(results)} samples written to {args.output}")
    return 0


def _checkpoint_image_size(ckpt: dict[str, Any]) -> tuple[int, int]:
    """The padded (H, W) of the images a checkpoint was trained on (its dataset's image scale)."""
    scale = (ckpt.get("dataset") or {}).get("image_scale", DEFAULT_SYNTHETIC_SCALE)
    return padded_size(scaled_image_size(scale))


def _cmd_export(args: argparse.Namespace) -> int:
    from detr3d.export.onnx import MAX_BATCH

    out = check_output_path(args.out, "--out")
    if out.exists() and not args.force:
        raise UsageError(f"--out {str(out)!r}: exists; give --force to replace it")
    _checked_positive(args, ("max_num",))
    if not 1 <= args.batch_size <= MAX_BATCH:
        raise UsageError(
            f"--batch-size: expected a whole number from 1 to {MAX_BATCH}, got {args.batch_size}"
        )
    model, ckpt = model_from_checkpoint(args.checkpoint)
    image_size = tuple(args.image_size) if args.image_size else _checkpoint_image_size(ckpt)
    if any(v <= 0 or v % 32 for v in image_size):
        raise UsageError(
            f"--image-size: expected H W, positive multiples of 32 (padded images), got {image_size}"
        )
    if args.format == "aoti":
        from detr3d.export.aoti import to_aoti

        report = to_aoti(model, out, image_size, max_num=args.max_num, batch_size=args.batch_size)
    else:
        from detr3d.export import to_onnx  # the export extra is imported only here

        report = to_onnx(
            model, out, image_size, opset=args.opset, batch_size=args.batch_size, max_num=args.max_num
        )
    norm, b, n = model.normalization, args.batch_size, model.head.num_cams
    print(
        f"wrote {report.summary()}\ninputs: images ({b}, {n}, 3, {image_size[0]}, {image_size[1]}) "
        f"float32 normalised (mean {norm.mean}, std {norm.std}, {'BGR' if norm.to_bgr else 'RGB'}), "
        f"lidar2img ({b}, {n}, 4, 4) float32; outputs: boxes, scores, labels, queries, "
        "cls_logits, box_codes"
    )
    return 0


def _cmd_visualize(args: argparse.Namespace) -> int:
    _checked_positive(args, ("bev_range", "dpi", "bev_dpi"))
    check_output_path(args.out_dir, "--out-dir", folder=True)
    model, ckpt = _checkpoint_model(args)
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


# ------------------------------------------------------------------------------------------- nuScenes path


def _cmd_prepare_synthetic_nuscenes(args: argparse.Namespace) -> int:
    root = export_nuscenes(
        check_output_path(args.root, "--root", folder=True),
        args.version,
        train_scenes=args.train_scenes,
        val_scenes=args.val_scenes,
        samples_per_scene=args.samples_per_scene,
        image_scale=args.image_scale,
        seed=args.seed,
        overwrite=args.overwrite,
        progress=print,
    )
    print(f"nuScenes {args.version} written to {root}")
    return 0


def _cmd_nuscenes_eval(args: argparse.Namespace) -> int:
    out_dir = (
        Path(args.results).parent / f"nuscenes_eval_{args.split}" if args.out_dir is None else args.out_dir
    )
    check_output_path(out_dir, "--out-dir", folder=True)
    try:
        summary = run_official_eval(
            args.root, args.version, args.split, args.results, out_dir, verbose=args.verbose
        )
    except AssertionError as err:  # the devkit asserts on bad submissions
        raise UsageError(f"{args.results!r}: the devkit refused it ({type(err).__name__}: {err})") from err
    print(format_table(summary_to_result(summary)))
    print(f"\nmetrics_summary.json written to {out_dir}")
    return 0


def _cmd_convert_checkpoint(args: argparse.Namespace) -> int:
    classes = None if args.classes is None else [c.strip() for c in args.classes.split(",")]
    check_output_path(args.output, "OUT")
    state, report = convert_checkpoint_file(
        args.input,
        unsafe_load=args.unsafe_load,
        box_convention=args.box_convention,
        class_names=classes,
        style=args.style,
    )
    save_model(
        state,
        report.model_config,
        args.output,
        dataset={"image_scale": 1.0},
        converted_from={"path": str(args.input), "report": report.to_dict()},
    )
    print(report.summary())
    print(f"converted checkpoint written to {args.output}")
    return 0


# ----------------------------------------------------------------------------------------------- parser


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="detr3d", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train as a config says (default: the demo config)")
    p.add_argument(
        "--config",
        help=f"a JSON config file or a shipped name ({', '.join(shipped_configs())}; default demo)",
    )
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pth with OUT/config.json")
    _add_config_flags(p)

    p = sub.add_parser(
        "demo", help="train --config demo within its time budget, then evaluate on the val split"
    )
    p.add_argument("--minutes", type=float, help="training time budget (default: the config's 20)")
    p.add_argument("--val-samples", type=int, help="val samples (default: all 150)")
    _add_config_flags(p)

    p = sub.add_parser("evaluate", help="the nuScenes metric of a checkpoint")
    _add_checkpoint_args(p)
    p.add_argument("--per-layer", action="store_true", help="every decoder layer too")
    p.add_argument("--overlap", action="store_true", help="the >= 2 cameras subset too")
    p.add_argument(
        "--overlap-gt",
        default="auto",
        choices=("auto", "centre"),
        help="gt in the subset: auto = seen (pixels) by >= 2 cameras when known, centre = centre projection",
    )
    p.add_argument(
        "--output",
        help="metrics JSON (default: CHECKPOINT_DIR/metrics_SPLIT.json, with --runtime metrics_SPLIT_RUNTIME.json)",
    )
    _add_runtime_args(p)

    p = sub.add_parser("predict", help="a submission file")
    _add_checkpoint_args(p)
    p.add_argument("--output", default="results.json", help="nuScenes submission JSON")
    p.add_argument(
        "--frame", default="global", choices=("global", "lidar"), help="global for nuScenes submissions"
    )
    _add_runtime_args(p)

    p = sub.add_parser(
        "export",
        help="a checkpoint as an ONNX graph of standard ops or an AOTInductor package (docs/export.md)",
    )
    p.add_argument("--checkpoint", required=True, help="a last.pth written by train/demo, or a converted one")
    p.add_argument("--out", required=True, help="the file to write (.onnx, or .pt2 for --format aoti)")
    p.add_argument(
        "--format",
        default="onnx",
        choices=("onnx", "aoti"),
        help="onnx (default) or aoti: an AOTInductor .pt2 package for the CPU (compiles for minutes)",
    )
    p.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help="padded image size (default: the checkpoint's)",
    )
    p.add_argument("--opset", type=int, default=20, help="ONNX opset (>= 19, for DeformConv; default 20)")
    p.add_argument("--max-num", type=int, default=300, help="top-K boxes of the graph's decode (default 300)")
    p.add_argument(
        "--batch-size",
        type=int,
        default=1,
        help="samples per graph call, fixed in the graph (default 1); predict/evaluate --runtime use it",
    )
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    _add_threads(p)

    p = sub.add_parser("visualize", help="PNGs of one sample: BEV per decoder layer and the six cameras")
    _add_checkpoint_args(p)
    p.add_argument("--index", type=int, default=0, help="sample index in the split (default 0)")
    p.add_argument("--out-dir", default="viz", help="output folder (default viz/)")
    p.add_argument("--score-threshold", type=float, default=0.3, help="boxes drawn from this score (0.3)")
    p.add_argument("--layer", type=int, default=-1, help="decoder layer of the camera view (default last)")
    p.add_argument("--bev-range", type=float, default=51.2, help="BEV half-width in metres (default 51.2)")
    p.add_argument("--dpi", type=float, default=100, help="resolution of the camera view (default 100)")
    p.add_argument("--bev-dpi", type=float, default=80, help="resolution of the BEV (default 80)")

    p = sub.add_parser("prepare-synthetic-nuscenes", help="write the embedded dataset as a nuScenes root")
    p.add_argument("--root", required=True, help="output folder (gets VERSION/, samples/, maps/)")
    p.add_argument(
        "--version", default="v1.0-mini", help="table folder: v1.0-mini (default), v1.0-trainval, ..."
    )
    p.add_argument(
        "--train-scenes", type=int, help="synthetic train scenes (default: 8, the mini_train names)"
    )
    p.add_argument("--val-scenes", type=int, help="synthetic val scenes (default: 2, the mini_val names)")
    p.add_argument("--samples-per-scene", type=int, default=10, help="keyframes per scene (default 10)")
    p.add_argument("--image-scale", type=float, default=0.14, help="image scale of 1600x900 (default 0.14)")
    p.add_argument("--seed", type=int, default=0, help="synthetic dataset seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace the tables of an existing export")
    _add_threads(p)

    p = sub.add_parser("nuscenes-eval", help="the official devkit metric of a submission file")
    p.add_argument("--root", required=True, help="nuScenes root (holds VERSION/)")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument(
        "--split", default="mini_val", help="devkit eval_set: mini_val, val, mini_train, train, test"
    )
    p.add_argument("--results", required=True, help="submission JSON (detr3d predict --data nuscenes ...)")
    p.add_argument("--out-dir", help="metrics_summary.json goes here (default: next to the results file)")
    p.add_argument("--verbose", action="store_true", help="the devkit's own progress output")

    p = sub.add_parser("convert-checkpoint", help="a published DETR3D checkpoint -> a detr3d checkpoint")
    p.add_argument("input", metavar="IN", help="the original .pth (mmdet3d plugin layout)")
    p.add_argument("output", metavar="OUT", help="the converted checkpoint (load with --checkpoint OUT)")
    p.add_argument(
        "--box-convention",
        default="mmdet3d-v0.17",
        choices=BOX_CONVENTIONS,
        help="the source's box code: mmdet3d-v0.17 (published checkpoints, default), mmdet3d-v1.0, detr3d",
    )
    p.add_argument(
        "--classes", help="comma-separated source label order (default: meta CLASSES or the original)"
    )
    p.add_argument("--style", choices=("caffe", "pytorch"), help="backbone style (default: caffe for R101)")
    p.add_argument(
        "--unsafe-load",
        action="store_true",
        help="torch.load with weights_only=False (only for files you trust; needed by some mmcv checkpoints)",
    )
    return parser


_COMMANDS = {
    "train": _cmd_train,
    "demo": _cmd_demo,
    "evaluate": _cmd_evaluate,
    "predict": _cmd_predict,
    "visualize": _cmd_visualize,
    "prepare-synthetic-nuscenes": _cmd_prepare_synthetic_nuscenes,
    "nuscenes-eval": _cmd_nuscenes_eval,
    "convert-checkpoint": _cmd_convert_checkpoint,
    "export": _cmd_export,
}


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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code. Under `torchrun`, ``train`` runs as one rank of a
    distributed job; the other commands refuse to run with WORLD_SIZE > 1."""
    args = _parser().parse_args(argv)
    try:
        torch.set_num_threads(threads_to_use(getattr(args, "threads", None) or 0, "--threads"))
        if distributed.world_size_from_env() > 1:
            return _run_distributed(args)
        return _COMMANDS[args.command](args)
    except NonFiniteLossError as err:
        _print_error(err)
        return 3
    except (CheckpointError, ImportError, OSError, ValueError) as err:  # bad input, a missing extra or file
        _print_error(err)
        return 2


def _print_error(err: BaseException) -> None:
    """``detr3d: error: MESSAGE`` on one line (the errors name the file or argument and what was expected)."""
    print(f"detr3d: error: {' '.join(str(err).split())}", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
