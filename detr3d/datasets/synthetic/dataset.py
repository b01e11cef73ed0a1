"""`SyntheticNuScenes`: samples of the procedural scenes (`scene`) rendered by the six cameras (`render`).

Samples ``i`` with the same ``i // samples_per_scene`` form one scene, frames 0.5 s apart. The scene of a
sample is regenerated from (seed, split, scene index) and the sample's noise from (seed, split, index), so a
given index is bit-identical on every call and in every worker.
"""

from __future__ import annotations

import copy
import hashlib
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from detr3d.boxes import PC_RANGE
from detr3d.classes import ATTRIBUTES, CLASSES, attribute_from_speed
from detr3d.datasets.rig import CAM_NAMES, camera_rig
from detr3d.datasets.sample import normalize_images, resolve_normalization
from detr3d.datasets.synthetic.cache import CachedRender, RenderCache
from detr3d.datasets.synthetic.render import render, rig_cameras
from detr3d.datasets.synthetic.scene import FRAME_DT_US, Scene, ego_to_global, frame_boxes, generate_scene

__all__ = [
    "DEFAULT_NUM_SAMPLES",
    "PC_RANGE",
    "SPLITS",
    "SyntheticNuScenes",
]

#: Split name -> code mixed into every seed; train and val therefore draw disjoint random streams.
SPLITS: dict[str, int] = {"train": 0, "val": 1}
DEFAULT_NUM_SAMPLES: dict[str, int] = {"train": 700, "val": 150}
_BASE_TIME_US = 1_533_000_000_000_000  # mid 2018, like nuScenes timestamps
_SPLIT_TIME_US = 10**13  # splits ~4 months apart: timestamps never collide
_SCENE_TIME_US = 60_000_000  # scenes start a minute apart
_NOISE_SPAN = 10.0  # uniform pixel noise in [-5, 5] (std 2.9 in 0-255 units)


def _hash_token(*parts: Any) -> str:
    """A nuScenes-like 32-hex token, deterministic in ``parts``."""
    return hashlib.md5("/".join(str(p) for p in ("detr3d-synthetic", *parts)).encode()).hexdigest()


class _IndexOutOfRange(ValueError, IndexError):
    """Raised for a bad index: a ValueError per the dataset contract, an IndexError so iteration stops."""


