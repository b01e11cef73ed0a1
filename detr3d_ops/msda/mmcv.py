"""Drop-ins for mmcv's multi-scale deformable attention (mmcv, mmdet's Deformable DETR / DINO, BEVFormer).

    from detr3d_ops.msda import (
        MultiScaleDeformableAttnFunction,            # mmcv.ops.multi_scale_deform_attn
        multi_scale_deformable_attn_pytorch,         # mmcv.ops.multi_scale_deform_attn
        MultiScaleDeformableAttnFunction_fp32,       # BEVFormer's bevformer/modules/multi_scale_deformable_attn_function
        MultiScaleDeformableAttnFunction_fp16,
    )

have the signatures of the same names there and run the fused op (`multi_scale_deformable_attention`) on the CPU.
mmcv's `MultiScaleDeformableAttention` and BEVFormer's `MSDeformableAttention3D` / `TemporalSelfAttention` call
the Function only for CUDA tensors and `multi_scale_deformable_attn_pytorch` otherwise, so on a CPU the import of
`multi_scale_deformable_attn_pytorch` is the one to change. The semantics are the CUDA kernel's (see
`multi_scale_deformable_attention`: equal to mmcv's pure path except at NaN / inf locations and at NaN weights of
samples that do not count).
"""

from __future__ import annotations

import torch

from detr3d_ops.msda.op import multi_scale_deformable_attention

__all__ = [
    "MultiScaleDeformableAttnFunction",
    "MultiScaleDeformableAttnFunction_fp16",
    "MultiScaleDeformableAttnFunction_fp32",
    "multi_scale_deformable_attn_pytorch",
]


class MultiScaleDeformableAttnFunction:
    """mmcv's `MultiScaleDeformableAttnFunction.apply(...)`: the same arguments; sampling_locations and
    attention_weights are cast to value's dtype first, as mmcv does. `im2col_step` (how many batch elements the
    CUDA kernel processes at once) does not change the result and is ignored.

    Not an `autograd.Function` of its own: the op's gradients are registered with the op (one definition)."""

    @staticmethod
    def apply(
        value: torch.Tensor,
        value_spatial_shapes: torch.Tensor,
        value_level_start_index: torch.Tensor,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
        im2col_step: int | torch.Tensor = 64,
    ) -> torch.Tensor:
        if isinstance(value, torch.Tensor):
            sampling_locations = _type_as(sampling_locations, value)
            attention_weights = _type_as(attention_weights, value)
        return multi_scale_deformable_attention(
            value, value_spatial_shapes, value_level_start_index, sampling_locations, attention_weights
        )


class MultiScaleDeformableAttnFunction_fp16:  # noqa: N801  (BEVFormer's name)
    """BEVFormer's `MultiScaleDeformableAttnFunction_fp16.apply(...)`: the op on the inputs as given (float16 is
    computed in float32 and returned as float16); `im2col_step` is ignored."""

    @staticmethod
    def apply(
        value: torch.Tensor,
        value_spatial_shapes: torch.Tensor,
        value_level_start_index: torch.Tensor,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
        im2col_step: int | torch.Tensor = 64,
    ) -> torch.Tensor:
        return multi_scale_deformable_attention(
            value, value_spatial_shapes, value_level_start_index, sampling_locations, attention_weights
        )


class MultiScaleDeformableAttnFunction_fp32:  # noqa: N801  (BEVFormer's name)
    """BEVFormer's `MultiScaleDeformableAttnFunction_fp32.apply(...)`: float16 / bfloat16 inputs are cast to
    float32 (its `custom_fwd(cast_inputs=torch.float32)`), so the result is float32 for them; `im2col_step` is
    ignored."""

    @staticmethod
    def apply(
        value: torch.Tensor,
        value_spatial_shapes: torch.Tensor,
        value_level_start_index: torch.Tensor,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
        im2col_step: int | torch.Tensor = 64,
    ) -> torch.Tensor:
        value, sampling_locations, attention_weights = (
            t.float() if isinstance(t, torch.Tensor) and t.dtype in (torch.float16, torch.bfloat16) else t
            for t in (value, sampling_locations, attention_weights)
        )
        return multi_scale_deformable_attention(
            value, value_spatial_shapes, value_level_start_index, sampling_locations, attention_weights
        )


def multi_scale_deformable_attn_pytorch(
    value: torch.Tensor,
    value_spatial_shapes: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """mmcv's `multi_scale_deformable_attn_pytorch(...)` signature, computed by the op: value (bs, num_keys,
    num_heads, head_dim) holds the levels one after the other (num_keys = the sum of their H * W, as mmcv's
    `value.split` requires), value_spatial_shapes (num_levels, 2); returns (bs, num_queries, num_heads * head_dim)."""
    if not isinstance(value_spatial_shapes, torch.Tensor):
        raise TypeError(
            f"value_spatial_shapes: expected a torch.Tensor (num_levels, 2), got {type(value_spatial_shapes).__name__}"
        )
    shapes = value_spatial_shapes
    if shapes.dtype not in (torch.int32, torch.int64):
        raise TypeError(
            f"value_spatial_shapes: expected an integer tensor (int32 or int64), got {shapes.dtype}"
        )
    if shapes.dim() != 2 or shapes.shape[1] != 2:
        raise ValueError(f"value_spatial_shapes: expected shape (num_levels, 2), got {tuple(shapes.shape)}")
    sizes = shapes[:, 0] * shapes[:, 1]
    if isinstance(value, torch.Tensor) and value.dim() == 4 and int(sizes.sum()) != value.shape[1]:
        raise ValueError(
            f"value_spatial_shapes: the levels' H * W sum to {int(sizes.sum())}, expected value's num_keys = "
            f"{value.shape[1]} (the levels lie one after the other)"
        )
    level_start_index = torch.cumsum(sizes, 0) - sizes
    return multi_scale_deformable_attention(
        value, value_spatial_shapes, level_start_index, sampling_locations, attention_weights
    )


def _type_as(t: object, value: torch.Tensor) -> object:
    return t.type_as(value) if isinstance(t, torch.Tensor) and t.is_floating_point() else t
