"""Sparse4D's deformable aggregation written from Sparse4D's sources (HorizonRobotics/Sparse4D, v3.0 tag and
main; the v2.0 kernel tests locations the same way), independently of detr3d_ops: the oracles of
tests/ops/test_deformable_aggregation.py.

* `cuda_kernel_aggregation`: projects/mmdet3d_plugin/ops/src/deformable_aggregation_cuda.cu
  (`deformable_aggregation_kernel` + `bilinear_sampling`), one (camera, level) at a time, vectorised over
  batch, anchors, points and channels. Its gradients come from autograd, and they are the kernel's formulas
  (`bilinear_sampling_grad`) because they differentiate the same bilinear expression.
* `pytorch_path_aggregation`: projects/mmdet3d_plugin/models/blocks.py, `DeformableFeatureAggregation`'s
  path without the op: `feature_sampling` (the projection excluded: it starts from the normalised points)
  then `multi_view_level_fusion` then the sum over points in `forward`.
* `sparse4d_feature_maps_format`: projects/mmdet3d_plugin/ops/__init__.py, `feature_maps_format` for one list
  of levels (the form Sparse4D's detector passes).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F


def cuda_kernel_aggregation(
    mc_ms_feat: torch.Tensor,
    spatial_shape: torch.Tensor,
    scale_start_index: torch.Tensor,
    sampling_location: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """(bs, num_anchors, num_embeds): what deformable_aggregation_kernel accumulates with its atomicAdds.

    One deliberate departure: the kernel's test `if (loc_w <= 0 || loc_w >= 1) return;` lets NaN through (its
    comparisons are false), after which floorf(NaN) is converted to int; here a location counts only when
    0 < x < 1 and 0 < y < 1, the strict test of issue #17, so NaN contributes nothing.
    """
    bs, num_feat, num_embeds = mc_ms_feat.shape
    _, num_anchors, num_pts, num_cams, _ = sampling_location.shape
    num_scale = spatial_shape.shape[1]
    num_groups = weights.shape[5]
    # `weights + idx / (num_embeds / num_groups)` with idx ending in channel_index: channel c reads group
    # c // (num_embeds / num_groups) of its (anchor, point, camera, scale) weights.
    channel_group = torch.arange(num_embeds, device=mc_ms_feat.device) // (num_embeds // num_groups)
    batch = torch.arange(bs, device=mc_ms_feat.device)[:, None, None]
    out = mc_ms_feat.new_zeros((bs, num_anchors, num_embeds))
    for cam_index in range(num_cams):
        # loc_offset = ((anchor * num_pts + pt) * num_cams + cam) << 1: (loc_w, loc_h) = location[..., cam, :]
        loc_w = sampling_location[:, :, :, cam_index, 0]
        loc_h = sampling_location[:, :, :, cam_index, 1]
        counts = (loc_w > 0) & (loc_w < 1) & (loc_h > 0) & (loc_h < 1)
        # Locations that return early never enter the arithmetic (keeps NaN out of autograd's graph).
        loc_w = torch.where(counts, loc_w, torch.full_like(loc_w, 0.5))
        loc_h = torch.where(counts, loc_h, torch.full_like(loc_h, 0.5))
        for scale_index in range(num_scale):
            # spatial_shape[cam_scale_index << 1] is h, [+1] is w; value_offset = (b * num_feat + start) * C + c
            h = int(spatial_shape[cam_index, scale_index, 0])
            w = int(spatial_shape[cam_index, scale_index, 1])
            start = int(scale_start_index[cam_index, scale_index])
            h_im = loc_h * h - 0.5
            w_im = loc_w * w - 0.5
            sample = _bilinear_sampling(mc_ms_feat, batch, start, h, w, h_im, w_im)  # (bs, A, P, C)
            weight = weights[:, :, :, cam_index, scale_index][..., channel_group]  # (bs, A, P, C)
            contribution = torch.where(counts[..., None], sample * weight, torch.zeros_like(sample))
            out = out + contribution.sum(dim=2)  # atomicAdd into output[anchor, channel] over the points
    return out


def _bilinear_sampling(feat, batch, start, height, width, h_im, w_im):
    """`bilinear_sampling`: the four neighbours of (h_im, w_im), each read only under the kernel's bounds test
    (zero otherwise), weighted w1..w4. The row of pixel (y, x) is start + y * width + x (w_stride = C)."""
    h_low = torch.floor(h_im).detach()  # floorf: piecewise constant, no gradient
    w_low = torch.floor(w_im).detach()
    h_high, w_high = h_low + 1, w_low + 1
    lh = h_im - h_low
    lw = w_im - w_low
    hh, hw = 1 - lh, 1 - lw
    corners = (
        (h_low, w_low, hh * hw, (h_low >= 0) & (w_low >= 0)),  # v1, w1
        (h_low, w_high, hh * lw, (h_low >= 0) & (w_high <= width - 1)),  # v2, w2
        (h_high, w_low, lh * hw, (h_high <= height - 1) & (w_low >= 0)),  # v3, w3
        (h_high, w_high, lh * lw, (h_high <= height - 1) & (w_high <= width - 1)),  # v4, w4
    )
    val = 0
    for y, x, weight, read in corners:
        row = (start + y * width + x).long()
        row = torch.where(read, row, torch.full_like(row, start))  # any in-bounds row; not read below
        v = feat[batch, row]  # (bs, A, P, C)
        v = torch.where(read[..., None], v, torch.zeros_like(v))
        val = val + weight[..., None] * v
    return val


def pytorch_path_aggregation(
    feature_maps: Sequence[torch.Tensor], sampling_location: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """(bs, num_anchor, embed_dims) from DeformableFeatureAggregation without the op.

    feature_maps: the L levels (bs, num_cams, C, H, W); sampling_location (bs, num_anchor, num_pts, num_cams, 2)
    and weights (bs, num_anchor, num_pts, num_cams, num_levels, num_groups) in the op's layout, which `forward`
    builds from project_points' (bs, num_cams, num_anchor, num_pts, 2) with permute(0, 2, 3, 1, 4) and from
    _get_weights' (bs, num_anchor, num_cams, num_levels, num_pts, num_groups) with permute(0, 1, 4, 2, 3, 5).
    """
    num_levels, num_cams = len(feature_maps), feature_maps[0].shape[1]
    bs, num_anchor, num_pts = sampling_location.shape[:3]
    embed_dims, num_groups = feature_maps[0].shape[2], weights.shape[-1]
    points_2d = sampling_location.permute(0, 3, 1, 2, 4)  # back to project_points' layout
    path_weights = weights.permute(0, 1, 3, 4, 2, 5)  # back to _get_weights' layout
    # feature_sampling: grid_sample with its default arguments (spelled out here) at 2 p - 1, on
    # (bs * num_cams) maps per level, no validity test.
    grid = (points_2d * 2 - 1).flatten(end_dim=1)  # (bs * num_cams, num_anchor, num_pts, 2)
    defaults = {"mode": "bilinear", "padding_mode": "zeros", "align_corners": False}
    sampled = torch.stack(
        [F.grid_sample(fm.flatten(end_dim=1), grid, **defaults) for fm in feature_maps], dim=1
    )
    sampled = sampled.reshape(bs, num_cams, num_levels, embed_dims, num_anchor, num_pts)
    sampled = sampled.permute(0, 4, 1, 2, 5, 3)  # (bs, num_anchor, num_cams, num_levels, num_pts, embed_dims)
    # multi_view_level_fusion: weights times the grouped channels, summed over cameras then levels.
    grouped = sampled.reshape(*sampled.shape[:-1], num_groups, embed_dims // num_groups)
    fused = (path_weights[..., None] * grouped).sum(dim=2).sum(dim=2)  # (bs, num_anchor, num_pts, G, C / G)
    return fused.reshape(bs, num_anchor, num_pts, embed_dims).sum(dim=2)  # forward: sum over the points


def sparse4d_feature_maps_format(feature_maps: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """feature_maps_format(feature_maps) for one list of levels (bs, num_cams, C, H, W): each camera's levels
    flattened (H, W) row-major and concatenated channels last, cameras one after the other; spatial_shape the
    levels' (H, W) for every camera (int64); scale_start_index the exclusive cumulative sum of H * W over
    (camera, level) in that order (int64)."""
    bs, num_cams = feature_maps[0].shape[:2]
    per_camera = torch.cat([f.reshape(bs, num_cams, f.shape[2], -1) for f in feature_maps], dim=-1)
    mc_ms_feat = per_camera.permute(0, 1, 3, 2).reshape(bs, -1, per_camera.shape[2])
    spatial_shape = torch.tensor([[list(f.shape[-2:]) for f in feature_maps]] * num_cams, dtype=torch.int64)
    sizes = (spatial_shape[..., 0] * spatial_shape[..., 1]).flatten()
    scale_start_index = (torch.cumsum(sizes, 0) - sizes).reshape(num_cams, -1)
    return [mc_ms_feat, spatial_shape, scale_start_index]
