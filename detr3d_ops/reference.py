"""The original DETR3D sampling chain in plain PyTorch: the oracle in tests, the device fallback, the baseline.

It computes what the original `feature_sampling` + `Detr3DCrossAtten` do (project with `lidar2img`, mask,
one `F.grid_sample` per level, weight, sum), with one deliberate difference: an invalid projection (behind the
camera, outside the image, or non-finite anywhere) contributes exactly nothing, so NaN or inf in the inputs
cannot leak into the output or into any gradient (the original multiplies NaN samples by a zero mask).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from detr3d_ops._validation import SamplingArgs, normalize
from detr3d_ops.shared import SharedFeatures

__all__ = ["feature_sampling", "project"]


def project(
    args: SamplingArgs,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project every point into every camera (`project_points` on checked arguments).

    Returns the normalised grid (B, N, Q, P, 2) in grid_sample's [-1, 1] convention (invalid entries set far
    outside the image) and the validity mask (B, N, Q, P).
    """
    return project_points(
        args.reference_points, args.lidar2img, args.image_height, args.image_width, args.pc_range, args.eps
    )


def project_points(
    points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_height: float,
    image_width: float,
    pc_range: Sequence[float] | None,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """points (B, Q, P, 3), lidar2img (B, N, 4, 4) -> grid (B, N, Q, P, 2) (invalid: -3, all four taps
    outside) and validity mask (B, N, Q, P), the op's projection rules. The one definition of them in plain
    PyTorch: the reference chain's and, traced, the ONNX decomposition's (`detr3d_ops.onnx`): elementwise
    arithmetic in the points' dtype (pc_range's span hi - lo rounded to it first, as the kernel), no
    data-dependent control flow."""
    if pc_range is not None:  # x * span + lo per axis, lo and span = hi - lo rounded to the points' dtype
        lo, span = _range_in_dtype(pc_range, points.dtype)
        points = torch.stack([points[..., k] * span[k] + lo[k] for k in range(3)], -1)
    # Non-finite inputs are replaced before any arithmetic so that their (masked) gradients stay exactly 0.
    points_ok = torch.isfinite(points).all(-1)  # (B, Q, P)
    matrix_ok = torch.isfinite(lidar2img[..., :3, :]).flatten(-2).all(-1)  # (B, N)
    points = torch.where(points_ok[..., None], points, torch.zeros_like(points))
    lidar2img = torch.where(matrix_ok[..., None, None], lidar2img, torch.zeros_like(lidar2img))
    # h = lidar2img @ (x, y, z, 1), written as the sum the matmul computes, in a fixed order.
    m = lidar2img[:, :, None, None, :3, :]  # (B, N, 1, 1, 3, 4)
    p = points[:, None, :, :, None, :]  # (B, 1, Q, P, 1, 3)
    h = m[..., 0] * p[..., 0] + m[..., 1] * p[..., 1] + m[..., 2] * p[..., 2] + m[..., 3]  # (B, N, Q, P, 3)
    with torch.no_grad():
        depth = h[..., 2]
        u = h[..., 0] / torch.clamp_min(depth, eps)
        v = h[..., 1] / torch.clamp_min(depth, eps)
        gx = (u / image_width - 0.5) * 2
        gy = (v / image_height - 0.5) * 2
        valid = (
            points_ok[:, None]
            & matrix_ok[:, :, None, None]
            & torch.isfinite(h).all(-1)
            & (depth > eps)
            & (gx > -1.0)
            & (gx < 1.0)
            & (gy > -1.0)
            & (gy < 1.0)
        )
    # Invalid entries become the harmless (0, 0, 1) (Python scalars, not tensor constants: traceable).
    hx = torch.where(valid, h[..., 0], torch.zeros_like(depth))
    hy = torch.where(valid, h[..., 1], torch.zeros_like(depth))
    depth = torch.clamp_min(torch.where(valid, h[..., 2], torch.ones_like(depth)), eps)
    gx = (hx / depth / image_width - 0.5) * 2
    gy = (hy / depth / image_height - 0.5) * 2
    grid = torch.stack((gx, gy), -1)
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, -3.0))  # all four taps outside
    return grid, valid


def _range_in_dtype(pc_range: Sequence[float], dtype: torch.dtype) -> tuple[list[float], list[float]]:
    """(lo, hi - lo) per axis as the kernel computes them in ``dtype`` (float32 or float64), as Python floats
    that hold those values exactly."""
    cast = np.float32 if dtype == torch.float32 else np.float64
    lo = [cast(v) for v in pc_range[:3]]
    span = [cast(cast(pc_range[k + 3]) - lo[k]) for k in range(3)]
    return [float(v) for v in lo], [float(v) for v in span]


def feature_sampling(
    feats: Sequence[torch.Tensor] | SharedFeatures,
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_size: Sequence[float],
    pc_range: Sequence[float] | None = None,
    weights: torch.Tensor | None = None,
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample multi-view, multi-level features at projected 3D points; same contract as the fused op.

    feats: L tensors (B, N, C, H_l, W_l); reference_points: (B, Q, 3) or (B, Q, P, 3); lidar2img: (B, N, 4, 4);
    weights: None (masked average, eq. 4 of the paper), (B, Q, N, P, L) or (B, Q, N, P, L, G).
    Returns out (B, Q, C) and mask (B, Q, N, P).
    """
    if isinstance(feats, SharedFeatures):  # plain autograd on the wrapped tensors
        feats = feats.inputs
    args = normalize(feats, reference_points, lidar2img, image_size, pc_range, weights, eps)
    return _sample(args)


def _sample(args: SamplingArgs) -> tuple[torch.Tensor, torch.Tensor]:
    grid, valid = project(args)  # (B, N, Q, P, 2), (B, N, Q, P)
    B, N, Q, P = valid.shape
    C, L = args.feats[0].shape[2], len(args.feats)
    sampled = []
    for feat in args.feats:
        _, _, _, H, W = feat.shape
        level = F.grid_sample(
            feat.reshape(B * N, C, H, W),
            grid.reshape(B * N, Q, P, 2),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )  # (B * N, C, Q, P)
        sampled.append(level.view(B, N, C, Q, P))
    sampled = torch.stack(sampled, -1)  # (B, N, C, Q, P, L)
    mask = valid.permute(0, 2, 1, 3)  # (B, Q, N, P)
    if args.weights is None:
        count = valid.sum(dim=(1, 3)).to(sampled.dtype) * L  # (B, Q)
        out = sampled.sum(dim=(1, 4, 5)) / torch.clamp_min(count, 1.0)[:, None, :]  # (B, C, Q)
    else:
        G = args.weights.shape[-1]
        w = args.weights.permute(0, 2, 5, 1, 3, 4)  # (B, N, G, Q, P, L)
        w = torch.where(valid[:, :, None, :, :, None], w, torch.zeros_like(w))
        grouped = sampled.view(B, N, G, C // G, Q, P, L)
        out = (grouped * w[:, :, :, None]).sum(dim=(1, 5, 6)).reshape(B, C, Q)
    return out.transpose(1, 2), mask
