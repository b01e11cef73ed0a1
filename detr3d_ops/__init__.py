"""detr3d_ops: DETR3D's multi-view feature sampling as one fused PyTorch operator (CPU, with backward).

`feature_sampling` projects 3D reference points into every camera, masks projections behind or outside the
images, bilinearly samples every FPN level and averages or weight-sums the samples, in one C++ op with a
hand-written, deterministic backward. `reference.feature_sampling` is the plain grid_sample chain it replaces.
`deformable_aggregation` is Sparse4D's multi-camera, multi-level aggregation on the same machinery.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from detr3d_ops import (
    _registration,  # noqa: F401  (registers fake kernels and autograd)
    reference,
)
from detr3d_ops._dispatch import call_op
from detr3d_ops._validation import SamplingArgs, autocast_to_float32, normalize
from detr3d_ops.deformable_aggregation import (
    DeformableAggregationFunction,
    deformable_aggregation,
    deformable_aggregation_function,
    feature_maps_format,
)
from detr3d_ops.shared import SharedFeatures

__all__ = [
    "DeformableAggregationFunction",
    "SharedFeatures",
    "deformable_aggregation",
    "deformable_aggregation_function",
    "feature_maps_format",
    "feature_sampling",
    "reference",
]


def feature_sampling(
    feats: Sequence[torch.Tensor] | SharedFeatures,
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_size: Sequence[float],
    pc_range: Sequence[float] | None = None,
    weights: torch.Tensor | None = None,
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample multi-view, multi-level image features at the projections of 3D reference points.

    Args:
        feats: L feature levels, each (B, N, C, H_l, W_l) covering the whole (padded) image, or the same
            wrapped in `SharedFeatures` when several calls sample them (one shared feature-gradient buffer).
        reference_points: (B, Q, 3) or (B, Q, P, 3); metric lidar-frame points, or in [0, 1] with pc_range.
        lidar2img: (B, N, 4, 4) lidar-to-pixel projection matrices.
        image_size: (H_img, W_img) in pixels, the image the feature maps cover.
        pc_range: None, or (x_min, y_min, z_min, x_max, y_max, z_max) to denormalise the points.
        weights: None for the masked average over visible (camera, point, level) samples (the paper's eq. 4),
            or (B, Q, N, P, L) / (B, Q, N, P, L, G) weights (channel c uses group c // (C // G)).
        eps: depth below which a projection counts as behind the camera.

    Returns:
        out (B, Q, C) and mask (B, Q, N, P) bool (True where the projection is valid).

    Computes in float32 or float64 (all tensors of one dtype). Under autocast (mixed precision), bfloat16
    and float16 inputs are computed in float32 and the outputs are float32 (autocast's float32 policy).
    """
    shared = feats if isinstance(feats, SharedFeatures) else None
    levels = shared.inputs if shared is not None else feats
    if shared is None and isinstance(levels, list | tuple):
        levels = autocast_to_float32(levels)
    reference_points, lidar2img, weights = autocast_to_float32([reference_points, lidar2img, weights])
    args = normalize(levels, reference_points, lidar2img, image_size, pc_range, weights, eps)
    return _implementation(args, shared)(args)


_Sampler = Callable[[SamplingArgs], tuple[torch.Tensor, torch.Tensor]]


def _implementation(args: SamplingArgs, shared: SharedFeatures | None) -> _Sampler:
    """What samples `args`: the fused op where it has kernels (through `shared`'s one gradient buffer when
    given), else the reference chain with plain autograd (through `shared`'s own tensors, in `args.feats`)."""
    if not _has_fused_kernels(args.feats[0].device):
        return reference._sample
    if shared is not None:
        return shared.sample
    return _fused


def _has_fused_kernels(device: torch.device) -> bool:
    """The fused op has CPU kernels only; tensors on any other device (CUDA, ...) take the reference chain."""
    return device.type == "cpu"


def _fused(args: SamplingArgs) -> tuple[torch.Tensor, torch.Tensor]:
    differentiable = (*args.feats, args.reference_points, args.lidar2img, args.weights)
    return call_op(torch.ops.detr3d_ops.feature_sampling, differentiable, *args.op_args())
