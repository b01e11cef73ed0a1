"""Sparse4D's deformable aggregation (v3's argument layout) as a fused CPU op, with Sparse4D's names.

    from detr3d_ops.deformable_aggregation import (
        DeformableAggregationFunction, deformable_aggregation_function, feature_maps_format,
    )

are drop-ins for the same names of Sparse4D's `projects/mmdet3d_plugin/ops`: `feature_maps_format` flattens the
FPN levels once per frame, and every decoder layer's `DeformableFeatureAggregation` calls the op on them. The
semantics are those of Sparse4D's CUDA kernel (which trained the published checkpoints); see
`deformable_aggregation` for the two places where they differ from Sparse4D's pure-PyTorch path.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from detr3d_ops import (
    _aggregation_registration,  # noqa: F401  (registers fake kernels and autograd)
    aggregation_torch,
)
from detr3d_ops._aggregation_args import check_aggregation_args, map_layout
from detr3d_ops._dispatch import call_op
from detr3d_ops._flat_maps import as_float32_if_low_precision

__all__ = [
    "DeformableAggregationFunction",
    "deformable_aggregation",
    "deformable_aggregation_function",
    "feature_maps_format",
]


def deformable_aggregation(
    mc_ms_feat: torch.Tensor,
    spatial_shape: torch.Tensor,
    scale_start_index: torch.Tensor,
    sampling_location: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """Weighted sum of bilinear samples of every camera's feature levels at 2-D sampling locations.

    Args:
        mc_ms_feat: (bs, sum over cameras and levels of H*W, C): every camera's levels flattened row-major and
            concatenated along dim 1, channels last (what `feature_maps_format` returns).
        spatial_shape: (num_cams, num_levels, 2) int32/int64: (H, W) of every camera's level.
        scale_start_index: (num_cams, num_levels) int32/int64: where each map starts along dim 1.
        sampling_location: (bs, num_anchor, num_pts, num_cams, 2): (x, y) in [0, 1] of the image.
        weights: (bs, num_anchor, num_pts, num_cams, num_levels, num_groups).

    Returns:
        (bs, num_anchor, C): the sum over points, cameras and levels of weight x bilinear sample; channel c
        uses group c // (C // num_groups).

    A location counts only when 0 < x < 1 and 0 < y < 1 (strictly; NaN never counts) and is then sampled on
    every level at pixel (x W - 0.5, y H - 0.5) with zeros outside the map (grid_sample with
    align_corners=False and zeros padding at 2 * location - 1), as Sparse4D's CUDA kernel does. Sparse4D's
    pure-PyTorch path differs in two places: it does not test the locations, so those in the half-pixel band
    just outside the image (-0.5 / W < x <= 0, 1 <= x < 1 + 0.5 / W, same for y with H) still read the border
    pixels; and a NaN location makes the anchor's output NaN (so does the CUDA kernel, whose test
    `loc <= 0 || loc >= 1` lets NaN through), where here it contributes nothing.

    Computes in float32 or float64; float16/bfloat16 inputs are computed in float32 (Sparse4D's `.float()`).
    Gradients reach mc_ms_feat, sampling_location and weights, computed without atomics (bit-identical for
    any thread count). Off the CPU it runs `detr3d_ops.aggregation_torch` (plain PyTorch, same semantics);
    on meta tensors it gives the output's shape, dtype and device (and its gradients' in the backward).
    """
    mc_ms_feat, sampling_location, weights = (
        as_float32_if_low_precision(t) for t in (mc_ms_feat, sampling_location, weights)
    )
    check_aggregation_args(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights)
    if not _has_op_kernels(mc_ms_feat.device):
        return aggregation_torch.deformable_aggregation(
            mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights
        )
    return call_op(
        torch.ops.detr3d_ops.deformable_aggregation,
        (mc_ms_feat, sampling_location, weights),
        mc_ms_feat,
        spatial_shape,
        scale_start_index,
        sampling_location,
        weights,
    )


deformable_aggregation_function = deformable_aggregation  # Sparse4D v3's name (`ops/__init__.py`)


def _has_op_kernels(device: torch.device) -> bool:
    """The op runs on CPU tensors, and on meta tensors as its fake kernel (shapes only: the values of the
    integer tensors are not read, so the maps' bounds are checked only where the data is); tensors on any other
    device (CUDA, ...) take the pure-PyTorch path, which reads those values."""
    return device.type in ("cpu", "meta")


class DeformableAggregationFunction:
    """Sparse4D's `DeformableAggregationFunction.apply(...)`: the same arguments, `deformable_aggregation`.

    Not an `autograd.Function` of its own: the op's gradients are registered with the op (one definition)."""

    @staticmethod
    def apply(
        mc_ms_feat: torch.Tensor,
        spatial_shape: torch.Tensor,
        scale_start_index: torch.Tensor,
        sampling_location: torch.Tensor,
        weights: torch.Tensor,
    ) -> torch.Tensor:
        return deformable_aggregation(
            mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights
        )


def feature_maps_format(
    feature_maps: Sequence[torch.Tensor] | Sequence[Sequence[torch.Tensor]], inverse: bool = False
) -> list:
    """Sparse4D's `feature_maps_format`: FPN levels to (and, with `inverse`, from) the op's first three arguments.

    `feature_maps` is a list of L levels (bs, num_cams, C, H_l, W_l), or a list of such lists, one per group of
    cameras with their own sizes (same bs, C and L). Returns [mc_ms_feat (bs, rows, C) contiguous,
    spatial_shape (num_cams, L, 2) int64, scale_start_index (num_cams, L) int64] on the levels' device, the
    cameras in order and each camera's levels consecutive. One difference with Sparse4D: for several camera
    groups, Sparse4D restarts every group's scale_start_index at 0 (so its kernel reads the first group's
    features for the others); here they index the group's own rows.

    With `inverse=True`, `feature_maps` is such a triple and the result is a list over groups of consecutive
    cameras with equal sizes, each a list of L tensors (bs, cameras in the group, C, H_l, W_l).
    """
    if inverse:
        if not isinstance(feature_maps, Sequence) or len(feature_maps) != 3:
            raise ValueError(
                "feature_maps: with inverse=True, expected [mc_ms_feat, spatial_shape, scale_start_index]"
            )
        return _unflatten(*feature_maps)
    if isinstance(feature_maps, torch.Tensor) or not isinstance(feature_maps, Sequence) or not feature_maps:
        raise TypeError("feature_maps: expected a non-empty list of levels (bs, num_cams, C, H, W)")
    if not isinstance(feature_maps[0], Sequence):
        return _flatten(feature_maps, "feature_maps")
    groups = [_flatten(levels, f"feature_maps[{i}]") for i, levels in enumerate(feature_maps)]
    (bs, _, C), L = groups[0][0].shape, groups[0][1].shape[1]
    for i, (feat, shapes, _) in enumerate(groups):
        if feat.shape[0] != bs or feat.shape[2] != C or shapes.shape[1] != L:
            raise ValueError(
                f"feature_maps[{i}]: expected bs={bs}, C={C} and {L} levels like feature_maps[0], got bs="
                f"{feat.shape[0]}, C={feat.shape[2]} and {shapes.shape[1]} levels"
            )
    offsets = [0]
    for feat, _, _ in groups[:-1]:
        offsets.append(offsets[-1] + feat.shape[1])
    return [
        torch.cat([feat for feat, _, _ in groups], dim=1),
        torch.cat([shapes for _, shapes, _ in groups], dim=0),
        torch.cat([starts + offset for (_, _, starts), offset in zip(groups, offsets, strict=True)], dim=0),
    ]


def _flatten(levels: Sequence[torch.Tensor], name: str) -> list[torch.Tensor]:
    """One group of cameras: levels (bs, N, C, H, W) -> [(bs, N * sum H*W, C), (N, L, 2), (N, L)]."""
    if isinstance(levels, torch.Tensor) or not isinstance(levels, Sequence) or not levels:
        raise TypeError(f"{name}: expected a non-empty list of levels (bs, num_cams, C, H, W)")
    for level, f in enumerate(levels):
        if not isinstance(f, torch.Tensor) or f.dim() != 5:
            got = tuple(f.shape) if isinstance(f, torch.Tensor) else type(f).__name__
            raise ValueError(f"{name}[{level}]: expected a 5-D tensor (bs, num_cams, C, H, W), got {got}")
        if f.shape[:3] != levels[0].shape[:3]:
            raise ValueError(
                f"{name}[{level}]: expected (bs, num_cams, C) = {tuple(levels[0].shape[:3])} like {name}[0], "
                f"got {tuple(f.shape[:3])}"
            )
        if f.shape[3] < 1 or f.shape[4] < 1:
            raise ValueError(f"{name}[{level}]: expected H and W >= 1, got shape {tuple(f.shape)}")
    bs, N, C = levels[0].shape[:3]
    sizes = [f.shape[3] * f.shape[4] for f in levels]
    rows_per_camera = sum(sizes)
    # Per camera: level 0's pixels row-major, then level 1's, ...; each pixel a C-vector. (Sizes given in full:
    # with bs = 0 or C = 0 a -1 would be ambiguous.)
    feat = torch.cat([f.flatten(3).transpose(2, 3) for f in levels], dim=2).reshape(
        bs, N * rows_per_camera, C
    )
    level_start = [sum(sizes[:level]) for level in range(len(levels))]
    device = levels[0].device
    shapes = torch.tensor([[[f.shape[3], f.shape[4]] for f in levels]] * N, dtype=torch.int64, device=device)
    starts = torch.tensor(
        [[n * rows_per_camera + s for s in level_start] for n in range(N)], dtype=torch.int64, device=device
    ).reshape(N, len(levels))
    return [feat, shapes.reshape(N, len(levels), 2), starts]


def _unflatten(
    mc_ms_feat: torch.Tensor, spatial_shape: torch.Tensor, scale_start_index: torch.Tensor
) -> list[list[torch.Tensor]]:
    if not isinstance(mc_ms_feat, torch.Tensor) or mc_ms_feat.dim() != 3:
        raise ValueError("mc_ms_feat: expected a 3-D tensor (bs, rows, C)")
    layout = map_layout(spatial_shape, scale_start_index, mc_ms_feat.shape[1])
    bs, _, C = mc_ms_feat.shape
    groups: list[list[int]] = []  # consecutive cameras with equal sizes
    for n, maps in enumerate(layout):
        if groups and [m[:2] for m in layout[groups[-1][0]]] == [m[:2] for m in maps]:
            groups[-1].append(n)
        else:
            groups.append([n])
    out = []
    for cams in groups:
        levels = []
        for level, (H, W, _) in enumerate(layout[cams[0]]):
            starts = [layout[n][level].start for n in cams]
            maps = [mc_ms_feat[:, s : s + H * W] for s in starts]
            levels.append(torch.stack(maps, dim=1).unflatten(2, (H, W)).permute(0, 1, 4, 2, 3))
        out.append(levels)
    return out
