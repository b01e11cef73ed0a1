"""Training checkpoints: written atomically, read back with ``weights_only=True``, turned into models.

A checkpoint (``OUT/last.pth``) is a dict of tensors and plain values only: the model, optimiser and
scheduler state, the step, the RNG state, and the model / train configs and dataset description as dicts,
so evaluation and prediction need nothing but the file.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import torch

from detr3d.config import ModelConfig, section_from_dict
from detr3d.io import atomic_write, describe_content
from detr3d.models.detector import Detr3D, build_model
from detr3d.models.state import non_finite_problem, size_problems

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_NAME",
    "CheckpointError",
    "RefusedCheckpointError",
    "dataset_info",
    "load_checkpoint",
    "load_model",
    "model_from_checkpoint",
    "read_torch_file",
    "resolve_device",
    "save_checkpoint",
    "save_model",
]

CHECKPOINT_NAME = "last.pth"
CHECKPOINT_FORMAT = "detr3d-train-v1"


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable, refused (it holds pickled objects) or not a detr3d
    checkpoint; the message names the file."""


class RefusedCheckpointError(CheckpointError):
    """The file holds pickled Python objects besides tensors and plain containers: ``weights_only=True``
    loading refuses it (before any of them runs)."""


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


def _first_sentence(err: BaseException) -> str:
    """The useful part of a torch.load error on one line: the weights-only unpickler's own reason when
    present, else the first sentence (torch's messages run over several lines of advice)."""
    text = str(err)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    text = " ".join(text.split()).split(". ")[0].rstrip(".")
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def read_torch_file(path: str | os.PathLike, *, weights_only: bool = True) -> Any:
    """``torch.load(path, map_location="cpu", weights_only=weights_only)``; `CheckpointError` naming the
    file when it is missing, a folder, empty, not a PyTorch file (e.g. JSON), truncated or corrupt, and, with
    ``weights_only``, `RefusedCheckpointError` when it holds anything but tensors and plain containers:
    refused before any of it runs (unpickling other objects can execute arbitrary code)."""
    path = Path(path)
    label = f"checkpoint {str(path)!r}"
    if path.is_dir():
        inside = f" (it holds {CHECKPOINT_NAME}: pass that)" if (path / CHECKPOINT_NAME).is_file() else ""
        raise CheckpointError(f"{label}: is a folder; expected a checkpoint file (.pth){inside}")
    if not path.is_file():
        raise CheckpointError(f"{label}: no such file; expected a checkpoint file (.pth)")
    with open(path, "rb") as f:
        head = f.read(64)
    if not head.startswith((b"PK\x03\x04", b"\x80")):  # torch.save's zip archive, or its legacy pickle
        raise CheckpointError(
            f"{label}: cannot be loaded, it is {describe_content(head)}, not a PyTorch checkpoint "
            "(expected a .pth file written by torch.save, e.g. by detr3d train or convert-checkpoint)"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=weights_only)
    except pickle.UnpicklingError as err:
        if weights_only:  # torch's weights-only unpickler stopped at something it does not allow
            raise RefusedCheckpointError(
                f"{label}: refused, it holds more than tensors and plain containers "
                f"({_first_sentence(err)}); loading such a file can run arbitrary code"
            ) from err
        raise CheckpointError(f"{label}: cannot be read, corrupt? ({_first_sentence(err)})") from err
    except Exception as err:  # a truncated zip (RuntimeError), a cut pickle (EOFError), ...
        raise CheckpointError(
            f"{label}: cannot be read, truncated or corrupt ({_first_sentence(err)})"
        ) from err


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A detr3d checkpoint (written by `detr3d.training.train` or ``detr3d convert-checkpoint``), read with
    ``weights_only=True`` (`read_torch_file`); `CheckpointError` naming the file when it is missing,
    unreadable, refused, not such a checkpoint, holds a non-finite weight or optimiser state, or its model
    config declares sizes its weights contradict (`detr3d.models.state.size_problems`: from the shapes
    alone, so that a small file declaring a huge model is refused before that model is built)."""
    ckpt = read_torch_file(path)
    label = f"checkpoint {str(path)!r}"
    if (
        not isinstance(ckpt, dict)
        or ckpt.get("format") != CHECKPOINT_FORMAT
        or not isinstance(ckpt.get("model"), Mapping)
    ):
        raise CheckpointError(
            f"{label}: not a detr3d checkpoint (expected a dict with format {CHECKPOINT_FORMAT!r} and model); "
            "a published DETR3D checkpoint must first be converted with detr3d convert-checkpoint"
        )
    non_finite = non_finite_problem({"model": ckpt["model"], "optimizer": ckpt.get("optimizer")})
    if non_finite:
        raise CheckpointError(f"{label}: refused, {non_finite}")
    if ckpt.get("model_config"):  # before anyone builds the model it declares
        problems = size_problems(ckpt["model"], _model_config(ckpt, label))
        if problems:
            raise CheckpointError(f"{label}: {'; '.join(problems)}")
    return ckpt


def _model_config(ckpt: dict[str, Any], label: str) -> ModelConfig:
    """The checkpoint's validated model config; `CheckpointError` naming the file and the bad key."""
    try:
        return section_from_dict(ModelConfig, ckpt["model_config"], "model_config")
    except (ValueError, TypeError) as err:
        raise CheckpointError(f"{label}: {err}") from err


def model_from_checkpoint(path: str | os.PathLike) -> tuple[Detr3D, dict[str, Any]]:
    """(the model of a checkpoint in eval mode, the checkpoint dict); `CheckpointError` naming the file
    when it has no model config or its weights do not fit it (`load_checkpoint`)."""
    ckpt = load_checkpoint(path)
    label = f"checkpoint {str(path)!r}"
    if not ckpt.get("model_config"):
        raise CheckpointError(f"{label}: has no model_config; cannot rebuild the model")
    try:
        model = build_model(_model_config(ckpt, label))
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, ValueError, TypeError) as err:
        raise CheckpointError(f"{label}: the weights do not fit its model_config ({err})") from err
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
