"""Small rigid-body geometry, written once: quaternions, rotations about z, rigid inverses, a sample's
lidar-to-global transform, box corners and upright global headings.

Arrays are numpy float64 (`box_corners` also takes torch tensors, for the dense head's targets). Quaternions
are ``(w, x, y, z)``, the nuScenes / pyquaternion order, so the runtime does without pyquaternion. Every 4x4
maps homogeneous column vectors. Boxes are the 9 numbers of `detr3d.boxes`:
``(cx, cy, cz, w, l, h, yaw, vx, vy)``, l along the heading, w across it, yaw about +z from +x.

This module imports nothing of the package: every layer may use it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

__all__ = [
    "BOX_DIM",
    "as_array",
    "box_corners",
    "lidar_to_global",
    "matrix_to_quaternion",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "rigid_inverse",
    "rot_z",
    "upright_global_xy",
    "upright_global_yaw",
    "yaw_of_matrix",
    "yaw_to_quaternion",
]

#: Numbers per box: ``(cx, cy, cz, w, l, h, yaw, vx, vy)`` (the layout of `detr3d.boxes`).
BOX_DIM = 9


def as_array(x: Any, name: str, dtype: type) -> np.ndarray:
    """``x`` (array-like or tensor, detached and moved to the CPU) as a numpy array of ``dtype``;
    ValueError naming the argument ``name`` when it is not numbers."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected an array of numbers, got {type(x).__name__}") from err


# ---------------------------------------------------------------------------------------- quaternions


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions ``(4,)`` (w, x, y, z): rotate by b, then by a."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def yaw_to_quaternion(yaw: float) -> np.ndarray:
    """The quaternion ``(4,)`` of a rotation by ``yaw`` radians about +z."""
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def quaternion_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Quaternion ``(4,)`` (w, x, y, z), normalised here -> rotation matrix ``(3, 3)``."""
    q = np.asarray(q, dtype=np.float64)
    norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
    if not math.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"q: expected a finite non-zero quaternion (w, x, y, z), got {q!r}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` -> unit quaternion ``(4,)`` (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    # Pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 to divide by, which keeps the result well conditioned.
    case = int(np.argmax([trace, m[0, 0], m[1, 1], m[2, 2]]))
    if case == 0:
        s = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif case == 1:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif case == 2:
        s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ------------------------------------------------------------------------------------------ rotations


def yaw_of_matrix(rot: np.ndarray) -> float:
    """The heading of a rotation: the angle of its rotated +x axis in the xy plane (pyquaternion's yaw)."""
    return math.atan2(rot[1, 0], rot[0, 0])


def rot_z(yaw: float) -> np.ndarray:
    """The rotation matrix ``(3, 3)`` by ``yaw`` radians about +z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid_inverse(mat: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (..., 4, 4): (R, t) -> (R^T, -R^T t); cheaper than linalg.inv."""
    out = np.zeros_like(mat)
    rot_t = np.swapaxes(mat[..., :3, :3], -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ mat[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def lidar_to_global(meta: Mapping[str, Any]) -> np.ndarray:
    """``ego2global @ lidar2ego`` of a sample's ``meta`` (the LIDAR_TOP sample_data pose): float64 (4, 4).

    ValueError naming the sample token and the key when ``meta`` lacks one of the two or it is not 4x4.
    """
    mats = []
    for key in ("ego2global", "lidar2ego"):
        if key not in meta:
            raise ValueError(
                f"sample {meta.get('sample_token')!r}: meta has no {key!r} "
                "(lidar2global = ego2global @ lidar2ego converts to the global frame)"
            )
        mat = as_array(meta[key], f"meta[{key!r}]", np.float64)
        if mat.shape != (4, 4):
            raise ValueError(
                f"sample {meta.get('sample_token')!r}: meta[{key!r}] must be a 4x4 matrix, got shape {mat.shape}"
            )
        mats.append(mat)
    return mats[0] @ mats[1]


def upright_global_xy(xy_lidar: np.ndarray, lidar2global_rot: np.ndarray) -> np.ndarray:
    """Global-frame horizontal vectors (K, 3) whose projections onto the LIDAR_TOP xy plane are ``xy_lidar``.

    The loader's lidar-frame yaw and velocity are the (x, y) of the global heading / velocity rotated into
    the (slightly tilted) lidar frame, z dropped (the mmdet3d convention). For a horizontal global vector
    that is invertible: it lies in ``span(u, v)`` with ``u = R (x, y, 0)``, ``v = R e_z``, and is the
    combination with global z 0, ``d = u - (u_z / v_z) v``; then ``(R^T d)_xy = (x, y)`` exactly. NaN in,
    NaN out.
    """
    rot = np.asarray(lidar2global_rot, dtype=np.float64)
    xy = np.asarray(xy_lidar, dtype=np.float64).reshape(-1, 2)
    u = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1) @ rot.T
    v = rot[:, 2]
    return u - (u[:, 2:3] / v[2]) * v[None]


def upright_global_yaw(yaw_lidar: np.ndarray, lidar2global_rot: np.ndarray) -> np.ndarray:
    """Global heading (K,) of upright boxes whose LIDAR_TOP-frame yaw (K,) is ``yaw_lidar``.

    The lidar-frame yaw is the azimuth of the heading projected onto the lidar xy plane (the mmdet3d
    convention); `upright_global_xy` of ``(cos, sin)`` is the horizontal heading, so mapping the upright
    global box back into the lidar frame gives ``yaw_lidar`` again exactly, as nuScenes ground truth (upright
    in the global frame) does.
    """
    yaw = np.asarray(yaw_lidar, dtype=np.float64).reshape(-1)
    d = upright_global_xy(np.stack([np.cos(yaw), np.sin(yaw)], axis=1), lidar2global_rot)
    return np.arctan2(d[:, 1], d[:, 0])


# -------------------------------------------------------------------------------------------- corners

#: Corner signs in the box frame (x along l, y along w, z up), the nuScenes ``Box.corners`` order:
#: 0-3 the front face (+x), 4-7 the back face; within a face: (+y,+z), (-y,+z), (-y,-z), (+y,-z).
_CORNER_SIGNS = (
    (1, 1, 1),
    (1, -1, 1),
    (1, -1, -1),
    (1, 1, -1),
    (-1, 1, 1),
    (-1, -1, 1),
    (-1, -1, -1),
    (-1, 1, -1),
)


def box_corners(boxes: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Boxes ``(K, 9)`` -> corners ``(K, 8, 3)`` in the boxes' frame; numpy in, numpy out.

    Corner order (nuScenes ``Box.corners``): 0-3 the front face (the heading side, +l/2), 4-7 the back face;
    each face goes (left, top), (right, top), (right, bottom), (left, bottom), left = +w/2 seen from the box.
    """
    as_numpy = not isinstance(boxes, torch.Tensor)
    b = torch.as_tensor(as_array(boxes, "boxes", np.float64)) if as_numpy else boxes
    if b.dim() != 2 or b.shape[1] != BOX_DIM:
        raise ValueError(f"boxes: expected (K, {BOX_DIM}), got shape {tuple(b.shape)}")
    signs = b.new_tensor(_CORNER_SIGNS)  # (8, 3)
    half = torch.stack((b[:, 4], b[:, 3], b[:, 5]), dim=-1) / 2  # (K, 3): l, w, h halves along x, y, z
    local = signs[None] * half[:, None]  # (K, 8, 3)
    cos, sin = b[:, 6].cos()[:, None], b[:, 6].sin()[:, None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    corners = torch.stack((x, y, local[..., 2]), dim=-1) + b[:, None, :3]
    return corners.numpy() if as_numpy else corners
