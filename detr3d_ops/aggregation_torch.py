"""`deformable_aggregation` in plain PyTorch, with the semantics of Sparse4D's CUDA kernel: the op off the CPU.

One `F.grid_sample` (bilinear, zeros, align_corners=False) per camera and level at 2 * location - 1, which is
the kernel's sample at (x W - 0.5, y H - 0.5), with the locations outside the open unit square (and NaN)
contributing nothing. Works on any device; its tap coordinates may differ from the CPU kernel's in the last
bit (grid_sample computes them as ((2 x - 1) + 1) W / 2 - 0.5).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from detr3d_ops._aggregation_args import check_aggregation_args, map_layout

__all__ = ["deformable_aggregation"]


def deformable_aggregation(
    mc_ms_feat: torch.Tensor,
    spatial_shape: torch.Tensor,
    scale_start_index: torch.Tensor,
    sampling_location: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """Same contract as `detr3d_ops.deformable_aggregation` (float32/float64 inputs); returns (bs, num_anchor, C)."""
    B, F_rows, C, A, P, N, L, G = check_aggregation_args(
        mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights
    )
    layout = map_layout(spatial_shape, scale_start_index, F_rows)
    x, y = sampling_location[..., 0], sampling_location[..., 1]
    valid = (x > 0) & (x < 1) & (y > 0) & (y < 1)  # (B, A, P, N); False for NaN
    # Locations that do not count are moved far outside the map before any arithmetic (all four taps outside:
    # nothing is read, so neither NaN locations nor NaN features reach the output or a gradient).
    safe = torch.where(valid[..., None], sampling_location, torch.full_like(sampling_location, -1.0))
    grid = safe * 2 - 1
    w = torch.where(valid[..., None, None], weights, torch.zeros_like(weights))
    out = mc_ms_feat.new_zeros((B, G, C // G, A))
    for n in range(N):
        for level, (H, W, start) in enumerate(layout[n]):
            fmap = mc_ms_feat[:, start : start + H * W].reshape(B, H, W, C).permute(0, 3, 1, 2)
            sampled = F.grid_sample(
                fmap, grid[:, :, :, n], mode="bilinear", padding_mode="zeros", align_corners=False
            )  # (B, C, A, P)
            wl = w[:, :, :, n, level].permute(0, 3, 1, 2)  # (B, G, A, P)
            out = out + (sampled.view(B, G, C // G, A, P) * wl[:, :, None]).sum(-1)
    return out.reshape(B, C, A).transpose(1, 2)
