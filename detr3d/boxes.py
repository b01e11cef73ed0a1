"""The box code, the NMS-free decoder and conversions between LIDAR_TOP boxes and nuScenes result dicts.

Box layout (ARCHITECTURE.md): ``(cx, cy, cz, w, l, h, yaw, vx, vy)`` in the LIDAR_TOP frame, (cx, cy, cz) the
gravity centre, l along the heading, w across it, yaw about +z from +x, velocity in m/s (NaN where unknown).

Code layout (the original DETR3D ``normalize_bbox`` order, centres in metres):
``(cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy)``.

Quaternions are numpy arrays ``(w, x, y, z)``, the nuScenes / pyquaternion order; the helpers here let the
runtime do without pyquaternion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from detr3d.classes import ATTRIBUTES, CLASSES, attribute_from_speed

#: The point-cloud range of the original configuration (x_min, y_min, z_min, x_max, y_max, z_max), metres.
PC_RANGE: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
#: Decoded centres outside this range (inclusive bounds) are dropped, as in the original NMSFreeCoder.
POST_CENTER_RANGE: tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)

BOX_DIM = 9
CODE_DIM = 10


def range_to_metres(points: torch.Tensor, pc_range: Sequence[float]) -> torch.Tensor:
    """Points ``(..., 3)`` normalised by ``pc_range`` into [0, 1] (reference points, lifted proposals) ->
    metres in the lidar frame."""
    lo = points.new_tensor(pc_range[:3])
    return points * (points.new_tensor(pc_range[3:]) - lo) + lo


# --------------------------------------------------------------------------------------------- box code


def encode_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """Boxes ``(..., 9)`` -> code ``(..., 10)``; sizes go to log space, yaw to (sin, cos).

    Non-positive sizes give -inf/NaN code entries; callers that take ground truth validate sizes first.
    """
    if boxes.shape[-1] != BOX_DIM:
        raise ValueError(f"boxes: expected last dimension {BOX_DIM}, got shape {tuple(boxes.shape)}")
    cx, cy, cz, width, length, height, yaw, vx, vy = boxes.unbind(-1)
    return torch.stack(
        (cx, cy, width.log(), length.log(), cz, height.log(), yaw.sin(), yaw.cos(), vx, vy),
        dim=-1,
    )


def decode_code(code: torch.Tensor) -> torch.Tensor:
    """Code ``(..., 10)`` -> boxes ``(..., 9)``; the inverse of `encode_boxes`, yaw in (-pi, pi]."""
    if code.shape[-1] != CODE_DIM:
        raise ValueError(f"code: expected last dimension {CODE_DIM}, got shape {tuple(code.shape)}")
    cx, cy, log_w, log_l, cz, log_h, sin, cos, vx, vy = code.unbind(-1)
    return torch.stack(
        (cx, cy, cz, log_w.exp(), log_l.exp(), log_h.exp(), torch.atan2(sin, cos), vx, vy),
        dim=-1,
    )


# ------------------------------------------------------------------------------------ NMS-free decoder


def _check_range(post_center_range: Sequence[float] | None) -> None:
    if post_center_range is None:
        return
    if len(post_center_range) != 6:
        raise ValueError(
            f"post_center_range: expected 6 numbers (min xyz, max xyz), got {post_center_range!r}"
        )


def decode_predictions(
    cls_logits: torch.Tensor,
    box_code: torch.Tensor,
    max_num: int = 300,
    score_threshold: float | None = None,
    post_center_range: Sequence[float] | None = POST_CENTER_RANGE,
) -> list[dict[str, torch.Tensor]]:
    """The NMS-free decoder of the original (NMSFreeCoder): one result dict per batch element.

    cls_logits ``(B, Q, C)``, box_code ``(B, Q, 10)``. The top ``max_num`` sigmoid scores over the flattened
    ``Q x C`` grid are kept (query = flat // C, label = flat % C), so one query may yield several labels.
    Then scores must exceed ``score_threshold`` (strictly, when given) and centres must lie inside
    ``post_center_range`` (inclusive). Returns ``boxes (K, 9)``, ``scores (K,)`` descending, ``labels (K,)`` int64.
    """
    if cls_logits.dim() != 3:
        raise ValueError(f"cls_logits: expected (B, Q, C), got shape {tuple(cls_logits.shape)}")
    if box_code.dim() != 3 or box_code.shape[:2] != cls_logits.shape[:2] or box_code.shape[-1] != CODE_DIM:
        raise ValueError(
            f"box_code: expected (B, Q, {CODE_DIM}) matching cls_logits {tuple(cls_logits.shape)}, "
            f"got shape {tuple(box_code.shape)}"
        )
    if max_num < 1:
        raise ValueError(f"max_num: expected a positive integer, got {max_num}")
    _check_range(post_center_range)
    return [
        _decode_single(logits, code, max_num, score_threshold, post_center_range)
        for logits, code in zip(cls_logits.detach(), box_code.detach(), strict=True)
    ]


def _decode_single(
    logits: torch.Tensor,
    code: torch.Tensor,
    max_num: int,
    score_threshold: float | None,
    post_center_range: Sequence[float] | None,
) -> dict[str, torch.Tensor]:
    """One batch element: logits ``(Q, C)``, code ``(Q, 10)``."""
    num_classes = logits.shape[-1]
    flat_scores = logits.sigmoid().reshape(-1)
    scores, flat = flat_scores.topk(min(max_num, flat_scores.numel()))  # sorted descending
    labels = flat % num_classes
    boxes = decode_code(code[flat // num_classes])
    keep = torch.ones_like(scores, dtype=torch.bool)
    if score_threshold is not None:
        keep &= scores > score_threshold
    if post_center_range is not None:
        lo = boxes.new_tensor(post_center_range[:3])
        hi = boxes.new_tensor(post_center_range[3:])
        keep &= ((boxes[:, :3] >= lo) & (boxes[:, :3] <= hi)).all(dim=1)
    return {"boxes": boxes[keep], "scores": scores[keep], "labels": labels[keep].long()}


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


def _yaw_of_matrix(rot: np.ndarray) -> float:
    """The heading of a rotation: the angle of its rotated +x axis in the xy plane (pyquaternion's yaw)."""
    return math.atan2(rot[1, 0], rot[0, 0])


# ------------------------------------------------------------------------------------ result dicts


def _as_numpy(x: Any, name: str, dtype: type) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected an array of numbers, got {type(x).__name__}") from err


def _rigid(transform: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Split a rigid 4x4 transform into its rotation ``(3, 3)`` and translation ``(3,)``, checking it."""
    if transform is None:
        return np.eye(3), np.zeros(3)
    t = _as_numpy(transform, name, np.float64)
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise ValueError(f"{name}: expected a finite 4x4 matrix, got shape {t.shape}")
    rot = t[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4) or np.linalg.det(rot) <= 0:
        raise ValueError(f"{name}: the upper-left 3x3 block is not a rotation (orthonormal, det +1)")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{name}: expected last row (0, 0, 0, 1), got {t[3].tolist()}")
    return rot, t[:3, 3]


def _attribute_names(
    attributes: Sequence[str | int] | np.ndarray | torch.Tensor | None,
    names: list[str],
    velocities: np.ndarray,
) -> list[str]:
    """Attribute names: the speed rule when ``attributes`` is None, else names or ATTRIBUTES indices (-1: none)."""
    if attributes is None:
        return [
            attribute_from_speed(n, float(v[0]), float(v[1])) for n, v in zip(names, velocities, strict=True)
        ]
    if isinstance(attributes, torch.Tensor | np.ndarray):
        attributes = attributes.tolist()
    if len(attributes) != len(names):
        raise ValueError(f"attributes: expected {len(names)} entries, got {len(attributes)}")
    out = []
    for a in attributes:
        if isinstance(a, str):
            if a and a not in ATTRIBUTES:
                raise ValueError(f"attributes: unknown attribute {a!r}; expected one of {ATTRIBUTES} or ''")
            out.append(a)
        elif -1 <= int(a) < len(ATTRIBUTES):
            out.append("" if int(a) == -1 else ATTRIBUTES[int(a)])
        else:
            raise ValueError(f"attributes: index {a} outside [-1, {len(ATTRIBUTES)})")
    return out


def boxes_to_result_dicts(
    boxes: torch.Tensor | np.ndarray,
    scores: torch.Tensor | np.ndarray,
    labels: torch.Tensor | np.ndarray,
    lidar2global: torch.Tensor | np.ndarray | None = None,
    attributes: Sequence[str | int] | np.ndarray | torch.Tensor | None = None,
    sample_token: str | None = None,
) -> list[dict[str, Any]]:
    """LIDAR_TOP boxes -> nuScenes submission dicts, one per box.

    boxes ``(K, 9)``, scores ``(K,)``, labels ``(K,)`` indices into CLASSES; ``lidar2global`` the rigid 4x4
    ``ego2global @ lidar2ego`` (None: identity, the dicts stay in the lidar frame). The box rotation is the
    yaw quaternion composed with lidar2global's rotation; the velocity ``(vx, vy, 0)`` is rotated the same way
    and its (x, y) kept, as nuScenes does. ``attributes``: names or ATTRIBUTES indices (-1: none), or None
    for the speed rule on the global velocity. ``sample_token`` is added to every dict when given. Velocities
    are passed through unchanged in kind (NaN stays NaN). Class-range filtering is the evaluator's job.
    """
    b = _as_numpy(boxes, "boxes", np.float64)
    if b.ndim != 2 or b.shape[1] != BOX_DIM:
        raise ValueError(f"boxes: expected (K, {BOX_DIM}), got shape {b.shape}")
    s = _as_numpy(scores, "scores", np.float64).reshape(-1)
    lab = _as_numpy(labels, "labels", np.int64).reshape(-1)
    if s.shape[0] != b.shape[0] or lab.shape[0] != b.shape[0]:
        raise ValueError(
            f"scores, labels: expected {b.shape[0]} entries each, got {s.shape[0]} and {lab.shape[0]}"
        )
    if lab.size and (lab.min() < 0 or lab.max() >= len(CLASSES)):
        raise ValueError(
            f"labels: expected indices in [0, {len(CLASSES)}), got range [{lab.min()}, {lab.max()}]"
        )
    rot, trans = _rigid(lidar2global, "lidar2global")
    centres = b[:, :3] @ rot.T + trans
    velocity = (np.concatenate([b[:, 7:9], np.zeros((len(b), 1))], axis=1) @ rot.T)[:, :2]
    frame_q = matrix_to_quaternion(rot)
    names = [CLASSES[i] for i in lab]
    attribute_names = _attribute_names(attributes, names, velocity)
    results = []
    for i in range(len(b)):
        d: dict[str, Any] = {} if sample_token is None else {"sample_token": sample_token}
        d["translation"] = centres[i].tolist()
        d["size"] = b[i, 3:6].tolist()
        d["rotation"] = quaternion_multiply(frame_q, yaw_to_quaternion(b[i, 6])).tolist()
        d["velocity"] = velocity[i].tolist()
        d["detection_name"] = names[i]
        d["detection_score"] = float(s[i])
        d["attribute_name"] = attribute_names[i]
        results.append(d)
    return results


def result_dict_to_box(
    d: dict[str, Any], global2lidar: torch.Tensor | np.ndarray | None = None
) -> np.ndarray:
    """A nuScenes box dict (``translation``, ``size``, ``rotation``, optional ``velocity``) -> ``(9,)`` box.

    ``global2lidar`` the rigid 4x4 into the LIDAR_TOP frame (None: identity). The yaw is the heading of the
    transformed rotation; the velocity ``(vx, vy, 0)`` is rotated and its (x, y) kept (NaN when absent), as
    mmdet3d's nuScenes converter does for ground truth.
    """
    for key in ("translation", "size", "rotation"):
        if key not in d:
            raise ValueError(f"d: missing key {key!r}")
    centre = _as_numpy(d["translation"], "d['translation']", np.float64)
    size = _as_numpy(d["size"], "d['size']", np.float64)
    if centre.shape != (3,) or size.shape != (3,):
        raise ValueError(
            f"d: expected 3 numbers in 'translation' and 'size', got {centre.shape}, {size.shape}"
        )
    velocity = _as_numpy(d.get("velocity", (math.nan, math.nan)), "d['velocity']", np.float64)
    if velocity.shape != (2,):
        raise ValueError(f"d: expected 2 numbers in 'velocity', got shape {velocity.shape}")
    rot, trans = _rigid(global2lidar, "global2lidar")
    box_rot = rot @ quaternion_to_matrix(d["rotation"])
    lidar_velocity = (rot @ np.array([velocity[0], velocity[1], 0.0]))[:2]
    return np.concatenate([rot @ centre + trans, size, [_yaw_of_matrix(box_rot)], lidar_velocity])


# ------------------------------------------------------------------------------------------- corners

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
    b = torch.as_tensor(_as_numpy(boxes, "boxes", np.float64)) if as_numpy else boxes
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
