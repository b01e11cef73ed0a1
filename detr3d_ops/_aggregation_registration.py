"""Fake (meta) kernels and the autograd formula of the deformable_aggregation C++ ops (torch.compile, autograd)."""

from __future__ import annotations

import torch

from detr3d_ops import _C  # noqa: F401  (loads the library that defines the ops)
from detr3d_ops._aggregation_args import check_aggregation_args

_backward = torch.ops.detr3d_ops.deformable_aggregation_backward.default


@torch.library.register_fake("detr3d_ops::deformable_aggregation")
def _deformable_aggregation_fake(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights):
    sizes = check_aggregation_args(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights)
    return mc_ms_feat.new_empty((sizes.B, sizes.A, sizes.C))


@torch.library.register_fake("detr3d_ops::deformable_aggregation_backward")
def _deformable_aggregation_backward_fake(
    grad_out, mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights, output_mask
):
    check_aggregation_args(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights)

    def like(t: torch.Tensor, wanted: bool) -> torch.Tensor:  # the kernel's gradients are contiguous
        return grad_out.new_empty(t.shape) if wanted else grad_out.new_empty((0,))

    return (
        like(mc_ms_feat, output_mask[0]),
        like(sampling_location, output_mask[1]),
        like(weights, output_mask[2]),
    )


def _setup_context(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _backward_formula(ctx, grad_out):
    mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights = ctx.saved_tensors
    needs = ctx.needs_input_grad
    want = [bool(needs[0]), bool(needs[3]), bool(needs[4])]
    if not any(want):
        return None, None, None, None, None
    grad_feat, grad_location, grad_weights = _backward(
        grad_out.contiguous(), mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights, want
    )
    return (
        grad_feat if want[0] else None,
        None,
        None,
        grad_location if want[1] else None,
        grad_weights if want[2] else None,
    )


torch.library.register_autograd(
    "detr3d_ops::deformable_aggregation", _backward_formula, setup_context=_setup_context
)
