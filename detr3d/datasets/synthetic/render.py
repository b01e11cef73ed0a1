"""Rendering of the embedded dataset: per-pixel camera rays, ray casting against the boxes, shading.

Every pixel of each camera is ray-cast against the oriented boxes (slab test, nearest hit wins, only over
each box's screen rectangle), the ego z = 0 ground plane and the sky; hits are shaded with the item's
pattern colours, Lambert light from the scene's sun and fog. `render` is the whole pipeline of one frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detr3d.datasets.rig import CameraRig
from detr3d.datasets.synthetic.scene import STRIPES, WINDOWS, Scene
from detr3d.geometry import box_corners, rigid_inverse

_SKY, _GROUND = -2, -1  # item-id buffer codes besides item indices >= 0


# -------------------------------------------------------------------------------------------- ray casting


@dataclass(frozen=True)
class Cameras:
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


def rig_cameras(rig: CameraRig) -> Cameras:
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
    return Cameras(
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


def _screen_rects(corners: np.ndarray, rig: CameraRig) -> np.ndarray:
    """Pixel rectangles (N, K, 4) = (x0, y0, x1, y1) bounding each box in each camera; empty if unseen.

    A box with corners on both sides of a camera's image plane gets the whole image (conservative).
    """
    h, w = rig.image_size
    ego2cam = rigid_inverse(rig.cam2ego)  # (N, 4, 4)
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
    cams: Cameras, centre: np.ndarray, yaw: np.ndarray, dims: np.ndarray, rects: np.ndarray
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
    if pattern == STRIPES:
        return (_frac(v * 2.0 + u) < 0.5).astype(np.int64)
    if pattern == WINDOWS:
        return (side & (_frac(u * 6.0) < 0.5) & (_frac(v * 5.0) < 0.5)).astype(np.int64)
    return np.zeros(u.shape, dtype=np.int64)


def _shade_boxes(
    points: np.ndarray,
    item: np.ndarray,
    centre: np.ndarray,
    yaw: np.ndarray,
    scene: Scene,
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


def _shade_ground(ground_xy: np.ndarray, ego2global: np.ndarray, scene: Scene) -> np.ndarray:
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
    cams: Cameras,
    ids: np.ndarray,
    depth: np.ndarray,
    centre: np.ndarray,
    yaw_ego: np.ndarray,
    scene: Scene,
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


def render(
    cams: Cameras,
    rig: CameraRig,
    scene: Scene,
    centre: np.ndarray,
    yaw_ego: np.ndarray,
    ego2global: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame of ``scene``: item ids (N, h, w) int32 (-1 ground, -2 sky), camera depth (N, h, w) float32
    and float32 RGB (N, h, w, 3) 0-255 before exposure and noise.

    ``centre`` (K, 3) and ``yaw_ego`` (K,) are the scene items in the ego frame at the frame
    (`detr3d.datasets.synthetic.scene.frame_boxes`), ``ego2global`` the frame's ego pose.
    """
    k = len(yaw_ego)
    boxes = np.concatenate([centre, scene.dims, yaw_ego[:, None], np.zeros((k, 2))], axis=1)
    rects = _screen_rects(box_corners(boxes), rig)
    ids, depth = _raycast(cams, centre, yaw_ego, scene.dims, rects)
    rgb = _shade(cams, ids, depth, centre, yaw_ego, scene, ego2global)
    return ids, depth, rgb
