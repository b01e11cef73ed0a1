"""The dataset a `DataConfig` names: the embedded synthetic dataset or a nuScenes root's split."""

from __future__ import annotations

from typing import Any

from detr3d.config import DataConfig
from detr3d.datasets.nuscenes import NuScenesDataset
from detr3d.datasets.synthetic import SyntheticNuScenes

__all__ = ["DEFAULT_SYNTHETIC_SCALE", "build_dataset"]

#: The embedded dataset's image scale when a config gives none (224x126 images, padded to 224x128).
DEFAULT_SYNTHETIC_SCALE = 0.14


def build_dataset(
    data: DataConfig,
    *,
    val: bool = False,
    seed: int = 0,
) -> Any:
    """The training split of ``data`` (``val``: its validation split and ``val_samples``). The synthetic
    dataset is seeded by ``seed``."""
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
            normalization=data.normalization or "pytorch",
            skip_bad_samples=data.skip_bad_samples,
        )
    split = (data.val_split or "val") if val else (data.split or "train")
    return SyntheticNuScenes(
        split,
        num_samples=data.val_samples if val else data.num_samples,
        image_scale=data.image_scale or DEFAULT_SYNTHETIC_SCALE,
        seed=seed,
    )
