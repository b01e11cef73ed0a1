"""Argument checks of `deformable_aggregation`, shared by the public function, the fake kernel and the
pure-PyTorch path.

Shapes, dtypes and devices are checked here with the argument's name and the expected vs actual value. The
values of `spatial_shape` and `scale_start_index` index memory: the C++ entry point checks them against
mc_ms_feat's dim 1 (so a direct `torch.ops` call cannot read out of bounds either), and `map_layout` does the
same for the pure-PyTorch path.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from detr3d_ops._flat_maps import FlatMap, checked_map, require_tensor

_FLOATING = (torch.float32, torch.float64)
_INTEGER = (torch.int32, torch.int64)


class AggregationSizes(NamedTuple):
    """The problem's sizes: mc_ms_feat (B, F, C), sampling_location (B, A, P, N, 2), weights (B, A, P, N, L, G)."""

    B: int
    F: int
    C: int
    A: int
    P: int
    N: int
    L: int
    G: int


def check_aggregation_args(
    mc_ms_feat: torch.Tensor,
    spatial_shape: torch.Tensor,
    scale_start_index: torch.Tensor,
    sampling_location: torch.Tensor,
    weights: torch.Tensor,
) -> AggregationSizes:
    """Check shapes, dtypes and devices (not the values of the integer tensors); returns the sizes."""
    feat = require_tensor("mc_ms_feat", mc_ms_feat)
    if feat.dim() != 3:
        raise ValueError(
            f"mc_ms_feat: expected a 3-D tensor (bs, sum over cameras and levels of H*W, C), got shape "
            f"{tuple(feat.shape)}"
        )
    if feat.dtype not in _FLOATING:
        raise TypeError(f"mc_ms_feat: expected float32 or float64, got {feat.dtype}")
    dtype, device = feat.dtype, feat.device
    B, F, C = feat.shape
    shapes = require_tensor("spatial_shape", spatial_shape)
    if shapes.dim() != 3 or shapes.shape[2] != 2:
        raise ValueError(
            f"spatial_shape: expected shape (num_cams, num_levels, 2), got {tuple(shapes.shape)}"
        )
    N, L = shapes.shape[:2]
    starts = require_tensor("scale_start_index", scale_start_index)
    if tuple(starts.shape) != (N, L):
        raise ValueError(
            f"scale_start_index: expected shape (num_cams, num_levels) = {(N, L)} like spatial_shape, "
            f"got {tuple(starts.shape)}"
        )
    for name, t in (("spatial_shape", shapes), ("scale_start_index", starts)):
        if t.dtype not in _INTEGER:
            raise TypeError(f"{name}: expected an integer tensor (int32 or int64), got {t.dtype}")
        if t.device != device:
            raise ValueError(f"{name}: expected device {device} like mc_ms_feat, got {t.device}")
    loc = require_tensor("sampling_location", sampling_location)
    if loc.dim() != 5 or loc.shape[0] != B or loc.shape[3] != N or loc.shape[4] != 2:
        raise ValueError(
            f"sampling_location: expected shape (bs={B}, num_anchor, num_pts, num_cams={N}, 2), "
            f"got {tuple(loc.shape)}"
        )
    A, P = loc.shape[1:3]
    w = require_tensor("weights", weights)
    if w.dim() != 6 or tuple(w.shape[:5]) != (B, A, P, N, L) or w.shape[5] < 1:
        raise ValueError(
            "weights: expected shape (bs, num_anchor, num_pts, num_cams, num_levels, num_groups) = "
            f"{(B, A, P, N, L)} + (G,), got {tuple(w.shape)}"
        )
    G = w.shape[5]
    if C % G != 0:
        raise ValueError(f"weights: the group count G={G} must divide the channel count C={C}")
    for name, t in (("sampling_location", loc), ("weights", w)):
        if t.dtype != dtype:
            raise TypeError(f"{name}: expected dtype {dtype} like mc_ms_feat, got {t.dtype}")
        if t.device != device:
            raise ValueError(f"{name}: expected device {device} like mc_ms_feat, got {t.device}")
    return AggregationSizes(B, F, C, A, P, N, L, G)


def map_layout(spatial_shape: torch.Tensor, scale_start_index: torch.Tensor, F: int) -> list[list[FlatMap]]:
    """The maps per (camera, level), read from the integer tensors and checked to lie inside dim 1 (size F)."""
    return [
        [
            checked_map(
                H,
                W,
                start,
                F,
                (f"spatial_shape[{n}, {level}]", f"scale_start_index[{n}, {level}]"),
                f"mc_ms_feat's dim 1 (size {F})",
                "map",
                "row",
            )
            for level, ((H, W), start) in enumerate(zip(cam_shapes, cam_starts, strict=True))
        ]
        for n, (cam_shapes, cam_starts) in enumerate(
            zip(spatial_shape.tolist(), scale_start_index.tolist(), strict=True)
        )
    ]
