"""The custom ops in standard ONNX operators: decompositions the exporter applies in place of the C++ kernels.

`decompositions()` maps each op to a function of plain PyTorch operators with the op's semantics, for
``ExportedProgram.run_decompositions`` (what `detr3d.export.to_onnx` runs before ``torch.onnx.export``): every
model that calls an op exports the same way, and the exported graph holds only default-domain ONNX ops
(MatMul-free projection arithmetic, comparisons, ``Where``, ``GridSample`` (bilinear, zeros,
align_corners=0), ``Gather``, ``ReduceSum``). They are the ops' contracts written once more for tracing, not
for eager use: `detr3d_ops.reference` stays the oracle and the device fallback.

- ``feature_sampling``: project (`detr3d_ops.reference.project_points`, the reference chain's own projection),
  mask (all finite, depth > eps, strictly inside -1 < g < 1), one ``GridSample`` per level at the masked grid
  (invalid projections are moved far outside the map, so they read nothing), then the masked average (divisor
  max(1, valid x L)) or the weighted sum with invalid weights zeroed.
- ``deformable_aggregation``: per camera, each location's pixel (x W - 0.5, y H - 0.5) on every level, its
  four taps' rows of mc_ms_feat (start + y W + x) computed from ``spatial_shape`` / ``scale_start_index`` as
  tensors and read with one ``Gather``, bilinear weights with taps outside the map at 0, and locations outside
  the open unit square (or NaN) weighted 0. The layout is never read as Python numbers, so it may be a
  constant, a buffer or an input of the traced program (torch.export keeps all three as tensors).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

from detr3d_ops.reference import project_points

__all__ = ["decompositions", "deformable_aggregation_decomposition", "feature_sampling_decomposition"]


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
    grid, valid = project_points(points, lidar2img, image_height, image_width, pc_range, eps)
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
    """``detr3d_ops::deformable_aggregation`` in standard operators -> (bs, num_anchor, C).

    The map layout is read as tensors, never as Python numbers: each tap's row of mc_ms_feat is computed from
    ``spatial_shape`` and ``scale_start_index`` (start + y W + x) and gathered, so the graph is the same whether
    the layout is a constant, a buffer or an input of the traced program. Per camera (all its levels at once):
    pixel (x W - 0.5, y H - 0.5), its four taps with bilinear weights, taps outside the map weighted 0 (and
    read at the map's first row: a NaN there would reach the output as NaN x 0, where the op reads nothing),
    locations outside the open unit square (or NaN) weighted 0 on every tap. The layout values are not checked here (the op checks them when it runs): a map outside mc_ms_feat's rows
    makes the runtime's Gather fail or read wrong rows."""
    B, F_rows, C = mc_ms_feat.shape
    _, A, P, N, L, G = weights.shape
    dtype = mc_ms_feat.dtype
    x, y = sampling_location[..., 0], sampling_location[..., 1]  # (B, A, P, N)
    valid = (x > 0) & (x < 1) & (y > 0) & (y < 1)  # False for NaN
    half = torch.full_like(x, 0.5)
    x, y = torch.where(valid, x, half), torch.where(valid, y, half)  # no NaN reaches the index arithmetic
    w = torch.where(valid[..., None, None], weights, torch.zeros_like(weights))  # (B, A, P, N, L, G)
    shapes = spatial_shape.to(torch.int64)
    starts = scale_start_index.to(torch.int64)
    table = mc_ms_feat.reshape(B * F_rows, C)
    batch_row = (torch.arange(B, device=mc_ms_feat.device) * F_rows).reshape(B, 1, 1, 1, 1)
    out = mc_ms_feat.new_zeros((B, A, G, C // G))  # also the answer without cameras
    for n in range(N):
        H, W, start = shapes[n, :, 0], shapes[n, :, 1], starts[n]  # (L,)
        px = x[..., n, None] * W.to(dtype) - 0.5  # (B, A, P, L)
        py = y[..., n, None] * H.to(dtype) - 0.5
        x0, y0 = torch.floor(px), torch.floor(py)
        fx, fy = px - x0, py - y0
        x0, y0 = x0.to(torch.int64), y0.to(torch.int64)
        rows, taps = [], []
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                tx, ty = x0 + dx, y0 + dy
                inside = (tx >= 0) & (tx < W) & (ty >= 0) & (ty < H)
                rows.append(torch.where(inside, start + ty * W + tx, start.expand_as(tx)))
                taps.append(torch.where(inside, wy * wx, torch.zeros_like(wx)))
        row = torch.stack(rows, -1) + batch_row  # (B, A, P, L, 4)
        tap = torch.stack(taps, -1)  # (B, A, P, L, 4)
        values = table.index_select(0, row.reshape(-1)).reshape(B, A, P * L * 4, G, C // G)
        weight = (w[:, :, :, n, :, None, :] * tap[..., None]).reshape(B, A, P * L * 4, G, 1)
        out = out + (values * weight).sum(2)  # (B, A, G, C // G)
    return out.reshape(B, A, C)


def decompositions() -> dict[torch._ops.OpOverload, Callable[..., object]]:
    """{op overload: its decomposition} for every custom op that has a forward graph to export."""
    return {
        torch.ops.detr3d_ops.feature_sampling.default: feature_sampling_decomposition,
        torch.ops.detr3d_ops.deformable_aggregation.default: deformable_aggregation_decomposition,
    }
