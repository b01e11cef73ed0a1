"""Random test geometry shared by the box and geometry tests: boxes, rotations, rigid transforms."""

from __future__ import annotations

import math

import numpy as np
import torch


def random_boxes(gen: torch.Generator, k: int) -> torch.Tensor:
    """(k, 9) float64 boxes: centres in +-50 m, sizes 0.1-5.1 m, any yaw, normal velocities."""
    centre = torch.rand(k, 3, generator=gen, dtype=torch.float64) * 100 - 50
    size = torch.rand(k, 3, generator=gen, dtype=torch.float64) * 5 + 0.1
    yaw = torch.rand(k, 1, generator=gen, dtype=torch.float64) * 2 * math.pi - math.pi
    vel = torch.randn(k, 2, generator=gen, dtype=torch.float64)
    return torch.cat([centre, size, yaw, vel], dim=1)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation (3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def rigid(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """The 4x4 transform of a rotation and a translation."""
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, trans
    return m
