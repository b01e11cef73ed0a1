"""The dataset a `DataConfig` names: the embedded synthetic dataset or a nuScenes root's split."""

from __future__ import annotations

from typing import Any

from detr3d.config import DataConfig
from detr3d.datasets.cbgs import CBGSDataset
from detr3d.datasets.nuscenes import NuScenesDataset
from detr3d.datasets.synthetic import SyntheticNuScenes

__all__ = ["DEFAULT_SYNTHETIC_SCALE", "build_dataset"]

#: The embedded dataset's image scale when a config gives none (224x126 images, padded to 224x128).
DEFAULT_SYNTHETIC_SCALE = 0.14


def build_dataset(data: DataConfig, normalization: str, *, val: bool = False, seed: int = 0) -> Any:
    """The training split of ``data`` (``val``: its validation split and ``val_samples``), its images in the
    model's ``normalization``; ``data.cbgs`` resamples the training split (`CBGSDataset`). The synthetic
    dataset and the CBGS draw are seeded by ``seed``."""
    dataset = _split(data, normalization, val, seed)
    return CBGSDataset(dataset, seed) if data.cbgs and not val else dataset


def _split(data: DataConfig, normalization: str, val: bool, seed: int) -> Any:
    if data.dataset == "nuscenes":
        if not data.root:
            raise ValueError(
                "data.root: required with data.dataset = 'nuscenes' (the folder holding VERSION/)"
            )
        split = (data.val_split or "mini_val") if val else (data.split or "mini_train")
        return NuScenesDataset(
            data.root,
            data.version,
            split,
            image_scale=data.image_scale,
            normalization=normalization,
            skip_bad_samples=data.skip_bad_samples,
        )
    split = (data.val_split or "val") if val else (data.split or "train")
    return SyntheticNuScenes(
        split,
        num_samples=data.val_samples if val else data.num_samples,
        image_scale=data.image_scale or DEFAULT_SYNTHETIC_SCALE,
        seed=seed,
        normalization=normalization,
        cache_mb=data.render_cache_mb,
    )
