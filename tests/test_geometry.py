"""Tests for detr3d.geometry: quaternions, z rotations, rigid inverses, lidar2global, upright headings, corners."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from random_geometry import random_boxes, random_rotation, rigid  # tests/ is on sys.path

from detr3d.geometry import (
    box_corners,
    lidar_to_global,
    matrix_to_quaternion,
    quaternion_multiply,
    quaternion_to_matrix,
    rigid_inverse,
    rot_z,
    upright_global_xy,
    upright_global_yaw,
    yaw_of_matrix,
    yaw_to_quaternion,
)

# ------------------------------------------------------------------------------------ quaternions


def test_quaternion_matrix_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(50):
        rot = random_rotation(rng)
        q = matrix_to_quaternion(rot)
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
        np.testing.assert_allclose(quaternion_to_matrix(q), rot, atol=1e-12)
    # the near-180-degree cases that break the trace-only formula
    for axis in np.eye(3):
        rot = quaternion_to_matrix(np.concatenate([[0.0], axis]))
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(rot)), rot, atol=1e-12)


def test_quaternion_multiply_composes_rotations():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=4), rng.normal(size=4)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    np.testing.assert_allclose(
        quaternion_to_matrix(quaternion_multiply(a, b)),
        quaternion_to_matrix(a) @ quaternion_to_matrix(b),
        atol=1e-12,
    )
    rz = quaternion_to_matrix(yaw_to_quaternion(0.7))
    np.testing.assert_allclose(rz[:2, :2], [[math.cos(0.7), -math.sin(0.7)], [math.sin(0.7), math.cos(0.7)]])


def test_quaternion_to_matrix_normalises_and_validates():
    np.testing.assert_allclose(quaternion_to_matrix([2.0, 0.0, 0.0, 0.0]), np.eye(3))
    for bad in ([0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [math.nan, 0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match="q: expected a finite non-zero quaternion"):
            quaternion_to_matrix(bad)


# ------------------------------------------------------------------------------------ rotations


def test_rot_z_and_yaw_of_matrix():
    for yaw in (-3.0, -0.4, 0.0, 1.2, 3.1):
        rot = rot_z(yaw)
        np.testing.assert_allclose(rot, quaternion_to_matrix(yaw_to_quaternion(yaw)), atol=1e-15)
        assert yaw_of_matrix(rot) == pytest.approx(yaw, abs=1e-12)
    # the heading of a tilted rotation is the azimuth of its rotated +x axis
    tilted = rot_z(0.5) @ quaternion_to_matrix([math.cos(0.1), math.sin(0.1), 0.0, 0.0])
    assert yaw_of_matrix(tilted) == pytest.approx(0.5, abs=1e-12)


def test_rigid_inverse_matches_linalg_inv_batched():
    rng = np.random.default_rng(7)
    mats = np.stack([rigid(random_rotation(rng), rng.normal(size=3) * 50) for _ in range(6)]).reshape(
        2, 3, 4, 4
    )
    np.testing.assert_allclose(rigid_inverse(mats), np.linalg.inv(mats), atol=1e-12)
    np.testing.assert_allclose(rigid_inverse(mats[0, 0]) @ mats[0, 0], np.eye(4), atol=1e-12)


def test_lidar_to_global_and_its_errors():
    rng = np.random.default_rng(8)
    ego2global = rigid(rot_z(0.3), np.array([600.0, 1200.0, 0.0]))
    lidar2ego = rigid(random_rotation(rng), np.array([0.9, 0.0, 1.84]))
    meta = {"sample_token": "tok", "ego2global": ego2global, "lidar2ego": lidar2ego.tolist()}
    out = lidar_to_global(meta)
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_array_equal(out, ego2global @ lidar2ego)
    np.testing.assert_array_equal(lidar_to_global({**meta, "ego2global": torch.from_numpy(ego2global)}), out)
    for key in ("ego2global", "lidar2ego"):
        partial = {k: v for k, v in meta.items() if k != key}
        with pytest.raises(ValueError, match=rf"sample 'tok': meta has no '{key}'"):
            lidar_to_global(partial)
    with pytest.raises(ValueError, match=r"sample 'tok': meta\['lidar2ego'\] must be a 4x4"):
        lidar_to_global({**meta, "lidar2ego": np.eye(3)})


def test_upright_global_vectors_project_back_onto_the_lidar_plane():
    rng = np.random.default_rng(9)
    # a LIDAR_TOP-like frame: yaw about z, then a small tilt
    rot = rot_z(1.1) @ quaternion_to_matrix([math.cos(0.012), math.sin(0.012), math.sin(0.004), 0.0])
    xy = rng.normal(size=(20, 2)) * 5
    d = upright_global_xy(xy, rot)
    np.testing.assert_allclose(d[:, 2], 0.0, atol=1e-12)  # horizontal in the global frame
    np.testing.assert_allclose((d @ rot)[:, :2], xy, atol=1e-12)  # R^T d has the lidar-frame (x, y)
    assert np.isnan(upright_global_xy(np.array([[math.nan, 0.0]]), rot)).any()
    yaw = rng.uniform(-math.pi, math.pi, size=20)
    heading = upright_global_yaw(yaw, rot)
    back = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], axis=1) @ rot
    np.testing.assert_allclose(np.arctan2(back[:, 1], back[:, 0]), yaw, atol=1e-12)


# ------------------------------------------------------------------------------------------ corners


def test_corners_hand_computed():
    # l = 4 along the heading, w = 2 across, h = 1; heading +y (yaw 90 degrees), centre (10, 20, 1)
    box = np.array([[10.0, 20.0, 1.0, 2.0, 4.0, 1.0, math.pi / 2, 0.0, 0.0]])
    expected = np.array(
        [
            [9.0, 22.0, 1.5],  # front (+y), left (-x), top
            [11.0, 22.0, 1.5],  # front, right, top
            [11.0, 22.0, 0.5],  # front, right, bottom
            [9.0, 22.0, 0.5],  # front, left, bottom
            [9.0, 18.0, 1.5],  # back ...
            [11.0, 18.0, 1.5],
            [11.0, 18.0, 0.5],
            [9.0, 18.0, 0.5],
        ]
    )
    corners = box_corners(box)
    assert isinstance(corners, np.ndarray) and corners.shape == (1, 8, 3)
    np.testing.assert_allclose(corners[0], expected, atol=1e-12)
    torch_corners = box_corners(torch.tensor(box))
    assert isinstance(torch_corners, torch.Tensor)
    np.testing.assert_allclose(torch_corners.numpy(), corners)


def test_corners_centre_and_extent():
    boxes = random_boxes(torch.Generator().manual_seed(6), 5)
    corners = box_corners(boxes)
    assert torch.allclose(corners.mean(dim=1), boxes[:, :3])
    # edge 0-4 runs along the heading with length l; 0-1 across with length w; 0-3 vertical with length h
    assert torch.allclose((corners[:, 0] - corners[:, 4]).norm(dim=-1), boxes[:, 4])
    assert torch.allclose((corners[:, 0] - corners[:, 1]).norm(dim=-1), boxes[:, 3])
    assert torch.allclose((corners[:, 0] - corners[:, 3]).norm(dim=-1), boxes[:, 5])
    heading = torch.stack([boxes[:, 6].cos(), boxes[:, 6].sin()], dim=-1)
    assert torch.allclose(((corners[:, 0] - corners[:, 4])[:, :2] * heading).sum(-1), boxes[:, 4])


def test_corners_validate():
    with pytest.raises(ValueError, match=r"boxes: expected \(K, 9\)"):
        box_corners(np.zeros((2, 7)))
    with pytest.raises(ValueError, match="boxes: expected an array of numbers"):
        box_corners([["a"] * 9])
