"""Training-time image augmentation: photometric distortion and GridMask, on batches of normalised images.

Both act on the pixels only. Geometry (lidar2img, boxes) is untouched on purpose: flips and resizes would
need matching lidar2img / box updates and the original DETR3D nuScenes config uses neither.

Everything is drawn from an explicit ``torch.Generator``, so a batch is augmented identically whenever the
generator state is the same (the training loop seeds one generator per step from ``(seed, step)``, which makes
resumed runs repeat the uninterrupted run exactly).

- `PhotoMetricDistortion`: mmdet's ``PhotoMetricDistortion`` as used by DETR3D (per image, each step with
  probability 1/2: brightness shift, contrast scale before or after the HSV part, saturation scale, hue
  shift), applied in 0-255 RGB. Samples arrive normalised, so the valid (unpadded) region is de-normalised
  with the dataset's mean/std, distorted, clipped to [0, 255] and re-normalised; the zero padding stays 0.
- `GridMask` (Chen et al. 2020, "GridMask Data Augmentation"), the DETR3D setting ``use_h=use_w=True,
  rotate=1, offset=False, ratio=0.5, mode=1, prob=0.7``: with probability ``prob`` per image, a grid of unit
  ``d`` (uniform in [2, H)) at a random phase is laid over the image; the bands of width ``l = round(ratio
  * d)`` along both axes are the grid lines. ``mode=1`` keeps the lines and zeroes the ``(d - l)^2`` squares
  between them (on average about ``(1 - ratio)^2`` = 1/4 of the image), ``mode=0`` the opposite. The mask is
  evaluated analytically per pixel in rotated coordinates, so ``rotate > 1`` (a random angle in
  [0, rotate) degrees) needs no image rotation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from detr3d.datasets.sample import NORMALIZATIONS

__all__ = ["GridMask", "PhotoMetricDistortion", "TrainAugmentation"]


def _uniform(n: int, lo: float, hi: float, generator: torch.Generator) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64)


def _coin(n: int, p: float, generator: torch.Generator) -> Tensor:
    return torch.rand(n, generator=generator, dtype=torch.float64) < p


class GridMask:
    """Per-image GridMask on images ``(..., C, H, W)`` (any leading dims, e.g. (B, N)); see the module doc."""

    def __init__(
        self,
        use_h: bool = True,
        use_w: bool = True,
        rotate: int = 1,
        offset: bool = False,
        ratio: float = 0.5,
        mode: int = 1,
        prob: float = 0.7,
    ) -> None:
        if mode not in (0, 1):
            raise ValueError(f"mode: expected 0 or 1, got {mode!r}")
        if not 0.0 < ratio < 1.0:
            raise ValueError(f"ratio: expected a number in (0, 1), got {ratio!r}")
        if not 0.0 <= prob <= 1.0:
            raise ValueError(f"prob: expected a probability in [0, 1], got {prob!r}")
        if rotate < 1:
            raise ValueError(f"rotate: expected >= 1 (angles drawn from [0, rotate) degrees), got {rotate!r}")
        self.use_h, self.use_w, self.rotate, self.offset = use_h, use_w, int(rotate), offset
        self.ratio, self.mode, self.prob = float(ratio), mode, float(prob)

    def masks(self, num: int, height: int, width: int, generator: torch.Generator) -> Tensor:
        """``num`` keep-masks ``(num, H, W)`` float32 in {0, 1}; images not selected (1 - prob) get all ones."""
        if height < 3:
            raise ValueError(f"height: GridMask needs images at least 3 pixels high, got {height}")
        apply = _coin(num, self.prob, generator)
        d = torch.randint(2, height, (num,), generator=generator).double()
        length = (d * self.ratio + 0.5).floor().clamp(min=1.0).minimum(d - 1)
        phase_h = torch.rand(num, generator=generator, dtype=torch.float64) * d
        phase_w = torch.rand(num, generator=generator, dtype=torch.float64) * d
        angle = torch.randint(0, self.rotate, (num,), generator=generator).double() * (math.pi / 180.0)
        # Pixel coordinates relative to the image centre, rotated by each image's angle; without rotation
        # the bands are separable: (num, H, 1) rows | (num, 1, W) columns.
        ys = (torch.arange(height, dtype=torch.float64) - (height - 1) / 2)[None, :, None]
        xs = (torch.arange(width, dtype=torch.float64) - (width - 1) / 2)[None, None, :]
        if self.rotate > 1:
            cos, sin = angle.cos()[:, None, None], angle.sin()[:, None, None]
            rows, cols = cos * ys - sin * xs, sin * ys + cos * xs  # (num, H, W)
        else:
            rows, cols = ys, xs
        d3, l3 = d[:, None, None], length[:, None, None]
        band = torch.zeros(num, height, width, dtype=torch.bool)
        if self.use_h:
            band = band | (torch.floor(torch.remainder(rows + phase_h[:, None, None], d3)) < l3)
        if self.use_w:
            band = band | (torch.floor(torch.remainder(cols + phase_w[:, None, None], d3)) < l3)
        keep = band if self.mode == 1 else ~band
        keep |= ~apply[:, None, None]
        return keep.float()

    def __call__(self, images: Tensor, generator: torch.Generator) -> Tensor:
        """images ``(..., C, H, W)`` normalised -> masked copy; masked pixels 0 (or noise with ``offset``)."""
        if images.dim() < 3:
            raise ValueError(f"images: expected (..., C, H, W), got shape {tuple(images.shape)}")
        *lead, _, height, width = images.shape
        num = math.prod(lead)
        keep = self.masks(num, height, width, generator).to(images.dtype).view(*lead, 1, height, width)
        out = images * keep
        if self.offset:
            noise = 2 * (torch.rand(num, height, width, generator=generator) - 0.5)
            out = out + noise.to(images.dtype).view(*lead, 1, height, width) * (1 - keep)
        return out


# ---------------------------------------------------------------------------------------- colour space


def _rgb_to_hsv(rgb: Tensor) -> Tensor:
    """(K, 3, H, W) RGB in [0, 255] -> HSV with H in [0, 360) degrees, S in [0, 1], V in [0, 255]."""
    r, g, b = rgb.unbind(1)
    value, argmax = rgb.max(dim=1)
    spread = value - rgb.min(dim=1).values
    sat = torch.where(value > 0, spread / value.clamp(min=1e-12), torch.zeros_like(value))
    safe = spread.clamp(min=1e-12)
    hue = torch.where(
        argmax == 0,
        torch.remainder((g - b) / safe, 6.0),
        torch.where(argmax == 1, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
    )
    hue = torch.where(spread > 0, hue * 60.0, torch.zeros_like(hue))
    return torch.stack((hue, sat, value), dim=1)


def _hsv_to_rgb(hsv: Tensor) -> Tensor:
    """Inverse of `_rgb_to_hsv` (hue taken modulo 360)."""
    hue, sat, value = hsv.unbind(1)
    h6 = torch.remainder(hue, 360.0) / 60.0
    chroma = value * sat

    def channel(n: float) -> Tensor:
        k = torch.remainder(n + h6, 6.0)
        return value - chroma * torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)

    return torch.stack((channel(5.0), channel(3.0), channel(1.0)), dim=1)


def _scale_saturation(rgb: Tensor, factor: Tensor) -> Tensor:
    """HSV saturation times ``factor`` (K,) clipped to 1, hue and value kept, without the HSV round trip.

    In HSV every channel is ``V - V S w(H)``, so scaling S to ``S' = min(f S, 1)`` moves each channel
    towards/away from V: ``c' = V + (S' / S) (c - V)`` with ``S' / S = min(f, 1 / S)``.
    """
    value = rgb.amax(dim=1, keepdim=True)
    spread = value - rgb.amin(dim=1, keepdim=True)
    f = factor.to(rgb.dtype).view(-1, 1, 1, 1)
    gain = torch.minimum(f, value / spread.clamp(min=1e-6))
    return value + gain * (rgb - value)


class PhotoMetricDistortion:
    """mmdet's PhotoMetricDistortion per image on normalised images ``(..., 3, H, W)``; see the module doc.

    ``swap_channels`` (mmdet's random channel permutation, off by default: on the embedded dataset colour is
    a main class cue, and the DETR3D nuScenes pipeline's photometric step is the only colour change).
    ``mean``/``std`` the normalisation the images carry (RGB, 0-255 units).
    """

    def __init__(
        self,
        brightness_delta: float = 32.0,
        contrast_range: tuple[float, float] = (0.5, 1.5),
        saturation_range: tuple[float, float] = (0.5, 1.5),
        hue_delta: float = 18.0,
        swap_channels: bool = False,
        mean: Sequence[float] = NORMALIZATIONS["pytorch"].mean,
        std: Sequence[float] = NORMALIZATIONS["pytorch"].std,
    ) -> None:
        self.brightness_delta = float(brightness_delta)
        self.contrast_range = tuple(float(v) for v in contrast_range)
        self.saturation_range = tuple(float(v) for v in saturation_range)
        self.hue_delta = float(hue_delta)
        self.swap_channels = swap_channels
        self.mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)

    def distort_raw(self, rgb: Tensor, generator: torch.Generator) -> Tensor:
        """rgb ``(K, 3, h, w)`` float in [0, 255] -> distorted, clipped to [0, 255], one draw per image."""
        k = rgb.shape[0]
        col = lambda t: t.to(rgb.dtype).view(k, 1, 1)  # noqa: E731 - (K,) -> broadcastable
        brightness = _uniform(k, -self.brightness_delta, self.brightness_delta, generator)
        brightness = torch.where(_coin(k, 0.5, generator), brightness, torch.zeros_like(brightness))
        contrast_first = _coin(k, 0.5, generator)
        contrast = torch.where(_coin(k, 0.5, generator), _uniform(k, *self.contrast_range, generator), 1.0)
        saturation = torch.where(
            _coin(k, 0.5, generator), _uniform(k, *self.saturation_range, generator), 1.0
        )
        hue = _uniform(k, -self.hue_delta, self.hue_delta, generator)
        hue = torch.where(_coin(k, 0.5, generator), hue, torch.zeros_like(hue))
        perm = torch.stack([torch.randperm(3, generator=generator) for _ in range(k)])
        swap = _coin(k, 0.5, generator) & self.swap_channels

        out = (rgb + col(brightness)[:, None]).clamp(0.0, 255.0)
        first = col(torch.where(contrast_first, contrast, 1.0))[:, None]
        out = (out * first).clamp(0.0, 255.0)
        out = _scale_saturation(out, saturation)
        shifted = torch.nonzero(hue != 0).flatten()
        if len(shifted):  # the HSV round trip only for the images whose hue changes
            hsv = _rgb_to_hsv(out[shifted])
            hsv[:, 0] += hue[shifted].to(out.dtype).view(-1, 1, 1)
            out[shifted] = _hsv_to_rgb(hsv)
        last = col(torch.where(contrast_first, 1.0, contrast))[:, None]
        out = (out * last).clamp(0.0, 255.0)
        if swap.any():
            index = torch.where(swap[:, None], perm, torch.arange(3).expand(k, 3))
            out = torch.gather(out, 1, index[:, :, None, None].expand_as(out))
        return out

    def __call__(
        self, images: Tensor, generator: torch.Generator, valid_size: Sequence[int] | None = None
    ) -> Tensor:
        """images ``(..., 3, H, W)`` normalised; ``valid_size`` (h, w) the unpadded part (None: all of it)."""
        if images.dim() < 3 or images.shape[-3] != 3:
            raise ValueError(f"images: expected (..., 3, H, W), got shape {tuple(images.shape)}")
        *lead, _, height, width = images.shape
        h, w = (height, width) if valid_size is None else (int(valid_size[0]), int(valid_size[1]))
        if not (0 < h <= height and 0 < w <= width):
            raise ValueError(
                f"valid_size: expected (h, w) within the image {(height, width)}, got {valid_size!r}"
            )
        flat = images.reshape(-1, 3, height, width)
        mean, std = self.mean.to(images.dtype), self.std.to(images.dtype)
        raw = flat[:, :, :h, :w] * std + mean
        distorted = self.distort_raw(raw, generator)
        out = flat.clone()
        out[:, :, :h, :w] = (distorted - mean) / std
        return out.view(*lead, 3, height, width)


class TrainAugmentation:
    """The DETR3D training augmentation of a collated batch: photometric distortion, then GridMask.

    ``__call__(batch, generator)`` returns a shallow copy of the batch with new ``images``; the unpadded
    image size is read from ``batch["meta"][0]["image_size_unpadded"]`` when present. Either step can be
    switched off by passing None.
    """

    def __init__(
        self,
        photometric: PhotoMetricDistortion | None = None,
        grid_mask: GridMask | None = None,
    ) -> None:
        self.photometric = photometric
        self.grid_mask = grid_mask

    @classmethod
    def default(cls, photometric: bool = True, grid_mask: bool = True) -> TrainAugmentation:
        """The original configuration's settings for the enabled steps."""
        return cls(PhotoMetricDistortion() if photometric else None, GridMask() if grid_mask else None)

    def __call__(self, batch: dict[str, Any], generator: torch.Generator) -> dict[str, Any]:
        images = batch["images"]
        if self.photometric is not None:
            metas = batch.get("meta") or [{}]
            valid = metas[0].get("image_size_unpadded") if isinstance(metas[0], dict) else None
            images = self.photometric(images, generator, valid_size=valid)
        if self.grid_mask is not None:
            images = self.grid_mask(images, generator)
        return {**batch, "images": images}
