"""An embedded procedural nuScenes: six ray-cast camera views of boxes in the real n015 camera rig.

Why: the project must train and be tested without downloading nuScenes, yet the model must not be able to
tell this dataset from the nuScenes loader. So every sample uses the nuScenes conventions exactly (LIDAR_TOP
frame boxes, 2 Hz keyframes, real calibration, global ego poses, the 10 classes with their sizes, speeds and
attributes) and the images are exact renderings of those boxes: every pixel of each camera is ray-cast
against the oriented boxes (slab test, nearest hit wins), a textured ground plane and a sky.

A scene is ``samples_per_scene`` keyframes 0.5 s apart. The ego drives along an arc in the global frame;
objects move with constant global velocity (static ones have exactly 0), so ``gt`` velocity = displacement
/ 0.5 s between consecutive samples. Velocities are global velocities rotated into the lidar frame (the
mmdet3d convention: not ego-motion compensated). The ground is the ego z = 0 plane (about z = -1.84 m in the
lidar frame, tilted by the lidar's 1.4 degree mounting); boxes stand upright on it and their lidar-frame
yaw is the heading's azimuth, as in the mmdet3d infos.

Appearance a small CNN can learn: a class colour and class texture (window bands, stripes, checker, dots,
cone bands ...), a light front face and a dark red back face (heading is visible), a darker top, Lambert
shading from a per-scene sun, fog, clutter that is not an object (poles, blobs, distant buildings), mild
ground texture, per-camera exposure jitter and pixel noise. Nothing is cached or read from disk except the
rig JSON: the scene of a sample is regenerated from (seed, split, scene index) and the sample's noise from
(seed, split, index), so a given index is bit-identical on every call and in every worker.

Cost (measured, one core of the 2-core dev machine, default scale 0.14): about 30 ms per sample (scene
5 ms, ray casting 5 ms, shading 15 ms, noise and normalisation 5 ms); ``annotations`` alone about 5 ms.
Statistics of the default train split (700 samples): 10-30 boxes per sample (mean 19); classes car 32%,
pedestrian 19%, barrier 13%, traffic_cone 12%, truck 9%, trailer 4%, bus 3%, motorcycle 3%,
construction_vehicle 3%, bicycle 2%; 16% of the centres beyond 45 m; about 10% of the boxes have no
visible pixel (``num_pts`` 0) and about 25% are seen by two cameras.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from detr3d.classes import ATTRIBUTES, CLASSES, attribute_from_speed
from detr3d.datasets.rig import CAM_NAMES, CameraRig, camera_rig
from detr3d.datasets.sample import normalize_images

__all__ = [
    "DEFAULT_NUM_SAMPLES",
    "PC_RANGE",
    "SPLITS",
    "SyntheticNuScenes",
]

#: Split name -> code mixed into every seed; train and val therefore draw disjoint random streams.
SPLITS: dict[str, int] = {"train": 0, "val": 1}
DEFAULT_NUM_SAMPLES: dict[str, int] = {"train": 700, "val": 150}
FRAME_DT = 0.5  # seconds between keyframes (nuScenes keyframes at 2 Hz)
FRAME_DT_US = 500_000
_BASE_TIME_US = 1_533_000_000_000_000  # mid 2018, like nuScenes timestamps
_SPLIT_TIME_US = 10**13  # splits ~4 months apart: timestamps never collide
_SCENE_TIME_US = 60_000_000  # scenes start a minute apart
PC_RANGE: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
MIN_OBJECTS, MAX_OBJECTS = 10, 30  # boxes per sample inside PC_RANGE

#: ImageNet statistics of RGB values in 0-255 ("pytorch" style normalisation).

_EGO_MIDDLE_X = 1.4  # ego-frame x of the ego car's middle (the ego origin is the rear axle)
_EGO_RADIUS = 2.6
_NEAR_RANGE, _FAR_RANGE = 45.0, 60.0
_FAR_FRACTION, _OVERLAP_FRACTION = 0.15, 0.2
_NOISE_SPAN = 10.0  # uniform pixel noise in [-5, 5] (std 2.9 in 0-255 units)
_SKY, _GROUND = -2, -1  # item-id buffer codes besides item indices >= 0


@dataclass(frozen=True)
class _ClassSpec:
    """Per-class generation statistics: mean (w, l, h) in m, sampling weight, motion and colours."""

    size: tuple[float, float, float]
    length_sigma: float
    weight: float
    p_moving: float
    speed: tuple[float, float]
    colours: tuple[tuple[int, int, int], ...]  # pattern colours 0, 1, 2 (0 is the class colour)
    road_aligned: float  # probability that the yaw follows the road (the ego heading)


_GLASS, _WHITE, _DARK = (35, 42, 52), (245, 245, 245), (25, 25, 30)

# Weights are the nuScenes train box counts to the power 0.7: the same order (car, pedestrian, barrier,
# traffic_cone, truck, ...) with rare classes a little less rare, so 700 samples hold enough of each.
_SPECS: dict[str, _ClassSpec] = {
    "car": _ClassSpec(
        (1.95, 4.62, 1.73), 0.07, 0.327, 0.40, (2.0, 12.0), ((35, 85, 205), _GLASS, _DARK), 0.7
    ),
    "truck": _ClassSpec(
        (2.51, 6.93, 2.84), 0.15, 0.096, 0.30, (2.0, 10.0), ((200, 110, 40), _WHITE, _DARK), 0.7
    ),
    "trailer": _ClassSpec(
        (2.90, 12.29, 3.87), 0.12, 0.039, 0.20, (2.0, 8.0), ((150, 150, 165), (95, 60, 145), _DARK), 0.8
    ),
    "bus": _ClassSpec(
        (2.94, 11.19, 3.47), 0.08, 0.029, 0.50, (2.0, 10.0), ((230, 200, 30), _GLASS, _DARK), 0.8
    ),
    "construction_vehicle": _ClassSpec(
        (2.73, 6.37, 3.19), 0.15, 0.028, 0.10, (0.5, 3.0), ((120, 180, 40), (240, 240, 60), _DARK), 0.4
    ),
    "bicycle": _ClassSpec(
        (0.60, 1.70, 1.28), 0.07, 0.023, 0.50, (1.5, 6.0), ((20, 190, 190), _WHITE, _DARK), 0.5
    ),
    "motorcycle": _ClassSpec(
        (0.77, 2.11, 1.47), 0.07, 0.024, 0.50, (2.0, 10.0), ((190, 30, 170), _DARK, _WHITE), 0.5
    ),
    "pedestrian": _ClassSpec(
        (0.67, 0.73, 1.77), 0.07, 0.186, 0.70, (0.5, 2.0), ((215, 55, 55), (40, 40, 95), (230, 180, 150)), 0.0
    ),
    "traffic_cone": _ClassSpec(
        (0.41, 0.41, 1.07), 0.07, 0.105, 0.0, (0.0, 0.0), ((255, 110, 0), _WHITE, _DARK), 0.0
    ),
    "barrier": _ClassSpec(
        (2.53, 0.50, 0.98), 0.07, 0.142, 0.0, (0.0, 0.0), ((240, 240, 240), (200, 25, 25), _DARK), 0.6
    ),
}
_CLASS_PROBS = np.array([_SPECS[name].weight for name in CLASSES]) / sum(s.weight for s in _SPECS.values())
_PLAIN, _STRIPES, _WINDOWS = 10, 11, 12  # clutter texture patterns (objects use their label)


def _hash_token(*parts: Any) -> str:
    """A nuScenes-like 32-hex token, deterministic in ``parts``."""
    return hashlib.md5("/".join(str(p) for p in ("detr3d-synthetic", *parts)).encode()).hexdigest()


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rigid_inverse(mat: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (..., 4, 4): (R, t) -> (R^T, -R^T t); cheaper than linalg.inv."""
    out = np.zeros_like(mat)
    rot_t = np.swapaxes(mat[..., :3, :3], -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ mat[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------------------------------------- scene generation


@dataclass
class _Scene:
    """One scene in the global frame; K items (objects then clutter), F frames.

    ``xy0`` (K, 2) position at t = 0, ``vel`` (K, 2) global velocity, ``yaw`` (K,) global heading,
    ``dims`` (K, 3) (w, l, h), ``label`` (K,) class index or -1 for clutter, ``pattern`` (K,),
    ``colours`` (K, 3, 3) RGB 0-255, ``oriented`` (K,) whether front/back faces are tinted.
    ``ego_xy`` (F, 2) and ``ego_yaw`` (F,) the ego pose per frame; ``sun`` (3,) global light direction.
    """

    xy0: np.ndarray
    vel: np.ndarray
    yaw: np.ndarray
    dims: np.ndarray
    label: np.ndarray
    pattern: np.ndarray
    colours: np.ndarray
    oriented: np.ndarray
    ego_xy: np.ndarray
    ego_yaw: np.ndarray
    sun: np.ndarray
    ground: np.ndarray  # (3,) ground RGB
    ground_phase: np.ndarray  # (3,) texture phases
    fog_distance: float


def _ego_path(rng: np.random.Generator, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Ego positions (F, 2) and headings (F,) along a constant-speed arc far from the global origin."""
    speed = 0.0 if rng.random() < 0.25 else rng.uniform(2.0, 9.0)
    rate = rng.uniform(-0.08, 0.08)
    yaw0 = rng.uniform(-np.pi, np.pi)
    origin = rng.uniform(300.0, 1800.0, size=2)
    t = np.arange(num_frames) * FRAME_DT
    yaw = yaw0 + rate * t
    if abs(rate) < 1e-6:
        offset = speed * t[:, None] * np.array([math.cos(yaw0), math.sin(yaw0)])
    else:
        r = speed / rate
        offset = np.stack([r * (np.sin(yaw) - math.sin(yaw0)), -r * (np.cos(yaw) - math.cos(yaw0))], axis=1)
    return origin + offset, yaw


class _Placer:
    """Rejection sampler keeping bounding circles of all items apart in BEV at every frame."""

    def __init__(self, ego_xy: np.ndarray, ego_yaw: np.ndarray) -> None:
        fwd = np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], axis=1)
        self.ego_centre = ego_xy + _EGO_MIDDLE_X * fwd  # (F, 2)
        self.items: dict[int, tuple[np.ndarray, float]] = {}  # key -> (track (F, 2), radius)
        self._next_key = 0
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cache is None:
            values = list(self.items.values())
            self._cache = (np.stack([t for t, _ in values]), np.array([r for _, r in values]))
        return self._cache

    def fits(self, track: np.ndarray, radius: float) -> bool:
        """Whether an item of bounding ``radius`` on ``track`` (F, 2) stays clear of all items and the ego."""
        if np.min(np.linalg.norm(track - self.ego_centre, axis=1)) < radius + _EGO_RADIUS + 0.5:
            return False
        if not self.items:
            return True
        tracks, radii = self._arrays()
        gaps = np.sqrt(((tracks - track[None]) ** 2).sum(axis=2).min(axis=1))
        return bool(np.all(gaps >= radii + radius + 0.3))

    def add(self, track: np.ndarray, radius: float) -> int:
        self._next_key += 1
        self.items[self._next_key] = (track, radius)
        self._cache = None
        return self._next_key

    def remove(self, key: int) -> None:
        del self.items[key]
        self._cache = None


def _overlap_azimuths(rig: CameraRig) -> np.ndarray:
    """(A, 2) ego-frame azimuth intervals (rad) seen by two horizontally adjacent cameras."""
    intervals = []
    for k4, c2e in zip(rig.intrinsics, rig.cam2ego, strict=True):
        fx, cx = k4[0, 0], k4[0, 2]
        axis = c2e[:3, 2]
        yaw = math.atan2(axis[1], axis[0])
        # image left (u = 0) looks to the camera's left = larger azimuth
        intervals.append((yaw - math.atan((rig.image_size[1] - cx) / fx), yaw + math.atan(cx / fx)))
    out = []
    for i, (lo_i, hi_i) in enumerate(intervals):
        for lo_j, hi_j in intervals[i + 1 :]:
            for shift in (-2 * np.pi, 0.0, 2 * np.pi):
                lo, hi = max(lo_i, lo_j + shift), min(hi_i, hi_j + shift)
                if 0.0 < hi - lo < 0.5:  # adjacent cameras share a narrow wedge
                    out.append((lo, hi))
    return np.array(out)


def _object_heading(rng: np.random.Generator, spec: _ClassSpec, road: float, moving: bool) -> float:
    """Global yaw: mostly along/across the road (the ego heading) for vehicles, else uniform."""
    if rng.random() < (0.75 if moving and spec.road_aligned > 0 else spec.road_aligned):
        turns = (0.0, np.pi) if moving else (0.0, np.pi, np.pi / 2, -np.pi / 2)
        return float(_wrap(road + turns[rng.integers(len(turns))] + rng.normal(0.0, 0.06)))
    return float(rng.uniform(-np.pi, np.pi))


def _sample_object(
    rng: np.random.Generator,
    label: int,
    frame: int,
    scene_ego: tuple[np.ndarray, np.ndarray],
    overlaps: np.ndarray,
    lidar_x: float,
    max_range: float | None = None,
) -> dict[str, Any]:
    """An object of class ``label`` near the ego at ``frame``: size, track (F, 2), velocity, yaw.

    The distance from LIDAR_TOP is mostly below 45 m (visible), sometimes 45-60 m; a fraction of the
    objects sits in the azimuth wedges two adjacent cameras share.
    """
    ego_xy, ego_yaw = scene_ego
    spec = _SPECS[CLASSES[label]]
    sigma = np.array([0.07, spec.length_sigma, 0.07])
    dims = np.asarray(spec.size) * np.exp(np.clip(rng.normal(0.0, sigma), -2.5 * sigma, 2.5 * sigma))
    radius = 0.5 * math.hypot(dims[0], dims[1])
    if max_range is None and rng.random() < _OVERLAP_FRACTION and len(overlaps):
        lo, hi = overlaps[rng.integers(len(overlaps))]
        azimuth = rng.uniform(lo, hi)
    else:
        azimuth = rng.uniform(-np.pi, np.pi)
    near = max_range is not None or rng.random() > _FAR_FRACTION
    r_min = 3.5 + radius
    dist = rng.uniform(r_min, max_range or _NEAR_RANGE) if near else rng.uniform(_NEAR_RANGE, _FAR_RANGE)
    heading = ego_yaw[frame]
    lidar_xy = ego_xy[frame] + lidar_x * np.array([math.cos(heading), math.sin(heading)])
    anchor = lidar_xy + dist * np.array([math.cos(heading + azimuth), math.sin(heading + azimuth)])
    moving = rng.random() < spec.p_moving
    yaw = _object_heading(rng, spec, heading, moving)
    speed = rng.uniform(*spec.speed) if moving else 0.0
    vel = speed * np.array([math.cos(yaw), math.sin(yaw)]) if moving else np.zeros(2)
    t = (np.arange(len(ego_yaw)) - frame) * FRAME_DT
    return {
        "label": label,
        "dims": dims,
        "radius": radius,
        "track": anchor + t[:, None] * vel,
        "vel": vel,
        "yaw": yaw,
    }


def _object_colours(rng: np.random.Generator, label: int) -> np.ndarray:
    """(3, 3) pattern colours of one object: the class colours with brightness and tint jitter."""
    base = np.asarray(_SPECS[CLASSES[label]].colours, dtype=np.float64)
    jitter = rng.uniform(0.85, 1.15) * base + rng.normal(0.0, 8.0, size=(3, 3))
    return np.clip(jitter, 0.0, 255.0)


def _sample_clutter(
    rng: np.random.Generator, kind: str, centre: np.ndarray, yaw_ref: float
) -> tuple[np.ndarray, float, np.ndarray, int, np.ndarray]:
    """A distractor: position (2,), yaw, dims (w, l, h), pattern, colours (3, 3)."""
    if kind == "pole":
        side = rng.uniform(0.15, 0.35)
        dims = np.array([side, side, rng.uniform(3.0, 7.0)])
        grey = rng.uniform(50.0, 150.0)
        colours = np.array([[grey, grey, grey * 1.05]] * 3)
        dist, pattern = rng.uniform(4.0, 55.0), _PLAIN
    elif kind == "blob":
        dims = np.array([rng.uniform(0.5, 2.5), rng.uniform(0.5, 2.5), rng.uniform(0.4, 2.2)])
        colours = rng.uniform(30.0, 230.0, size=(3, 3))
        dist, pattern = rng.uniform(4.0, 55.0), (_STRIPES if rng.random() < 0.5 else _PLAIN)
    else:  # distant building
        dims = np.array([rng.uniform(6.0, 25.0), rng.uniform(6.0, 25.0), rng.uniform(4.0, 16.0)])
        wall = rng.uniform(110.0, 200.0) * np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.8, 1.0)])
        colours = np.stack([wall, np.array([50.0, 60.0, 72.0]), wall])
        dist, pattern = rng.uniform(60.0, 110.0), _WINDOWS
    azimuth = rng.uniform(-np.pi, np.pi)
    xy = centre + dist * np.array([math.cos(azimuth), math.sin(azimuth)])
    yaw = yaw_ref + rng.normal(0.0, 0.1) if kind == "building" else rng.uniform(-np.pi, np.pi)
    return xy, float(yaw), dims, pattern, colours


def _lidar_xy(
    tracks: np.ndarray, heights: np.ndarray, ego_xy: np.ndarray, ego_yaw: np.ndarray, ego2lidar: np.ndarray
) -> np.ndarray:
    """Lidar-frame xy (K, F, 2) of box centres with global tracks (K, F, 2) and heights (K,)."""
    rel = tracks - ego_xy[None]
    c, s = np.cos(ego_yaw)[None], np.sin(ego_yaw)[None]
    ego = np.stack(
        [
            c * rel[..., 0] + s * rel[..., 1],
            -s * rel[..., 0] + c * rel[..., 1],
            np.broadcast_to(heights[:, None] / 2, rel.shape[:2]),
        ],
        axis=-1,
    )
    return (ego @ ego2lidar[:3, :3].T + ego2lidar[:3, 3])[..., :2]


def _generate_scene(rng: np.random.Generator, num_frames: int, rig: CameraRig) -> _Scene:
    """Place objects (10-30 inside PC_RANGE in every frame), then clutter, all apart in BEV."""
    ego_xy, ego_yaw = _ego_path(rng, num_frames)
    placer = _Placer(ego_xy, ego_yaw)
    overlaps = _overlap_azimuths(rig)
    lidar_x = float(rig.lidar2ego[0, 3])  # azimuths and ranges are measured from LIDAR_TOP
    objects: list[dict[str, Any]] = []

    def try_add(frame: int, max_range: float | None = None) -> None:
        label = int(rng.choice(len(CLASSES), p=_CLASS_PROBS))  # drawn once: rejection must not bias classes
        for _ in range(40):
            obj = _sample_object(rng, label, frame, (ego_xy, ego_yaw), overlaps, lidar_x, max_range)
            if placer.fits(obj["track"], obj["radius"]):
                obj["key"] = placer.add(obj["track"], obj["radius"])
                objects.append(obj)
                return

    for _ in range(int(rng.integers(16, 27))):
        try_add(int(rng.integers(num_frames)))
    clutter: list[tuple[np.ndarray, float, np.ndarray, int, np.ndarray]] = []
    mid = num_frames // 2
    for kind, count in (
        ("pole", rng.integers(4, 11)),
        ("blob", rng.integers(4, 11)),
        ("building", rng.integers(6, 15)),
    ):
        for _ in range(int(count)):
            for _ in range(20):
                xy, yaw, dims, pattern, colours = _sample_clutter(rng, kind, ego_xy[mid], float(ego_yaw[mid]))
                track = np.broadcast_to(xy, (num_frames, 2))
                if placer.fits(track, 0.5 * math.hypot(dims[0], dims[1])):
                    placer.add(track, 0.5 * math.hypot(dims[0], dims[1]))
                    clutter.append((xy, yaw, dims, pattern, colours))
                    break
    ego2lidar = _rigid_inverse(rig.lidar2ego)
    for _ in range(80):  # balance the per-frame box count inside the range
        tracks = np.stack([o["track"] for o in objects]).reshape(-1, num_frames, 2)
        heights = np.array([o["dims"][2] for o in objects], dtype=np.float64)
        inside = np.all(np.abs(_lidar_xy(tracks, heights, ego_xy, ego_yaw, ego2lidar)) < PC_RANGE[3], axis=-1)
        counts = inside.sum(axis=0)  # (F,)
        if counts.max() > MAX_OBJECTS:
            victims = np.flatnonzero(inside[:, counts.argmax()])
            victim = int(victims[rng.integers(len(victims))])
            placer.remove(objects.pop(victim)["key"])
        elif counts.min() < MIN_OBJECTS:
            before = len(objects)
            try_add(int(counts.argmin()), max_range=40.0)
            if len(objects) == before:
                try_add(int(counts.argmin()), max_range=25.0)
        else:
            break
    return _assemble_scene(rng, objects, clutter, ego_xy, ego_yaw)


def _assemble_scene(
    rng: np.random.Generator,
    objects: list[dict[str, Any]],
    clutter: list[tuple[np.ndarray, float, np.ndarray, int, np.ndarray]],
    ego_xy: np.ndarray,
    ego_yaw: np.ndarray,
) -> _Scene:
    """Pack objects then clutter into the arrays of a ``_Scene`` and draw its lighting."""
    n_obj, n_clu = len(objects), len(clutter)
    labels = np.array([o["label"] for o in objects] + [-1] * n_clu, dtype=np.int64)
    sun_azimuth, sun_elevation = rng.uniform(-np.pi, np.pi), rng.uniform(0.45, 1.15)
    sun = np.array(
        [
            math.cos(sun_azimuth) * math.cos(sun_elevation),
            math.sin(sun_azimuth) * math.cos(sun_elevation),
            math.sin(sun_elevation),
        ]
    )
    grey = rng.uniform(85.0, 120.0)
    return _Scene(
        xy0=np.array([o["track"][0] for o in objects] + [c[0] for c in clutter]).reshape(-1, 2),
        vel=np.array([o["vel"] for o in objects] + [np.zeros(2)] * n_clu).reshape(-1, 2),
        yaw=np.array([o["yaw"] for o in objects] + [c[1] for c in clutter], dtype=np.float64),
        dims=np.array([o["dims"] for o in objects] + [c[2] for c in clutter]).reshape(-1, 3),
        label=labels,
        pattern=np.array([o["label"] for o in objects] + [c[3] for c in clutter], dtype=np.int64),
        colours=np.array(
            [_object_colours(rng, o["label"]) for o in objects] + [c[4] for c in clutter]
        ).reshape(-1, 3, 3),
        oriented=np.arange(n_obj + n_clu) < n_obj,
        ego_xy=ego_xy,
        ego_yaw=ego_yaw,
        sun=sun,
        ground=grey * np.array([1.0, rng.uniform(0.97, 1.03), rng.uniform(0.95, 1.08)]),
        ground_phase=rng.uniform(0.0, 2 * np.pi, size=3),
        fog_distance=float(rng.uniform(150.0, 300.0)),
    )


# -------------------------------------------------------------------------------------------- ray casting


@dataclass(frozen=True)
class _Cameras:
    """Per-pixel constants of the rig, computed once per dataset: N cameras of h x w pixels, P = N h w.

    ``origins`` (N, 3) float64 ego-frame camera centres; ``dx``, ``dy``, ``dz`` (N, h, w) float32 ego-frame
    ray directions through the pixel centres (u + 0.5, v + 0.5), scaled to camera depth 1; ``dirs`` (P, 3)
    the same rays flat; ``ground_depth`` (N, h, w) camera depth of the ego z = 0 plane (inf above the
    horizon); ``ground_xy`` (P, 2) ego xy of that hit; ``ray_norm`` (P,) ray length per unit depth;
    ``sky_rgb`` (P, 3) the sky; ``camera`` (P,) camera index of each pixel.
    """

    origins: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    dz: np.ndarray
    dirs: np.ndarray
    ground_depth: np.ndarray
    ground_xy: np.ndarray
    ray_norm: np.ndarray
    sky_rgb: np.ndarray
    camera: np.ndarray


def _cameras(rig: CameraRig) -> _Cameras:
    """Precompute the rays, the ground hits and the sky of every pixel of the rig."""
    h, w = rig.image_size
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)  # (h, w, 3)
    dirs = np.stack(
        [
            pix @ (c2e[:3, :3] @ np.linalg.inv(k4[:3, :3])).T
            for k4, c2e in zip(rig.intrinsics, rig.cam2ego, strict=True)
        ]
    )  # (N, h, w, 3) float64
    origins = rig.cam2ego[:, :3, 3].copy()
    below = dirs[..., 2] < 0
    ground_depth = np.full(below.shape, np.inf)
    ground_depth[below] = (
        -np.broadcast_to(origins[:, None, None, 2], below.shape)[below] / dirs[..., 2][below]
    )
    ground_xy = np.where(
        below[..., None],
        origins[:, None, None, :2] + np.where(below, ground_depth, 0.0)[..., None] * dirs[..., :2],
        0.0,
    )
    norm = np.linalg.norm(dirs, axis=-1)
    a = np.clip(3.0 * dirs[..., 2] / norm, 0.0, 1.0)[..., None]
    sky = (1 - a) * np.array([190.0, 205.0, 225.0]) + a * np.array([80.0, 130.0, 210.0])
    f32 = np.float32
    return _Cameras(
        origins=origins,
        dx=np.ascontiguousarray(dirs[..., 0], dtype=f32),
        dy=np.ascontiguousarray(dirs[..., 1], dtype=f32),
        dz=np.ascontiguousarray(dirs[..., 2], dtype=f32),
        dirs=dirs.reshape(-1, 3).astype(f32),
        ground_depth=ground_depth.astype(f32),
        ground_xy=ground_xy.reshape(-1, 2).astype(f32),
        ray_norm=norm.reshape(-1).astype(f32),
        sky_rgb=sky.reshape(-1, 3).astype(f32),
        camera=np.repeat(np.arange(len(origins)), h * w),
    )


def _box_corners(centre: np.ndarray, yaw: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Corners (K, 8, 3) of upright boxes: centre (K, 3), yaw (K,), dims (K, 3) = (w, l, h)."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    local = 0.5 * signs[None] * dims[:, None, [1, 0, 2]]  # local x along l, y along w
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return centre[:, None] + np.stack([x, y, local[..., 2]], axis=-1)


def _screen_rects(corners: np.ndarray, rig: CameraRig) -> np.ndarray:
    """Pixel rectangles (N, K, 4) = (x0, y0, x1, y1) bounding each box in each camera; empty if unseen.

    A box with corners on both sides of a camera's image plane gets the whole image (conservative).
    """
    h, w = rig.image_size
    ego2cam = _rigid_inverse(rig.cam2ego)  # (N, 4, 4)
    cam = np.einsum("nij,kcj->nkci", ego2cam[:, :3, :3], corners) + ego2cam[:, None, None, :3, 3]
    z = cam[..., 2]
    k = rig.intrinsics
    front = z > 0.05
    all_front, any_front = front.all(-1), front.any(-1)
    z = np.where(front, z, 1.0)
    u = k[:, None, None, 0, 0] * cam[..., 0] / z + k[:, None, None, 0, 2]
    v = k[:, None, None, 1, 1] * cam[..., 1] / z + k[:, None, None, 1, 2]
    rects = np.empty(z.shape[:2] + (4,), dtype=np.int64)
    rects[..., 0] = np.floor(np.where(all_front, u.min(-1), 0.0).clip(-2, w + 2)) - 1
    rects[..., 1] = np.floor(np.where(all_front, v.min(-1), 0.0).clip(-2, h + 2)) - 1
    rects[..., 2] = np.ceil(np.where(all_front, u.max(-1), w).clip(-2, w + 2)) + 1
    rects[..., 3] = np.ceil(np.where(all_front, v.max(-1), h).clip(-2, h + 2)) + 1
    rects[..., [0, 2]] = rects[..., [0, 2]].clip(0, w)
    rects[..., [1, 3]] = rects[..., [1, 3]].clip(0, h)
    rects[~any_front] = 0
    return rects


def _slab(origin: float, direction: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit ray parameters of the slab |x| <= half for rays origin + t direction."""
    inv = 1.0 / direction
    centre = -origin * inv
    spread = half * np.abs(inv)
    return centre - spread, centre + spread


def _raycast(
    cams: _Cameras, centre: np.ndarray, yaw: np.ndarray, dims: np.ndarray, rects: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-hit item id (N, h, w) int32 (-1 ground, -2 sky) and camera depth (N, h, w) float32.

    The ground is the ego z = 0 plane; each box (centre (K, 3), yaw (K,), dims (K, 3) in the ego frame) is
    intersected by the slab test in its own frame, only over the pixels of its screen rectangle.
    """
    depth = cams.ground_depth.copy()
    ids = np.where(np.isfinite(depth), _GROUND, _SKY).astype(np.int32)
    half = 0.5 * dims[:, [1, 0, 2]]
    cos, sin = np.cos(yaw), np.sin(yaw)
    seen = (rects[..., 2] > rects[..., 0]) & (rects[..., 3] > rects[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        for cam, item in zip(*np.nonzero(seen), strict=True):
            x0, y0, x1, y1 = rects[cam, item].tolist()
            c, s = float(cos[item]), float(sin[item])
            ox, oy, oz = (cams.origins[cam] - centre[item]).tolist()
            dx, dy = cams.dx[cam, y0:y1, x0:x1], cams.dy[cam, y0:y1, x0:x1]
            in_x, out_x = _slab(c * ox + s * oy, c * dx + s * dy, float(half[item, 0]))
            in_y, out_y = _slab(-s * ox + c * oy, c * dy - s * dx, float(half[item, 1]))
            in_z, out_z = _slab(oz, cams.dz[cam, y0:y1, x0:x1], float(half[item, 2]))
            t_in = np.maximum(np.maximum(in_x, in_y), in_z)
            t_out = np.minimum(np.minimum(out_x, out_y), out_z)
            sub_depth = depth[cam, y0:y1, x0:x1]
            closer = (t_out >= t_in) & (t_in > 1e-3) & (t_in < sub_depth)
            np.copyto(sub_depth, t_in, where=closer)
            np.copyto(ids[cam, y0:y1, x0:x1], item, where=closer)
    return ids, depth


# ---------------------------------------------------------------------------------------------- shading


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def _pattern_index(pattern: int, u: np.ndarray, v: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Which of the item's 3 colours (0, 1, 2) a face point (u, v in [0, 1]) gets under ``pattern``."""
    side = face < 4
    along = face >= 2  # +-y faces: u runs along the length
    if pattern == 0:  # car: window band, wheels on the sides
        window = side & (v > 0.55) & (v < 0.88) & (u > 0.12) & (u < 0.88)
        wheel = side & along & (v < 0.28) & ((np.abs(u - 0.2) < 0.09) | (np.abs(u - 0.8) < 0.09))
        return np.where(wheel, 2, window.astype(np.int64))
    if pattern == 1:  # truck: vertical stripes
        return (side & (_frac(u * 4.0) < 0.35)).astype(np.int64)
    if pattern == 2:  # trailer: horizontal stripes (lengthwise on the roof)
        return np.where(side, _frac(v * 3.0) < 0.3, _frac(u * 3.0) < 0.3).astype(np.int64)
    if pattern == 3:  # bus: a row of windows
        return (side & (v > 0.45) & (v < 0.8) & (_frac(u * 6.0) < 0.7)).astype(np.int64)
    if pattern == 4:  # construction vehicle: checker
        return ((np.floor(u * 3.0) + np.floor(v * 3.0)) % 2).astype(np.int64)
    if pattern == 5:  # bicycle: dots
        return (((_frac(u * 4.0) - 0.5) ** 2 + (_frac(v * 3.0) - 0.5) ** 2) < 0.09).astype(np.int64)
    if pattern == 6:  # motorcycle: diagonal stripes, dark saddle on top
        return np.where(side, _frac((u + v) * 2.5) < 0.5, 1).astype(np.int64)
    if pattern == 7:  # pedestrian: trousers, shirt, head
        return np.where(side & (v > 0.84), 2, np.where(side & (v < 0.45), 1, 0)).astype(np.int64)
    if pattern == 8:  # traffic cone: white bands
        return (side & (_frac(v * 4.0) >= 0.45) & (_frac(v * 4.0) < 0.75)).astype(np.int64)
    if pattern == 9:  # barrier: diagonal warning stripes
        return (side & (_frac(u * 4.0 - v * 1.5) < 0.5)).astype(np.int64)
    if pattern == _STRIPES:
        return (_frac(v * 2.0 + u) < 0.5).astype(np.int64)
    if pattern == _WINDOWS:
        return (side & (_frac(u * 6.0) < 0.5) & (_frac(v * 5.0) < 0.5)).astype(np.int64)
    return np.zeros(u.shape, dtype=np.int64)


def _shade_boxes(
    points: np.ndarray,
    item: np.ndarray,
    centre: np.ndarray,
    yaw: np.ndarray,
    scene: _Scene,
    sun_ego: np.ndarray,
) -> np.ndarray:
    """RGB (P, 3) of box hit points (P, 3) in the ego frame; ``item`` (P,) the box hit.

    The face is the box axis where the hit point touches the surface; (u, v) its normalised face
    coordinates pick the pattern colour; oriented objects get a light front and a dark red back face.
    """
    c, s = np.cos(yaw)[item], np.sin(yaw)[item]
    rel = points - centre[item]
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
    unit = local / (0.5 * scene.dims[item][:, [1, 0, 2]])  # (l, w, h) along local x, y, z
    axis = np.abs(unit).argmax(axis=1)
    rows = np.arange(len(axis))
    positive = unit[rows, axis] > 0
    face = 2 * axis + (~positive)  # 0 front, 1 back, 2 left, 3 right, 4 top, 5 bottom
    uv01 = np.clip(0.5 * unit + 0.5, 0.0, 1.0)
    u = np.where(axis == 0, uv01[:, 1], uv01[:, 0])
    v = np.where(axis == 2, uv01[:, 1], uv01[:, 2])
    which = np.zeros(len(item), dtype=np.int64)
    pattern = scene.pattern[item]
    for pid in np.unique(pattern):
        sel = pattern == pid
        which[sel] = _pattern_index(int(pid), u[sel], v[sel], face[sel])
    rgb = scene.colours[item, which]
    oriented = scene.oriented[item]
    front, back = oriented & (face == 0), oriented & (face == 1)
    rgb[front] = 0.4 * rgb[front] + 0.6 * np.array([245.0, 245.0, 210.0])
    rgb[back] = 0.5 * rgb[back] + 0.5 * np.array([120.0, 20.0, 20.0])
    rgb[face == 4] *= 0.7
    sign = np.where(positive, 1.0, -1.0)
    normal = np.zeros((len(item), 3))
    normal[:, 0] = np.where(axis == 0, c, np.where(axis == 1, -s, 0.0)) * sign
    normal[:, 1] = np.where(axis == 0, s, np.where(axis == 1, c, 0.0)) * sign
    normal[:, 2] = np.where(axis == 2, sign, 0.0)
    return rgb * (0.62 + 0.38 * np.clip(normal @ sun_ego, 0.0, None))[:, None]


def _shade_ground(ground_xy: np.ndarray, ego2global: np.ndarray, scene: _Scene) -> np.ndarray:
    """RGB (P, 3) float32 of ground hits with ego xy (P, 2); the mild texture is fixed in the global frame."""
    g = ground_xy @ ego2global[:2, :2].T.astype(np.float32) + ego2global[:2, 3].astype(np.float32)
    p = scene.ground_phase
    texture = (
        1.0
        + 0.05 * np.sin(0.7 * g[:, 0] + p[0]) * np.sin(0.55 * g[:, 1] + p[1])
        + 0.035 * np.sin(2.9 * g[:, 0] - 2.3 * g[:, 1] + p[2])
    )
    return (scene.ground * (0.8 + 0.2 * scene.sun[2])).astype(np.float32)[None] * texture[:, None]


def _shade(
    cams: _Cameras,
    ids: np.ndarray,
    depth: np.ndarray,
    centre: np.ndarray,
    yaw_ego: np.ndarray,
    scene: _Scene,
    ego2global: np.ndarray,
) -> np.ndarray:
    """Float32 RGB (N, h, w, 3) 0-255 of the id/depth buffers (N, h, w), with fog; before noise."""
    flat_ids, flat_depth = ids.reshape(-1), depth.reshape(-1)
    ground = (flat_ids == _GROUND)[:, None]
    rgb = np.where(ground, _shade_ground(cams.ground_xy, ego2global, scene), cams.sky_rgb)
    boxes = np.flatnonzero(flat_ids >= 0)
    if boxes.size:
        points = cams.origins[cams.camera[boxes]] + flat_depth[boxes, None] * cams.dirs[boxes]
        sun_ego = ego2global[:3, :3].T @ scene.sun
        rgb[boxes] = _shade_boxes(points, flat_ids[boxes], centre, yaw_ego, scene, sun_ego)
    with np.errstate(invalid="ignore"):
        fog = 1.0 - np.exp(flat_depth * cams.ray_norm * np.float32(-1.0 / scene.fog_distance))
    fog[flat_ids == _SKY] = 0.0
    rgb += fog[:, None] * (np.array([200.0, 205.0, 215.0], dtype=np.float32) - rgb)
    return rgb.reshape(ids.shape + (3,))


# ---------------------------------------------------------------------------------------------- dataset


def _ego2global(scene: _Scene, frame: int) -> np.ndarray:
    mat = np.eye(4)
    mat[:3, :3] = _rot_z(float(scene.ego_yaw[frame]))
    mat[:2, 3] = scene.ego_xy[frame]
    return mat


def _frame_boxes(
    scene: _Scene, frame: int, ego2global: np.ndarray, lidar2ego: np.ndarray
) -> dict[str, np.ndarray]:
    """All items of the scene at ``frame`` in the ego frame, and the objects' 9-number lidar-frame boxes."""
    t = frame * FRAME_DT
    xy = scene.xy0 + t * scene.vel
    global_centre = np.concatenate([xy, 0.5 * scene.dims[:, 2:3]], axis=1)
    global2ego = _rigid_inverse(ego2global)
    centre_ego = global_centre @ global2ego[:3, :3].T + global2ego[:3, 3]
    yaw_ego = scene.yaw - scene.ego_yaw[frame]
    ego2lidar = _rigid_inverse(lidar2ego)
    centre_lidar = centre_ego @ ego2lidar[:3, :3].T + ego2lidar[:3, 3]
    heading_ego = np.stack([np.cos(yaw_ego), np.sin(yaw_ego), np.zeros_like(yaw_ego)], axis=1)
    heading_lidar = heading_ego @ ego2lidar[:3, :3].T
    vel_global = np.concatenate([scene.vel, np.zeros((len(xy), 1))], axis=1)
    vel_lidar = vel_global @ (ego2lidar[:3, :3] @ global2ego[:3, :3]).T
    yaw_lidar = _wrap(np.arctan2(heading_lidar[:, 1], heading_lidar[:, 0]))
    boxes = np.concatenate([centre_lidar, scene.dims, yaw_lidar[:, None], vel_lidar[:, :2]], axis=1)
    return {"centre_ego": centre_ego, "yaw_ego": yaw_ego, "boxes": boxes}


class _IndexOutOfRange(ValueError, IndexError):
    """Raised for a bad index: a ValueError per the dataset contract, an IndexError so iteration stops."""


class SyntheticNuScenes(torch.utils.data.Dataset):
    """The procedural nuScenes stand-in; ``ds[i]`` is the sample dict of ARCHITECTURE.md.

    ``split`` "train" or "val" (disjoint random streams); ``num_samples`` defaults to 700 / 150;
    ``image_scale`` resizes 1600x900 (0.14 -> 224x126, padded to 224x128); samples ``i`` with the same
    ``i // samples_per_scene`` form one scene, frames 0.5 s apart.
    """

    def __init__(
        self,
        split: str = "train",
        num_samples: int | None = None,
        image_scale: float = 0.14,
        seed: int = 0,
        samples_per_scene: int = 10,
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
        self.split, self.num_samples, self.image_scale = split, int(num_samples), float(image_scale)
        self.seed, self.samples_per_scene = int(seed), int(samples_per_scene)
        self.rig = camera_rig(self.image_scale)
        self._cams = _cameras(self.rig)
        self.lidar2img = torch.from_numpy(self.rig.lidar2img.astype(np.float32))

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

    def _scene(self, scene_index: int) -> _Scene:
        """The scene (global frame) behind samples ``scene_index * samples_per_scene ...``."""
        seq = np.random.SeedSequence([self.seed, SPLITS[self.split], scene_index, 0])
        return _generate_scene(np.random.default_rng(seq), self.samples_per_scene, self.rig)

    def annotations(self, index: int) -> dict[str, Any]:
        """The sample without rendering (about 5 ms): ``gt_*`` and ``meta`` without the pixel counts."""
        index = self._check_index(index)
        scene_index, frame = divmod(index, self.samples_per_scene)
        out = self._annotate(index, self._scene(scene_index), frame)
        del out["_rows"], out["_geo"]
        return out

    def _annotate(self, index: int, scene: _Scene, frame: int) -> dict[str, Any]:
        """gt of the scene objects inside PC_RANGE at ``frame``, meta, and the frame geometry for rendering."""
        scene_index = index // self.samples_per_scene
        ego2global = _ego2global(scene, frame)
        lidar2ego = self.rig.lidar2ego
        geo = _frame_boxes(scene, frame, ego2global, lidar2ego)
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
        corners = _box_corners(geo["centre_ego"], geo["yaw_ego"], scene.dims)
        rects = _screen_rects(corners, self.rig)
        ids, depth = _raycast(self._cams, geo["centre_ego"], geo["yaw_ego"], scene.dims, rects)
        rgb = _shade(self._cams, ids, depth, geo["centre_ego"], geo["yaw_ego"], scene, ego2global)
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
        """The contract sample: images, image_size, lidar2img, gt_boxes, gt_labels, gt_attributes, meta."""
        rendered = self.render_sample(index)
        return {
            "images": normalize_images(rendered["images_uint8"], rendered["image_size"]),
            "image_size": rendered["image_size"],
            "lidar2img": rendered["lidar2img"],
            "gt_boxes": rendered["gt_boxes"],
            "gt_labels": rendered["gt_labels"],
            "gt_attributes": rendered["gt_attributes"],
            "meta": rendered["meta"],
        }
