"""Fake (meta) kernels and the autograd formula of the multi_scale_deformable_attention C++ ops (torch.compile,
autograd)."""

from __future__ import annotations

import torch

from detr3d_ops import _C  # noqa: F401  (loads the library that defines the ops)
from detr3d_ops.msda._args import check_msda_args

_backward = torch.ops.detr3d_ops.multi_scale_deformable_attention_backward.default


@torch.library.register_fake("detr3d_ops::multi_scale_deformable_attention")
def _msda_fake(value, spatial_shapes, level_start_index, sampling_locations, attention_weights):
    s = check_msda_args(value, spatial_shapes, level_start_index, sampling_locations, attention_weights)
    return value.new_empty((s.B, s.Q, s.M * s.D))


@torch.library.register_fake("detr3d_ops::multi_scale_deformable_attention_backward")
def _msda_backward_fake(
    grad_out, value, spatial_shapes, level_start_index, sampling_locations, attention_weights, output_mask
):
    check_msda_args(value, spatial_shapes, level_start_index, sampling_locations, attention_weights)

    def like(t: torch.Tensor, wanted: bool) -> torch.Tensor:  # the kernel's gradients are contiguous
        return grad_out.new_empty(t.shape) if wanted else grad_out.new_empty((0,))

    return (
        like(value, output_mask[0]),
        like(sampling_locations, output_mask[1]),
        like(attention_weights, output_mask[2]),
    )


def _setup_context(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _backward_formula(ctx, grad_out):
    value, spatial_shapes, level_start_index, sampling_locations, attention_weights = ctx.saved_tensors
    needs = ctx.needs_input_grad
    want = [bool(needs[0]), bool(needs[3]), bool(needs[4])]
    if not any(want):
        return None, None, None, None, None
    grad_value, grad_locations, grad_weights = _backward(
        grad_out.contiguous(),
        value,
        spatial_shapes,
        level_start_index,
        sampling_locations,
        attention_weights,
        want,
    )
    return (
        grad_value if want[0] else None,
        None,
        None,
        grad_locations if want[1] else None,
        grad_weights if want[2] else None,
    )


torch.library.register_autograd(
    "detr3d_ops::multi_scale_deformable_attention", _backward_formula, setup_context=_setup_context
)


def _no_double_backward(ctx, *grads):
    raise NotImplementedError(
        "detr3d_ops.multi_scale_deformable_attention: its gradients are not differentiable (double backward "
        "through the op is not supported)"
    )


# Without an autograd kernel, PyTorch's fallback would let a double backward silently skip the op: it raises.
torch.library.register_autograd("detr3d_ops::multi_scale_deformable_attention_backward", _no_double_backward)
