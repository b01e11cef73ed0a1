"""The mmcv / BEVFormer drop-ins of detr3d_ops.msda: mmcv's signatures and dtype handling, computed by the op.

The oracle is mmcv's pure path (`detr3d_ops.msda.reference.pytorch_path`, written from
`multi_scale_deformable_attn_pytorch`), on finite locations where the CUDA kernel's semantics equal it.
"""

from __future__ import annotations

import pytest
import torch
from test_msda import KINDS, assert_close, grad_out_like, leaf, make_problem

from detr3d_ops.msda import (
    MultiScaleDeformableAttnFunction,
    MultiScaleDeformableAttnFunction_fp16,
    MultiScaleDeformableAttnFunction_fp32,
    multi_scale_deformable_attention,
    multi_scale_deformable_attn_pytorch,
    reference,
)

F32, F64 = torch.float32, torch.float64


def _with_grads(fn, value, loc, w, grad_out):
    value, loc, w = leaf(value), leaf(loc), leaf(w)
    out = fn(value, loc, w)
    return [out.detach(), *torch.autograd.grad(out, (value, loc, w), grad_out)]


@pytest.mark.parametrize("dtype", [F32, F64])
def test_pytorch_function_drop_in_equals_mmcv_pure_path(dtype):
    value, shapes, _, loc, w = make_problem(dtype, seed=30, margin=0.4)
    grad_out = grad_out_like(value, loc)
    actual = _with_grads(
        lambda v, x, a: multi_scale_deformable_attn_pytorch(v, shapes, x, a), value, loc, w, grad_out
    )
    expected = _with_grads(lambda v, x, a: reference.pytorch_path(v, shapes, x, a), value, loc, w, grad_out)
    for kind, a, e in zip(KINDS, actual, expected, strict=True):
        assert_close(kind, a, e)


def test_pytorch_function_drop_in_refuses_levels_not_covering_value():
    """mmcv's `value.split` needs the levels' H * W to sum to num_keys; the drop-in says so by name."""
    value, shapes, _, loc, w = make_problem(F64, seed=31)
    with pytest.raises(ValueError, match="value_spatial_shapes"):
        multi_scale_deformable_attn_pytorch(value[:, 1:], shapes, loc, w)
    with pytest.raises(TypeError, match="value_spatial_shapes"):
        multi_scale_deformable_attn_pytorch(value, shapes.float(), loc, w)
    with pytest.raises(ValueError, match="value_spatial_shapes"):
        multi_scale_deformable_attn_pytorch(value, shapes.flatten(), loc, w)
    with pytest.raises(TypeError, match="value_spatial_shapes"):
        multi_scale_deformable_attn_pytorch(value, [[6, 9]], loc, w)


@pytest.mark.parametrize(
    "function", [MultiScaleDeformableAttnFunction, MultiScaleDeformableAttnFunction_fp16]
)
def test_function_apply_is_the_op(function):
    value, shapes, starts, loc, w = make_problem(F32, seed=32, edges=True)
    expected = multi_scale_deformable_attention(value, shapes, starts, loc, w)
    for step in (64, torch.tensor(1)):  # im2col_step does not change the result
        assert torch.equal(function.apply(value, shapes, starts, loc, w, step), expected)


def test_function_casts_locations_and_weights_to_value_dtype():
    """mmcv's Function: `sampling_locations.type_as(value)` (amp gives float32 locations with a float16 value)."""
    value, shapes, starts, loc, w = make_problem(F64, seed=33)
    expected = multi_scale_deformable_attention(
        value, shapes, starts, loc.float().double(), w.float().double()
    )
    out = MultiScaleDeformableAttnFunction.apply(value, shapes, starts, loc.float(), w.float(), 64)
    assert out.dtype == F64 and torch.equal(out, expected)
    half = MultiScaleDeformableAttnFunction.apply(value.half(), shapes, starts, loc.float(), w.float(), 64)
    assert half.dtype == torch.float16


def test_bevformer_fp32_function_returns_float32_for_half_inputs():
    value, shapes, starts, loc, w = make_problem(F32, seed=34)
    half = [t.half() for t in (value, loc, w)]
    out32 = MultiScaleDeformableAttnFunction_fp32.apply(half[0], shapes, starts, half[1], half[2], 64)
    assert out32.dtype == F32
    expected = multi_scale_deformable_attention(
        half[0].float(), shapes, starts, half[1].float(), half[2].float()
    )
    assert torch.equal(out32, expected)
    out16 = MultiScaleDeformableAttnFunction_fp16.apply(half[0], shapes, starts, half[1], half[2], 64)
    assert out16.dtype == torch.float16 and torch.equal(out16, expected.half())


def test_function_gradients_flow_like_mmcv():
    """Gradients for value, sampling_locations and attention_weights, none for the integer tensors (mmcv returns
    None for them): the same as the op's."""
    value, shapes, starts, loc, w = make_problem(F64, seed=35)
    grad_out = grad_out_like(value, loc)
    actual = _with_grads(
        lambda v, x, a: MultiScaleDeformableAttnFunction.apply(v, shapes, starts, x, a, 64),
        value,
        loc,
        w,
        grad_out,
    )
    expected = _with_grads(
        lambda v, x, a: multi_scale_deformable_attention(v, shapes, starts, x, a), value, loc, w, grad_out
    )
    for a, e in zip(actual, expected, strict=True):
        assert torch.equal(a, e)
