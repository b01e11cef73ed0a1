"""``detr3d`` subcommands for real nuScenes data and the original checkpoints.

- ``prepare-synthetic-nuscenes --root DIR``: export the embedded dataset as a nuScenes root
  (`detr3d.datasets.synthetic.export_nuscenes`);
- ``nuscenes-eval --root DIR --version V --split S --results FILE``: the official devkit evaluation of a
  submission file (`detr3d.evaluation.devkit.run_official_eval`);
- ``convert-checkpoint IN OUT``: a published DETR3D checkpoint -> a detr3d checkpoint that ``evaluate`` /
  ``predict --checkpoint OUT`` load (`detr3d.convert.convert_checkpoint`).

`add_subcommands(subparsers)` registers them and `COMMANDS` maps their names to handlers ``f(args) -> int``.
`add_dataset_args` / `dataset_from_args` are helpers for wiring ``--data nuscenes`` into train / evaluate /
predict. Re-exported for the CLI: `build_nuscenes_dataset`, `write_submission`, `run_official_eval`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

from detr3d.convert import BOX_CONVENTIONS, ConversionError, convert_checkpoint
from detr3d.datasets.nuscenes import build_nuscenes_dataset
from detr3d.evaluation.devkit import run_official_eval, summary_to_result, write_submission

__all__ = [
    "COMMANDS",
    "add_dataset_args",
    "add_subcommands",
    "build_nuscenes_dataset",
    "cmd_convert_checkpoint",
    "cmd_nuscenes_eval",
    "cmd_prepare_synthetic_nuscenes",
    "dataset_from_args",
    "run_official_eval",
    "write_submission",
]


def _fail(message: str) -> int:
    print(f"detr3d: error: {message}", file=sys.stderr)
    return 2


def add_subcommands(subparsers: argparse._SubParsersAction) -> None:
    """Register ``prepare-synthetic-nuscenes``, ``nuscenes-eval`` and ``convert-checkpoint``."""
    p = subparsers.add_parser(
        "prepare-synthetic-nuscenes",
        help="write the embedded dataset as a nuScenes root (for the nuScenes path)",
    )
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

    p = subparsers.add_parser("nuscenes-eval", help="the official devkit metric of a submission file")
    p.add_argument("--root", required=True, help="nuScenes root (holds VERSION/)")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument(
        "--split", default="mini_val", help="devkit eval_set: mini_val, val, mini_train, train, test"
    )
    p.add_argument("--results", required=True, help="submission JSON (detr3d predict --data nuscenes ...)")
    p.add_argument("--out-dir", help="metrics_summary.json goes here (default: next to the results file)")
    p.add_argument("--verbose", action="store_true", help="the devkit's own progress output")

    p = subparsers.add_parser(
        "convert-checkpoint", help="a published DETR3D checkpoint -> a detr3d checkpoint"
    )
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


def cmd_prepare_synthetic_nuscenes(args: argparse.Namespace) -> int:
    from detr3d.datasets.export import export_nuscenes

    try:
        root = export_nuscenes(
            args.root,
            args.version,
            train_scenes=args.train_scenes,
            val_scenes=args.val_scenes,
            samples_per_scene=args.samples_per_scene,
            image_scale=args.image_scale,
            seed=args.seed,
            overwrite=args.overwrite,
            progress=print,
        )
    except (ImportError, FileExistsError, ValueError) as err:
        return _fail(str(err))
    print(f"nuScenes {args.version} written to {root}")
    return 0


def cmd_nuscenes_eval(args: argparse.Namespace) -> int:
    from detr3d.evaluation.metric import format_table

    out_dir = (
        Path(args.out_dir) if args.out_dir else Path(args.results).parent / f"nuscenes_eval_{args.split}"
    )
    try:
        summary = run_official_eval(
            args.root, args.version, args.split, args.results, out_dir, verbose=args.verbose
        )
    except (ImportError, FileNotFoundError, ValueError, AssertionError) as err:
        return _fail(f"{type(err).__name__}: {err}" if isinstance(err, AssertionError) else str(err))
    print(format_table(summary_to_result(summary)))
    print(f"\nmetrics_summary.json written to {out_dir}")
    return 0


def _load_source(path: str, unsafe: bool) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=not unsafe)
    except FileNotFoundError:
        raise
    except Exception as err:
        hint = "" if unsafe else " (if you trust the file, retry with --unsafe-load)"
        raise ConversionError(f"{path!r}: cannot be loaded ({type(err).__name__}: {err}){hint}") from err


def cmd_convert_checkpoint(args: argparse.Namespace) -> int:
    from detr3d.engine import CHECKPOINT_FORMAT, build_model, save_checkpoint

    classes = None if args.classes is None else [c.strip() for c in args.classes.split(",")]
    try:
        source = _load_source(args.input, args.unsafe_load)
        state, report = convert_checkpoint(
            source, box_convention=args.box_convention, class_names=classes, style=args.style
        )
        model = build_model(report.model_config)
        model.load_state_dict(state, strict=True)
    except FileNotFoundError as err:
        return _fail(f"{args.input!r}: no such file ({err})")
    except (ConversionError, RuntimeError, ValueError) as err:
        return _fail(str(err))
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": model.state_dict(),
        "step": 0,
        "model_config": report.model_config,
        "dataset": {"normalization": report.model_config["style"], "image_scale": 1.0},
        "converted_from": {"path": str(args.input), "report": report.to_dict()},
    }
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(payload, out)
    print(report.summary())
    print(f"converted checkpoint written to {out}")
    return 0


COMMANDS = {
    "prepare-synthetic-nuscenes": cmd_prepare_synthetic_nuscenes,
    "nuscenes-eval": cmd_nuscenes_eval,
    "convert-checkpoint": cmd_convert_checkpoint,
}


# ------------------------------------------------------------------------- helpers for train/evaluate/predict


def add_dataset_args(p: argparse.ArgumentParser) -> None:
    """``--data {synthetic,nuscenes}``, ``--root``, ``--version``, ``--normalization`` (the split stays the
    command's own ``--split``; for nuScenes an official name such as mini_train / mini_val / train / val)."""
    g = p.add_argument_group("data (nuScenes)")
    g.add_argument(
        "--data", default="synthetic", choices=("synthetic", "nuscenes"), help="dataset (default synthetic)"
    )
    g.add_argument("--root", help="nuScenes root (holds VERSION/, samples/, maps/)")
    g.add_argument("--version", default="v1.0-mini", help="nuScenes table folder (default v1.0-mini)")
    g.add_argument(
        "--normalization",
        choices=("pytorch", "caffe"),
        help="image normalisation (default pytorch; caffe for the converted R101 checkpoint)",
    )
    g.add_argument(
        "--skip-bad-samples",
        action="store_true",
        help="drop samples with missing images and replace undecodable ones (counted; default: an error)",
    )


def dataset_from_args(args: argparse.Namespace, split: str, image_scale: float | None = None) -> Any:
    """The `NuScenesDataset` of ``--root`` / ``--version`` / ``--normalization`` and ``split``;
    ``image_scale`` None keeps the stored image size (0.14: 224x126 for real and exported data alike)."""
    if not getattr(args, "root", None):
        raise ValueError("--root: required with --data nuscenes")
    return build_nuscenes_dataset(
        args.root,
        args.version,
        split,
        image_scale=image_scale,
        normalization=getattr(args, "normalization", None) or "pytorch",
        skip_bad_samples=bool(getattr(args, "skip_bad_samples", False)),
    )
