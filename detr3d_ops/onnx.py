"""The custom ops in standard ONNX operators: decompositions the exporter applies in place of the C++ kernels.

`decompositions()` maps each op to a function of plain PyTorch operators with the op's semantics, for
``ExportedProgram.run_decompositions`` (what `detr3d.export.to_onnx` runs before ``torch.onnx.export``): every
model that calls an op exports the same way, and the exported graph holds only default-domain ONNX ops
(MatMul-free projection arithmetic, comparisons, ``Where``, ``GridSample`` (bilinear, zeros,
align_corners=0), ``ReduceSum``). They are the ops' contracts written once more for tracing, not for eager use:
`detr3d_ops.reference` stays the oracle and the device fallback.

- ``feature_sampling``: project (x W-span + lo per axis after pc_range, in the points' dtype as the kernel),
  mask (all finite, depth > eps, strictly inside -1 < g < 1), one ``GridSample`` per level at the masked grid
  (invalid projections are moved far outside the map, so they read nothing), then the masked average (divisor
  max(1, valid x L)) or the weighted sum with invalid weights zeroed.
- ``deformable_aggregation``: one ``GridSample`` per camera and level at ``2 x location - 1``, locations
  outside the open unit square (or NaN) contributing nothing. Its map layout (``spatial_shape``,
  ``scale_start_index``) must be constants of the traced program (as Sparse4D's `feature_maps_format` makes
  them): the graph has fixed map sizes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["decompositions", "deformable_aggregation_decomposition", "feature_sampling_decomposition"]


def _project(
    points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_height: float,
    image_width: float,
    pc_range: Sequence[float] | None,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """points (B, Q, P, 3), lidar2img (B, N, 4, 4) -> grid (B, N, Q, P, 2) for grid_sample (invalid: -3, all
    taps outside) and the validity mask (B, N, Q, P)."""
    dtype = np.float32 if points.dtype == torch.float32 else np.float64
    if pc_range is not None:  # x * span + lo per axis, span = hi - lo in the points' dtype (the kernel's)
        lo = [dtype(v) for v in pc_range[:3]]
        span = [float(dtype(dtype(pc_range[k + 3]) - lo[k])) for k in range(3)]
        points = torch.stack([points[..., k] * span[k] + float(lo[k]) for k in range(3)], -1)
    points_ok = torch.isfinite(points).all(-1)  # (B, Q, P)
    matrix_ok = torch.isfinite(lidar2img[..., :3, :]).flatten(-2).all(-1)  # (B, N)
    points = torch.where(points_ok[..., None], points, torch.zeros_like(points))
    lidar2img = torch.where(matrix_ok[..., None, None], lidar2img, torch.zeros_like(lidar2img))
    m = lidar2img[:, :, None, None, :3, :]  # (B, N, 1, 1, 3, 4)
    p = points[:, None, :, :, None, :]  # (B, 1, Q, P, 1, 3)
    h = m[..., 0] * p[..., 0] + m[..., 1] * p[..., 1] + m[..., 2] * p[..., 2] + m[..., 3]  # (B, N, Q, P, 3)
    depth = torch.clamp_min(h[..., 2], eps)
    gx = (h[..., 0] / depth / image_width - 0.5) * 2
    gy = (h[..., 1] / depth / image_height - 0.5) * 2
    valid = (
        points_ok[:, None]
        & matrix_ok[:, :, None, None]
        & torch.isfinite(h).all(-1)
        & (h[..., 2] > eps)
        & (gx > -1.0)
        & (gx < 1.0)
        & (gy > -1.0)
        & (gy < 1.0)
    )
    grid = torch.stack((gx, gy), -1)
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, -3.0))
    return grid, valid


def feature_sampling_decomposition(
    feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_height: float,
    image_width: float,
    pc_range: Sequence[float] | None,
    weights: torch.Tensor | None,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``detr3d_ops::feature_sampling`` (its schema's arguments) in standard operators -> out (B, Q, C),
    mask (B, Q, N, P)."""
    points = reference_points.unsqueeze(2) if reference_points.dim() == 3 else reference_points
    grid, valid = _project(points, lidar2img, image_height, image_width, pc_range, eps)
    B, N, Q, P = valid.shape
    C, L = feats[0].shape[2], len(feats)
    sampled = []
    for feat in feats:
        H, W = feat.shape[-2:]
        level = F.grid_sample(
            feat.reshape(B * N, C, H, W),
            grid.reshape(B * N, Q, P, 2),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )  # (B N, C, Q, P)
        sampled.append(level.reshape(B, N, C, Q, P))
    stacked = torch.stack(sampled, -1)  # (B, N, C, Q, P, L)
    mask = valid.permute(0, 2, 1, 3)  # (B, Q, N, P)
    if weights is None:
        count = valid.to(stacked.dtype).sum(dim=(1, 3)) * L  # (B, Q)
        out = stacked.sum(dim=(1, 4, 5)) / torch.clamp_min(count, 1.0)[:, None, :]  # (B, C, Q)
    else:
        w = weights if weights.dim() == 6 else weights.unsqueeze(-1)  # (B, Q, N, P, L, G)
        G = w.shape[-1]
        w = w.permute(0, 2, 5, 1, 3, 4)  # (B, N, G, Q, P, L)
        w = torch.where(valid[:, :, None, :, :, None], w, torch.zeros_like(w))
        grouped = stacked.reshape(B, N, G, C // G, Q, P, L)
        out = (grouped * w[:, :, :, None]).sum(dim=(1, 5, 6)).reshape(B, C, Q)
    return out.transpose(1, 2), mask


def deformable_aggregation_decomposition(
    mc_ms_feat: torch.Tensor,
    spatial_shape: torch.Tensor,
    scale_start_index: torch.Tensor,
    sampling_location: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """``detr3d_ops::deformable_aggregation`` in standard operators -> (bs, num_anchor, C); the map layout
    tensors must hold constants (their values fix the graph's slices)."""
    shapes = spatial_shape.tolist()
    starts = scale_start_index.tolist()
    B, _, C = mc_ms_feat.shape
    _, A, P, N, L, G = weights.shape
    x, y = sampling_location[..., 0], sampling_location[..., 1]
    valid = (x > 0) & (x < 1) & (y > 0) & (y < 1)  # (B, A, P, N); False for NaN
    grid = torch.where(valid[..., None], sampling_location, torch.full_like(sampling_location, -1.0)) * 2 - 1
    w = torch.where(valid[..., None, None], weights, torch.zeros_like(weights))
    out = None
    for n in range(N):
        for level in range(L):
            H, W = (int(v) for v in shapes[n][level])
            start = int(starts[n][level])
            fmap = mc_ms_feat[:, start : start + H * W].reshape(B, H, W, C).permute(0, 3, 1, 2)
            sampled = F.grid_sample(
                fmap, grid[:, :, :, n], mode="bilinear", padding_mode="zeros", align_corners=False
            )  # (B, C, A, P)
            wl = w[:, :, :, n, level].permute(0, 3, 1, 2)  # (B, G, A, P)
            term = (sampled.reshape(B, G, C // G, A, P) * wl[:, :, None]).sum(-1)
            out = term if out is None else out + term
    return out.reshape(B, C, A).transpose(1, 2)


def decompositions() -> dict[torch._ops.OpOverload, Callable[..., object]]:
    """{op overload: its decomposition} for every custom op that has a forward graph to export."""
    return {
        torch.ops.detr3d_ops.feature_sampling.default: feature_sampling_decomposition,
        torch.ops.detr3d_ops.deformable_aggregation.default: deformable_aggregation_decomposition,
    }
