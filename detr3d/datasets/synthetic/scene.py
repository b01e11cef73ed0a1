"""The procedural scene of the embedded dataset, in the global frame: ego path, objects, clutter, lighting.

A scene is regenerated from its random generator alone (`generate_scene`); `frame_boxes` gives its items at
one keyframe in the ego frame and the objects' 9-number LIDAR_TOP boxes. Class sizes, speeds, weights and
colours are the nuScenes-like statistics of `_SPECS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from detr3d.boxes import PC_RANGE
from detr3d.classes import CLASSES
from detr3d.datasets.rig import CameraRig
from detr3d.geometry import rigid_inverse, rot_z

FRAME_DT = 0.5  # seconds between keyframes (nuScenes keyframes at 2 Hz)
FRAME_DT_US = 500_000
MIN_OBJECTS, MAX_OBJECTS = 10, 30  # boxes per sample inside PC_RANGE

_EGO_MIDDLE_X = 1.4  # ego-frame x of the ego car's middle (the ego origin is the rear axle)
_EGO_RADIUS = 2.6
_NEAR_RANGE, _FAR_RANGE = 45.0, 60.0
_FAR_FRACTION, _OVERLAP_FRACTION = 0.15, 0.2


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
PLAIN, STRIPES, WINDOWS = 10, 11, 12  # clutter texture patterns (objects use their label)


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------------------------------------- scene generation


@dataclass
class Scene:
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
        dist, pattern = rng.uniform(4.0, 55.0), PLAIN
    elif kind == "blob":
        dims = np.array([rng.uniform(0.5, 2.5), rng.uniform(0.5, 2.5), rng.uniform(0.4, 2.2)])
        colours = rng.uniform(30.0, 230.0, size=(3, 3))
        dist, pattern = rng.uniform(4.0, 55.0), (STRIPES if rng.random() < 0.5 else PLAIN)
    else:  # distant building
        dims = np.array([rng.uniform(6.0, 25.0), rng.uniform(6.0, 25.0), rng.uniform(4.0, 16.0)])
        wall = rng.uniform(110.0, 200.0) * np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.8, 1.0)])
        colours = np.stack([wall, np.array([50.0, 60.0, 72.0]), wall])
        dist, pattern = rng.uniform(60.0, 110.0), WINDOWS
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


def generate_scene(rng: np.random.Generator, num_frames: int, rig: CameraRig) -> Scene:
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
    ego2lidar = rigid_inverse(rig.lidar2ego)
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
) -> Scene:
    """Pack objects then clutter into the arrays of a ``Scene`` and draw its lighting."""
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
    return Scene(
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


# ------------------------------------------------------------------------------------------------ frames


def ego_to_global(scene: Scene, frame: int) -> np.ndarray:
    """The ego pose (4, 4) of ``scene`` at ``frame``: a rotation about z and a translation on the ground."""
    mat = np.eye(4)
    mat[:3, :3] = rot_z(float(scene.ego_yaw[frame]))
    mat[:2, 3] = scene.ego_xy[frame]
    return mat


def frame_boxes(
    scene: Scene, frame: int, ego2global: np.ndarray, lidar2ego: np.ndarray
) -> dict[str, np.ndarray]:
    """All items of the scene at ``frame`` in the ego frame, and the objects' 9-number lidar-frame boxes."""
    t = frame * FRAME_DT
    xy = scene.xy0 + t * scene.vel
    global_centre = np.concatenate([xy, 0.5 * scene.dims[:, 2:3]], axis=1)
    global2ego = rigid_inverse(ego2global)
    centre_ego = global_centre @ global2ego[:3, :3].T + global2ego[:3, 3]
    yaw_ego = scene.yaw - scene.ego_yaw[frame]
    ego2lidar = rigid_inverse(lidar2ego)
    centre_lidar = centre_ego @ ego2lidar[:3, :3].T + ego2lidar[:3, 3]
    heading_ego = np.stack([np.cos(yaw_ego), np.sin(yaw_ego), np.zeros_like(yaw_ego)], axis=1)
    heading_lidar = heading_ego @ ego2lidar[:3, :3].T
    vel_global = np.concatenate([scene.vel, np.zeros((len(xy), 1))], axis=1)
    vel_lidar = vel_global @ (ego2lidar[:3, :3] @ global2ego[:3, :3]).T
    yaw_lidar = _wrap(np.arctan2(heading_lidar[:, 1], heading_lidar[:, 0]))
    boxes = np.concatenate([centre_lidar, scene.dims, yaw_lidar[:, None], vel_lidar[:, :2]], axis=1)
    return {"centre_ego": centre_ego, "yaw_ego": yaw_ego, "boxes": boxes}