class SyntheticNuScenes(torch.utils.data.Dataset):
    """The procedural nuScenes stand-in; ``ds[i]`` is the sample dict of ARCHITECTURE.md.

    ``split`` "train" or "val" (disjoint random streams); ``num_samples`` defaults to 700 / 150;
    ``image_scale`` resizes 1600x900 (0.14 -> 224x126, padded to 224x128); samples ``i`` with the same
    ``i // samples_per_scene`` form one scene, frames 0.5 s apart; ``cache_mb`` MiB of renders are kept
    in memory (`RenderCache`: uint8 pictures + annotations, 0.25 MiB per sample at scale 0.1), so later
    visits of a kept index skip the rendering and give the same sample bit for bit; 0 keeps none.
    """

    def __init__(
        self,
        split: str = "train",
        num_samples: int | None = None,
        image_scale: float = 0.14,
        seed: int = 0,
        samples_per_scene: int = 10,
        normalization: str | Sequence[Any] = "pytorch",
        cache_mb: float = 0.0,
    ) -> None:
        if split not in SPLITS:
            raise ValueError(f"split: expected one of {tuple(SPLITS)}, got {split!r}")
        if num_samples is None:
            num_samples = DEFAULT_NUM_SAMPLES[split]
        if isinstance(num_samples, bool) or not isinstance(num_samples, int | np.integer) or num_samples < 1:
            raise ValueError(f"num_samples: expected a positive int, got {num_samples!r}")
        if (
            isinstance(image_scale, bool)
            or not isinstance(image_scale, int | float)
            or not (math.isfinite(image_scale) and image_scale > 0)
        ):
            raise ValueError(f"image_scale: expected a positive finite number, got {image_scale!r}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
        if (
            isinstance(samples_per_scene, bool)
            or not isinstance(samples_per_scene, int | np.integer)
            or samples_per_scene < 1
        ):
            raise ValueError(f"samples_per_scene: expected a positive int, got {samples_per_scene!r}")
        if (
            isinstance(cache_mb, bool)
            or not isinstance(cache_mb, int | float)
            or not (math.isfinite(cache_mb) and cache_mb >= 0)
        ):
            raise ValueError(f"cache_mb: expected a non-negative finite number of MiB, got {cache_mb!r}")
        self.split, self.num_samples, self.image_scale = split, int(num_samples), float(image_scale)
        self.seed, self.samples_per_scene = int(seed), int(samples_per_scene)
        self.normalization = resolve_normalization(normalization)
        self.rig = camera_rig(self.image_scale)
        self._cams = rig_cameras(self.rig)
        self.lidar2img = torch.from_numpy(self.rig.lidar2img.astype(np.float32))
        self.cache = RenderCache(int(cache_mb * 2**20))

    def normalize(self, raw: np.ndarray, padded: tuple[int, int]) -> torch.Tensor:
        """uint8 RGB (N, h, w, 3) -> float32 (N, 3, H, W) in this dataset's normalisation, zero-padded."""
        return normalize_images(raw, padded, self.normalization)

    def __len__(self) -> int:
        return self.num_samples

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the padded images."""
        return self.rig.padded_size

    def _check_index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, int | np.integer):
            raise ValueError(f"index: expected an int, got {index!r}")
        position = int(index) + (self.num_samples if index < 0 else 0)
        if not 0 <= position < self.num_samples:
            raise _IndexOutOfRange(f"index: {index} out of range for {self.num_samples} samples")
        return position

    def _scene(self, scene_index: int) -> Scene:
        """The scene (global frame) behind samples ``scene_index * samples_per_scene ...``."""
        seq = np.random.SeedSequence([self.seed, SPLITS[self.split], scene_index, 0])
        return generate_scene(np.random.default_rng(seq), self.samples_per_scene, self.rig)

    def annotations(self, index: int) -> dict[str, Any]:
        """The sample without rendering (about 5 ms): ``gt_*`` and ``meta`` without the pixel counts."""
        index = self._check_index(index)
        scene_index, frame = divmod(index, self.samples_per_scene)
        out = self._annotate(index, self._scene(scene_index), frame)
        del out["_rows"], out["_geo"]
        return out

    def _annotate(self, index: int, scene: Scene, frame: int) -> dict[str, Any]:
        """gt of the scene objects inside PC_RANGE at ``frame``, meta, and the frame geometry for rendering."""
        scene_index = index // self.samples_per_scene
        ego2global = ego_to_global(scene, frame)
        lidar2ego = self.rig.lidar2ego
        geo = frame_boxes(scene, frame, ego2global, lidar2ego)
        is_object = scene.label >= 0
        inside = is_object & np.all(np.abs(geo["boxes"][:, :2]) < PC_RANGE[3], axis=1)
        rows = np.flatnonzero(inside)
        labels = scene.label[rows]
        boxes = geo["boxes"][rows]
        attrs = [
            attribute_from_speed(CLASSES[lab], float(b[7]), float(b[8]))
            for lab, b in zip(labels, boxes, strict=True)
        ]
        first = scene_index * self.samples_per_scene
        last = min(first + self.samples_per_scene, self.num_samples) - 1
        tok = (self.seed, self.split)
        meta = {
            "sample_token": _hash_token(*tok, "sample", index),
            "scene_token": _hash_token(*tok, "scene", scene_index),
            "prev": _hash_token(*tok, "sample", index - 1) if index > first else "",
            "next": _hash_token(*tok, "sample", index + 1) if index < last else "",
            "timestamp": _BASE_TIME_US
            + SPLITS[self.split] * _SPLIT_TIME_US
            + scene_index * _SCENE_TIME_US
            + frame * FRAME_DT_US,
            "frame_index": frame,
            "cam_names": list(CAM_NAMES),
            "lidar2ego": lidar2ego.copy(),
            "ego2global": ego2global,
            "instance_ids": rows.astype(np.int64),
            "image_size_unpadded": self.rig.image_size,
        }
        return {
            "gt_boxes": torch.from_numpy(boxes.astype(np.float32)).reshape(-1, 9),
            "gt_labels": torch.from_numpy(labels.astype(np.int64)),
            "gt_attributes": torch.tensor(
                [ATTRIBUTES.index(a) if a else -1 for a in attrs], dtype=torch.int64
            ),
            "meta": meta,
            "_rows": rows,
            "_geo": geo,
        }

    def render_sample(self, index: int) -> dict[str, Any]:
        """The sample with raw pictures: everything of ``__getitem__`` except ``images``, plus

        ``images_uint8`` (N, h, w, 3) RGB before padding, ``ids`` (N, h, w) int32 gt row hit by each pixel
        (-1: ground, sky, clutter or an object outside PC_RANGE) and ``depth`` (N, h, w) float32 camera z.
        """
        index = self._check_index(index)
        scene_index, frame = divmod(index, self.samples_per_scene)
        scene = self._scene(scene_index)
        out = self._annotate(index, scene, frame)
        geo, rows = out.pop("_geo"), out.pop("_rows")
        ego2global = out["meta"]["ego2global"]
        ids, depth, rgb = render(self._cams, self.rig, scene, geo["centre_ego"], geo["yaw_ego"], ego2global)
        noise_rng = np.random.default_rng(np.random.SeedSequence([self.seed, SPLITS[self.split], index, 1]))
        exposure = noise_rng.uniform(0.92, 1.08, size=(len(CAM_NAMES), 1, 1, 1))
        noise = noise_rng.random(rgb.shape, dtype=np.float32) - np.float32(0.5)
        rgb = rgb * exposure.astype(np.float32) + np.float32(_NOISE_SPAN) * noise
        raw = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
        to_row = np.full(len(scene.label), -1, dtype=np.int32)
        to_row[rows] = np.arange(len(rows), dtype=np.int32)
        row_ids = np.where(ids >= 0, to_row[np.maximum(ids, 0)], -1).astype(np.int32)
        per_cam = np.stack(
            [np.bincount(r[r >= 0], minlength=len(rows)) for r in row_ids.reshape(len(CAM_NAMES), -1)]
        )
        out["meta"]["num_pts"] = per_cam.sum(axis=0).astype(np.int64)
        out["meta"]["num_cams_visible"] = (per_cam > 0).sum(axis=0).astype(np.int64)
        out.update(
            images_uint8=raw,
            ids=row_ids,
            depth=depth,
            image_size=self.rig.padded_size,
            lidar2img=self.lidar2img.clone(),
        )
        return out

    def __getitem__(self, index: int) -> dict[str, Any]:
        """The contract sample: images, image_size, lidar2img, gt_boxes, gt_labels, gt_attributes, meta.

        From the render cache when the index is in it (copies: a caller cannot change the cached sample)."""
        index = self._check_index(index)
        entry = self.cache.get(index)
        if entry is None:
            rendered = self.render_sample(index)
            entry = CachedRender(
                rendered["images_uint8"],
                {k: rendered[k] for k in ("gt_boxes", "gt_labels", "gt_attributes", "meta")},
            )
            self.cache.put(index, entry)
        gt = entry.annotations
        return {
            "images": self.normalize(entry.raw, self.rig.padded_size),
            "image_size": self.rig.padded_size,
            "lidar2img": self.lidar2img.clone(),
            "gt_boxes": gt["gt_boxes"].clone(),
            "gt_labels": gt["gt_labels"].clone(),
            "gt_attributes": gt["gt_attributes"].clone(),
            "meta": copy.deepcopy(gt["meta"]),
        }
