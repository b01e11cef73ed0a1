"""Training checkpoints: written atomically, read back with ``weights_only=True``, turned into models.

A checkpoint (``OUT/last.pth``) is a dict of tensors and plain values only: the model, optimiser and
scheduler state, the step, the RNG state, and the model / train configs and dataset description as dicts,
so evaluation and prediction need nothing but the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Any

import torch

from detr3d.config import ModelConfig, section_from_dict
from detr3d.io import atomic_write
from detr3d.models.detector import Detr3D, build_model

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_NAME",
    "CheckpointError",
    "dataset_info",
    "load_checkpoint",
    "load_model",
    "resolve_device",
    "model_from_checkpoint",
    "save_checkpoint",
    "save_model",
]

CHECKPOINT_NAME = "last.pth"
CHECKPOINT_FORMAT = "detr3d-train-v1"


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable or not a detr3d training checkpoint; names the file."""


def _write_payload(payload: dict[str, Any], f: IO[bytes]) -> None:
    """Serialise into an open binary file (a seam for the crash-safety test)."""
    torch.save(payload, f)


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``payload`` to ``path`` atomically (`detr3d.io.atomic_write`): a crash at any point leaves
    either the previous file or the new one, never a partial file."""
    return atomic_write(path, lambda f: _write_payload(payload, f))


def save_model(
    state: dict[str, torch.Tensor], model_config: dict[str, Any], path: str | os.PathLike, **extra: Any
) -> Path:
    """A checkpoint holding only a model (step 0, no optimiser), e.g. a converted published one; the
    weights must fit ``model_config`` (checked by building the model and loading them strictly)."""
    model = build_model(section_from_dict(ModelConfig, model_config, "model_config"))
    model.load_state_dict(state, strict=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": model.state_dict(),
        "step": 0,
        "model_config": dict(model_config),
    }
    return save_checkpoint({**payload, **extra}, path)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A training checkpoint written by `detr3d.training.train` (``weights_only=True``); `CheckpointError`
    naming the file when it is missing, unreadable, or not such a checkpoint."""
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


def model_from_checkpoint(path: str | os.PathLike) -> tuple[Detr3D, dict[str, Any]]:
    """(the model of a checkpoint in eval mode, the checkpoint dict); `CheckpointError` naming the file
    when it has no model config or its weights do not fit it."""
    ckpt = load_checkpoint(path)
    if not ckpt.get("model_config"):
        raise CheckpointError(f"checkpoint {str(path)!r}: has no model_config; cannot rebuild the model")
    try:
        model = build_model(section_from_dict(ModelConfig, ckpt["model_config"], "model_config"))
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, ValueError, TypeError) as err:
        raise CheckpointError(
            f"checkpoint {str(path)!r}: the weights do not fit its model_config ({err})"
        ) from err
    return model.eval(), ckpt


def resolve_device(device: str | torch.device) -> torch.device:
    """``device`` as a torch.device; a clear error naming it when it is CUDA and no GPU is usable."""
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {str(device)!r} asked for, but this torch build sees no CUDA GPU")
    return device


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> Detr3D:
    """Any detr3d checkpoint (trained here or converted by ``detr3d convert-checkpoint``) -> the model on
    ``device``, in eval mode, with the input normalisation its weights expect as ``model.normalization``
    (a `detr3d.datasets.sample.Normalization`)."""
    return model_from_checkpoint(path)[0].to(resolve_device(device))


def dataset_info(dataset: Any) -> dict[str, Any]:
    """What is needed to rebuild the dataset (plain values only)."""
    info: dict[str, Any] = {"class": type(dataset).__name__}
    for key in ("split", "image_scale", "num_samples", "seed", "samples_per_scene"):
        value = getattr(dataset, key, None)
        if isinstance(value, bool | int | float | str):
            info[key] = value
    return info
