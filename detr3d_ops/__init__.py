"""detr3d_ops: DETR3D's multi-view feature sampling as one fused PyTorch operator (CPU, with backward).

`feature_sampling` projects 3D reference points into every camera, masks projections behind or outside the
images, bilinearly samples every FPN level and averages or weight-sums the samples, in one C++ op with a
hand-written, deterministic backward. `reference.feature_sampling` is the plain grid_sample chain it replaces.
`deformable_aggregation` is Sparse4D's multi-camera, multi-level aggregation on the same machinery, and
`multi_scale_deformable_attention` Deformable DETR's / BEVFormer's (drop-ins for mmcv in `detr3d_ops.msda`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from detr3d_ops import (
    _C,
    _registration,  # noqa: F401  (registers fake kernels and autograd)
    reference,
)
from detr3d_ops._dispatch import call_op
from detr3d_ops._validation import SamplingArgs, autocast_to_float32, check_scalars, normalize
from detr3d_ops.deformable_aggregation import (
    DeformableAggregationFunction,
    deformable_aggregation,
    deformable_aggregation_function,
    feature_maps_format,
)
from detr3d_ops.msda import multi_scale_deformable_attention
from detr3d_ops.shared import SharedFeatures

__all__ = [
    "DeformableAggregationFunction",
    "SharedFeatures",
    "deformable_aggregation",
    "deformable_aggregation_function",
    "feature_maps_format",
    "feature_sampling",
    "multi_scale_deformable_attention",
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
    if _has_fused_kernels(_CPU) and not torch.compiler.is_compiling():
        result = _C.sample_plain(feats, reference_points, lidar2img, image_size, pc_range, weights, eps)
        if result is not None:  # a plain call with nothing to differentiate: done in C++ (python_module.cpp)
            return result
    if _plain_cpu_call(feats, reference_points, lidar2img, weights):
        height, width, pc_range, eps = check_scalars(image_size, pc_range, eps)
        return _fused(feats, reference_points, lidar2img, height, width, pc_range, weights, eps)
    shared = feats if isinstance(feats, SharedFeatures) else None
    levels = shared.inputs if shared is not None else feats
    if shared is None and isinstance(levels, list | tuple):
        levels = autocast_to_float32(levels)
    reference_points, lidar2img, weights = autocast_to_float32([reference_points, lidar2img, weights])
    args = normalize(levels, reference_points, lidar2img, image_size, pc_range, weights, eps)
    return _implementation(args, shared)(args)


def _plain_cpu_call(feats: object, reference_points: object, lidar2img: object, weights: object) -> bool:
    """A list of CPU tensors and CPU tensors, outside CPU autocast, where the op has kernels: the call the op
    takes as it is, its own checks then covering the tensors. (`_C.sample_plain` has taken such calls already
    unless autograd must record them, a mode or tracer is active or a scalar is not a plain number.)
    Everything else (SharedFeatures, autocast, other devices, arguments of the wrong type) goes through
    `normalize`'s checks first."""
    return (
        isinstance(feats, list | tuple)
        and len(feats) > 0
        and all(isinstance(f, torch.Tensor) and f.is_cpu for f in feats)
        and isinstance(reference_points, torch.Tensor)
        and reference_points.is_cpu
        and isinstance(lidar2img, torch.Tensor)
        and lidar2img.is_cpu
        and (weights is None or (isinstance(weights, torch.Tensor) and weights.is_cpu))
        and not torch.is_autocast_enabled("cpu")
        and _has_fused_kernels(_CPU)
    )


_CPU = torch.device("cpu")


_Sampler = Callable[[SamplingArgs], tuple[torch.Tensor, torch.Tensor]]


def _implementation(args: SamplingArgs, shared: SharedFeatures | None) -> _Sampler:
    """What samples `args`: the fused op where it has kernels (through `shared`'s one gradient buffer when
    given), else the reference chain with plain autograd (through `shared`'s own tensors, in `args.feats`)."""
    if not _has_fused_kernels(args.feats[0].device):
        return reference._sample
    if shared is not None:
        return shared.sample
    return _fused_canonical


def _fused_canonical(args: SamplingArgs) -> tuple[torch.Tensor, torch.Tensor]:
    return _fused(*args.op_args())


def _has_fused_kernels(device: torch.device) -> bool:
    """The fused op has CPU kernels only; tensors on any other device (CUDA, ...) take the reference chain."""
    return device.type == "cpu"


def _fused(
    feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_height: float,
    image_width: float,
    pc_range: Sequence[float] | None,
    weights: torch.Tensor | None,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    return call_op(
        torch.ops.detr3d_ops.feature_sampling.default,
        (*feats, reference_points, lidar2img, weights),
        list(feats),
        reference_points,
        lidar2img,
        image_height,
        image_width,
        pc_range,
        weights,
        eps,
    )
