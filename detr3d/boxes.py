"""The box code, the NMS-free decoder and conversions between LIDAR_TOP boxes and nuScenes result dicts.

Box layout (ARCHITECTURE.md): ``(cx, cy, cz, w, l, h, yaw, vx, vy)`` in the LIDAR_TOP frame, (cx, cy, cz) the
gravity centre, l along the heading, w across it, yaw about +z from +x, velocity in m/s (NaN where unknown).

Code layout (the original DETR3D ``normalize_bbox`` order, centres in metres):
``(cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy)``.

Quaternions are numpy arrays ``(w, x, y, z)``, the nuScenes / pyquaternion order; they, the box corners and
the other small geometry live in `detr3d.geometry`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from detr3d.classes import ATTRIBUTES, CLASSES, attribute_from_speed
from detr3d.geometry import (
    BOX_DIM,
    as_array,
    matrix_to_quaternion,
    quaternion_multiply,
    quaternion_to_matrix,
    yaw_of_matrix,
    yaw_to_quaternion,
)

#: The point-cloud range of the original configuration (x_min, y_min, z_min, x_max, y_max, z_max), metres.
PC_RANGE: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
#: Decoded centres outside this range (inclusive bounds) are dropped, as in the original NMSFreeCoder.
POST_CENTER_RANGE: tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)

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


# ------------------------------------------------------------------------------------ result dicts


def _rigid(transform: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Split a rigid 4x4 transform into its rotation ``(3, 3)`` and translation ``(3,)``, checking it."""
    if transform is None:
        return np.eye(3), np.zeros(3)
    t = as_array(transform, name, np.float64)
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
    b = as_array(boxes, "boxes", np.float64)
    if b.ndim != 2 or b.shape[1] != BOX_DIM:
        raise ValueError(f"boxes: expected (K, {BOX_DIM}), got shape {b.shape}")
    s = as_array(scores, "scores", np.float64).reshape(-1)
    lab = as_array(labels, "labels", np.int64).reshape(-1)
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
    centre = as_array(d["translation"], "d['translation']", np.float64)
    size = as_array(d["size"], "d['size']", np.float64)
    if centre.shape != (3,) or size.shape != (3,):
        raise ValueError(
            f"d: expected 3 numbers in 'translation' and 'size', got {centre.shape}, {size.shape}"
        )
    velocity = as_array(d.get("velocity", (math.nan, math.nan)), "d['velocity']", np.float64)
    if velocity.shape != (2,):
        raise ValueError(f"d: expected 2 numbers in 'velocity', got shape {velocity.shape}")
    rot, trans = _rigid(global2lidar, "global2lidar")
    box_rot = rot @ quaternion_to_matrix(d["rotation"])
    lidar_velocity = (rot @ np.array([velocity[0], velocity[1], 0.0]))[:2]
    return np.concatenate([rot @ centre + trans, size, [yaw_of_matrix(box_rot)], lidar_velocity])
