"""The nuScenes camera rig (log n015): sensor poses, scaled intrinsics and the lidar-to-image matrices.

The calibration ships verbatim as ``nuscenes_rig_n015.json`` next to this module. Frames follow nuScenes:
ego x forward, y left, z up (origin on the ground); camera x right, y down, z forward; LIDAR_TOP x right,
y forward, z up, 1.84 m above the ego origin. Every 4x4 here maps homogeneous column vectors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from detr3d.geometry import quaternion_to_matrix
from detr3d_ops._messages import shown

#: The camera order of the contract (and of the mmdet3d nuScenes infos).
CAM_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

#: Size (H, W) of the full-resolution nuScenes image the JSON intrinsics belong to.
FULL_IMAGE_SIZE: tuple[int, int] = (900, 1600)
#: The largest image scale: 1 is the cameras' own 1600x900 and a larger scale only upsamples (at 100, one
#: sample of six cameras would take 100 GiB).
MAX_IMAGE_SCALE = 1.0

RIG_FILE = "nuscenes_rig_n015.json"


@lru_cache(maxsize=1)
def _rig_text() -> str:
    return resources.files("detr3d.datasets").joinpath(RIG_FILE).read_text(encoding="utf-8")


def load_rig() -> dict[str, Any]:
    """The parsed rig JSON (a fresh dict each call, so callers may mutate it)."""
    return json.loads(_rig_text())


def _sensor_dict(sensor: str | dict[str, Any]) -> dict[str, Any]:
    if isinstance(sensor, str):
        sensors = load_rig()["sensors"]
        if sensor not in sensors:
            raise ValueError(f"sensor: expected one of {sorted(sensors)}, got {sensor!r}")
        return sensors[sensor]
    return sensor


def sensor_to_ego(sensor: str | dict[str, Any]) -> np.ndarray:
    """4x4 float64 sensor-to-ego transform of a rig sensor (its name or its JSON entry)."""
    entry = _sensor_dict(sensor)
    mat = np.eye(4)
    mat[:3, :3] = quaternion_to_matrix(entry["rotation"])
    mat[:3, 3] = np.asarray(entry["translation"], dtype=np.float64)
    return mat


def scaled_image_size(image_scale: float) -> tuple[int, int]:
    """(H, W) of the 1600x900 image resized by ``image_scale`` (rounded), before padding."""
    number = isinstance(image_scale, int | float) and not isinstance(image_scale, bool)
    if not (number and 0 < image_scale <= MAX_IMAGE_SCALE):  # exact for any int; NaN fails
        raise ValueError(
            f"image_scale: expected a number in (0, {MAX_IMAGE_SCALE:g}] (1: the cameras' 1600x900; larger "
            f"only upsamples), got {shown(image_scale)}"
        )
    h = int(round(FULL_IMAGE_SIZE[0] * image_scale))
    w = int(round(FULL_IMAGE_SIZE[1] * image_scale))
    if h < 1 or w < 1:
        raise ValueError(f"image_scale: {image_scale} gives an empty image")
    return h, w


def padded_size(image_size: tuple[int, int], divisor: int = 32) -> tuple[int, int]:
    """(H, W) rounded up to a multiple of ``divisor`` (padding goes at the bottom and right)."""
    if divisor < 1:
        raise ValueError(f"divisor: expected >= 1, got {divisor}")
    h, w = image_size
    return -(-h // divisor) * divisor, -(-w // divisor) * divisor


def scaled_intrinsics(sensor: str | dict[str, Any], image_size: tuple[int, int]) -> np.ndarray:
    """4x4 float64 K4 of a camera for the image resized to ``image_size`` (H, W).

    Rows 0 and 1 of K scale by W/1600 and H/900 (pixel i spans [i, i + 1), so its centre is i + 0.5);
    padding at the bottom/right does not move the principal point.
    """
    entry = _sensor_dict(sensor)
    k = np.asarray(entry["camera_intrinsic"], dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError("sensor: has no 3x3 camera_intrinsic (not a camera)")
    h, w = image_size
    k = k.copy()
    k[0] *= w / FULL_IMAGE_SIZE[1]
    k[1] *= h / FULL_IMAGE_SIZE[0]
    k4 = np.eye(4)
    k4[:3, :3] = k
    return k4


@dataclass(frozen=True)
class CameraRig:
    """The six cameras at one image size; arrays are float64, first axis in ``CAM_NAMES`` order.

    ``intrinsics`` (N, 4, 4) K4; ``cam2ego`` (N, 4, 4); ``lidar2ego`` (4, 4); ``cam2lidar`` (N, 4, 4);
    ``lidar2img`` (N, 4, 4) = K4 @ inv(cam2lidar); ``image_size`` (H, W) of the resized image and
    ``padded_size`` (H, W) after padding to a multiple of the divisor.
    """

    cam_names: tuple[str, ...]
    intrinsics: np.ndarray
    cam2ego: np.ndarray
    lidar2ego: np.ndarray
    cam2lidar: np.ndarray
    lidar2img: np.ndarray
    image_size: tuple[int, int]
    padded_size: tuple[int, int]


def camera_rig(
    image_scale: float = 0.14, image_size: tuple[int, int] | None = None, pad_divisor: int = 32
) -> CameraRig:
    """The rig for images resized by ``image_scale`` (or to an explicit ``image_size`` (H, W)).

    cam2lidar = inv(lidar2ego) @ cam2ego (one shared ego pose: all sensors fire together), and
    lidar2img = K4 @ inv(cam2lidar) maps homogeneous LIDAR_TOP points to (u z, v z, z, 1).
    """
    if image_size is None:
        size = scaled_image_size(image_scale)
    else:
        size = (int(image_size[0]), int(image_size[1]))
        if size[0] < 1 or size[1] < 1:
            raise ValueError(f"image_size: expected positive (H, W), got {image_size!r}")
    rig = load_rig()["sensors"]
    lidar2ego = sensor_to_ego(rig["LIDAR_TOP"])
    cam2ego = np.stack([sensor_to_ego(rig[name]) for name in CAM_NAMES])
    intrinsics = np.stack([scaled_intrinsics(rig[name], size) for name in CAM_NAMES])
    cam2lidar = np.linalg.inv(lidar2ego)[None] @ cam2ego
    lidar2img = intrinsics @ np.linalg.inv(cam2lidar)
    return CameraRig(
        cam_names=CAM_NAMES,
        intrinsics=intrinsics,
        cam2ego=cam2ego,
        lidar2ego=lidar2ego,
        cam2lidar=cam2lidar,
        lidar2img=lidar2img,
        image_size=size,
        padded_size=padded_size(size, pad_divisor),
    )
