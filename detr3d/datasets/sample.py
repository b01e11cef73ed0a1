"""The sample contract's shared pieces: image normalisation and batching (ARCHITECTURE.md, "A sample").

Both datasets normalise their images here and the training/inference loops batch samples with `collate`, so
what a network sees is defined in one place.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

__all__ = [
    "NORMALIZATIONS",
    "Normalization",
    "collate",
    "normalize_images",
    "resolve_normalization",
    "to_device",
]


class Normalization(NamedTuple):
    """How 0-255 RGB pixels become network input: flip to BGR if ``to_bgr``, then ``(pixel - mean) / std``
    per channel, ``mean`` and ``std`` in the network's channel order."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    to_bgr: bool


#: The named input conventions of pretrained weights:
#: "pytorch" (torchvision weights; models trained here): RGB, ImageNet mean/std scaled to 0-255;
#: "caffe" (MSRA / Detectron2 weights, the published DETR3D R101): BGR, mean (103.530, 116.280, 123.675), std 1;
#: "dd3d" (DD3D's VoVNet, the published DETR3D VoVNet-99): BGR, the same mean, std (57.375, 57.120, 58.395).
NORMALIZATIONS: dict[str, Normalization] = {
    "pytorch": Normalization((123.675, 116.28, 103.53), (58.395, 57.12, 57.375), False),
    "caffe": Normalization((103.530, 116.280, 123.675), (1.0, 1.0, 1.0), True),
    "dd3d": Normalization((103.530, 116.280, 123.675), (57.375, 57.120, 58.395), True),
}


def resolve_normalization(spec: str | Sequence[Any]) -> Normalization:
    """A `Normalization` from a name of `NORMALIZATIONS` or an explicit ``(mean, std, to_bgr)``; a clear
    ValueError naming ``normalization`` otherwise."""
    if isinstance(spec, str):
        if spec not in NORMALIZATIONS:
            raise ValueError(f"normalization: expected one of {tuple(NORMALIZATIONS)}, got {spec!r}")
        return NORMALIZATIONS[spec]
    try:
        mean, std, to_bgr = spec
        mean = tuple(float(m) for m in mean)
        std = tuple(float(s) for s in std)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"normalization: expected {tuple(NORMALIZATIONS)} or (mean, std, to_bgr), got {spec!r}"
        ) from err
    if len(mean) != 3 or len(std) != 3 or not all(s > 0 for s in std) or not np.all(np.isfinite(mean)):
        raise ValueError(f"normalization: expected 3 finite means and 3 positive stds, got {spec!r}")
    return Normalization(mean, std, bool(to_bgr))


def normalize_images(
    raw: np.ndarray, padded: tuple[int, int], normalization: Normalization = NORMALIZATIONS["pytorch"]
) -> torch.Tensor:
    """uint8 RGB (N, h, w, 3) -> float32 (N, 3, H, W) normalised, zero-padded at the bottom/right to
    ``padded`` (H, W)."""
    n, h, w, _ = raw.shape
    pixels = raw[..., ::-1] if normalization.to_bgr else raw
    mean = np.asarray(normalization.mean, dtype=np.float32)
    std = np.asarray(normalization.std, dtype=np.float32)
    out = np.zeros((n, 3, padded[0], padded[1]), dtype=np.float32)
    out[:, :, :h, :w] = ((pixels.astype(np.float32) - mean) / std).transpose(0, 3, 1, 2)
    return torch.from_numpy(out)


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch samples: ``images`` (B, N, 3, H, W), ``lidar2img`` (B, N, 4, 4); gt as lists; ``meta`` a list."""
    if not samples:
        raise ValueError("samples: expected at least one sample")
    sizes = {tuple(s["image_size"]) for s in samples}
    if len(sizes) != 1:
        raise ValueError(f"samples: images of different sizes {sorted(sizes)} cannot be stacked")
    return {
        "images": torch.stack([s["images"] for s in samples]),
        "image_size": sizes.pop(),
        "lidar2img": torch.stack([s["lidar2img"] for s in samples]),
        "gt_boxes": [s["gt_boxes"] for s in samples],
        "gt_labels": [s["gt_labels"] for s in samples],
        "gt_attributes": [s["gt_attributes"] for s in samples],
        "meta": [s["meta"] for s in samples],
    }


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """A `collate` batch with its tensors (images, lidar2img, the per-sample gt) on ``device``."""
    if batch["images"].device == device:
        return batch
    out = dict(batch, images=batch["images"].to(device), lidar2img=batch["lidar2img"].to(device))
    for key in ("gt_boxes", "gt_labels", "gt_attributes"):
        out[key] = [t.to(device) for t in batch[key]]
    return out
