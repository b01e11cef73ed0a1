"""Class-balanced grouping and sampling (CBGS, Zhu et al. 2019) of a training split, as mmdet3d's
``CBGSDataset`` builds it: the DETR3D R101 "CBGS" checkpoint was trained on it.

For each class c, the samples containing at least one box of c are listed (a sample is listed once per
class it contains); with D the total length of those lists, class c's share is ``len_c / D``, and
``int(len_c * (1 / K) / share_c)`` samples are drawn from its list with replacement, so every class ends
up with about D / K entries. The result is the concatenation over classes (the original draws with numpy's
global RNG; here from ``seed``, so it is reproducible). The epoch grows accordingly (nuScenes train: about
4.5x).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from detr3d.classes import CLASSES

__all__ = ["CBGSDataset", "cbgs_indices"]


def cbgs_indices(labels_per_sample: list[np.ndarray], num_classes: int, seed: int = 0) -> np.ndarray:
    """The resampled sample indices from each sample's box labels (ints in [0, num_classes))."""
    per_class: list[list[int]] = [[] for _ in range(num_classes)]
    for index, labels in enumerate(labels_per_sample):
        for c in np.unique(np.asarray(labels, dtype=np.int64)):
            if not 0 <= c < num_classes:
                raise ValueError(
                    f"labels of sample {index}: expected class indices in [0, {num_classes}), got {c}"
                )
            per_class[int(c)].append(index)
    total = sum(len(v) for v in per_class)
    if total == 0:
        raise ValueError("dataset: no sample has a box, nothing to balance")
    rng = np.random.default_rng(seed)
    chosen = []
    for indices in per_class:
        if not indices:  # a class without samples gets none (the original divides by zero here)
            continue
        ratio = (1.0 / num_classes) / (len(indices) / total)
        chosen.append(rng.choice(np.asarray(indices), int(len(indices) * ratio)))
    out = np.concatenate(chosen)
    if len(out) == 0:  # the rule rounds each class's draw count down: few classes present can give none
        raise ValueError(f"dataset: class-balanced sampling of {len(labels_per_sample)} samples drew none")
    return out


class CBGSDataset(torch.utils.data.Dataset):
    """``dataset`` resampled by `cbgs_indices`; the dataset must provide ``annotations(i)["gt_labels"]``
    (both datasets here do, without decoding images)."""

    def __init__(self, dataset: Any, seed: int = 0) -> None:
        if not hasattr(dataset, "annotations"):
            raise ValueError(
                f"dataset: {type(dataset).__name__} has no annotations(i); CBGS needs the labels"
            )
        self.dataset = dataset
        labels = [np.asarray(dataset.annotations(i)["gt_labels"]) for i in range(len(dataset))]
        self.indices = cbgs_indices(labels, len(CLASSES), seed)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.dataset[int(self.indices[index])]

    def __getattr__(self, name: str) -> Any:  # split, image_size, ... of the wrapped dataset
        if name in ("dataset", "indices"):
            raise AttributeError(name)
        return getattr(self.dataset, name)
