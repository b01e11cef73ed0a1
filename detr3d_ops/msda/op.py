"""`multi_scale_deformable_attention`: the fused CPU op's public function (the pure-PyTorch path elsewhere)."""

from __future__ import annotations

import torch

from detr3d_ops._dispatch import call_op
from detr3d_ops._flat_maps import as_float32_if_low_precision
from detr3d_ops.msda import (
    _registration,  # noqa: F401  (registers fake kernels and autograd)
    reference,
)
from detr3d_ops.msda._args import check_msda_args

__all__ = ["multi_scale_deformable_attention"]


def multi_scale_deformable_attention(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    level_start_index: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Multi-scale deformable attention (Deformable DETR, eq. 3): per query and head, the attention-weighted sum
    of bilinear samples of every level.

    Args:
        value: (bs, num_keys, num_heads, head_dim): every level's keys flattened row-major (y, x), the levels
            placed along dim 1 by `level_start_index`.
        spatial_shapes: (num_levels, 2) int32/int64: (H, W) of every level.
        level_start_index: (num_levels,) int32/int64: the key at which each level starts.
        sampling_locations: (bs, num_queries, num_heads, num_levels, num_points, 2): (x, y) in [0, 1] of the level.
        attention_weights: (bs, num_queries, num_heads, num_levels, num_points).

    Returns:
        (bs, num_queries, num_heads * head_dim), in value's dtype.

    The semantics are those of the CUDA kernel of Deformable DETR / mmcv: a sample is taken at pixel
    (w, h) = (x W - 0.5, y H - 0.5), counts only when -1 < h < H and -1 < w < W, and its corners outside the map
    read 0; this is `grid_sample(bilinear, zeros, align_corners=False)` at 2 * location - 1. The pure-PyTorch
    path (`detr3d_ops.msda.reference.pytorch_path`, mmcv's `multi_scale_deformable_attn_pytorch`) differs only
    at non-finite input: a NaN or infinite location makes its query's output NaN there and contributes nothing
    here, and a NaN attention weight of a sample that does not count is NaN there and ignored here.

    Computes in float32 or float64; float16 / bfloat16 inputs are computed in float32 and the result is cast
    back to value's dtype. Gradients reach value, sampling_locations and attention_weights, computed without
    atomics (bit-identical for any thread count). Off the CPU it runs `reference.kernel_rule_path` (plain
    PyTorch, the same semantics).
    """
    out_dtype = value.dtype if isinstance(value, torch.Tensor) else None
    value, sampling_locations, attention_weights = (
        as_float32_if_low_precision(t) for t in (value, sampling_locations, attention_weights)
    )
    check_msda_args(value, spatial_shapes, level_start_index, sampling_locations, attention_weights)
    if value.device.type != "cpu":
        out = reference.kernel_rule_path(
            value, spatial_shapes, level_start_index, sampling_locations, attention_weights
        )
    else:
        out = call_op(
            torch.ops.detr3d_ops.multi_scale_deformable_attention.default,
            (value, sampling_locations, attention_weights),
            value,
            spatial_shapes,
            level_start_index,
            sampling_locations,
            attention_weights,
        )
    return out if out.dtype == out_dtype else out.to(out_dtype)
