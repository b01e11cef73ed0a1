"""Fake (meta) kernels and autograd formulas of the C++ ops, so they work under torch.compile and autograd."""

from __future__ import annotations

import torch

from detr3d_ops import _C  # noqa: F401  (loads the library that defines the ops)
from detr3d_ops._validation import check_tensors

_forward = torch.ops.detr3d_ops.feature_sampling.default
_backward = torch.ops.detr3d_ops.feature_sampling_backward.default


@torch.library.register_fake("detr3d_ops::feature_sampling")
def _feature_sampling_fake(
    feats, reference_points, lidar2img, image_height, image_width, pc_range, weights, eps
):
    check_tensors(feats, reference_points, lidar2img, weights)
    B, Q, P, _ = reference_points.shape
    N, C = feats[0].shape[1], feats[0].shape[2]
    out = reference_points.new_empty((B, Q, C))
    mask = reference_points.new_empty((B, Q, N, P), dtype=torch.bool)
    return out, mask


@torch.library.register_fake("detr3d_ops::feature_sampling_backward")
def _feature_sampling_backward_fake(
    grad_out,
    feats,
    reference_points,
    lidar2img,
    image_height,
    image_width,
    pc_range,
    weights,
    eps,
    output_mask,
):
    check_tensors(feats, reference_points, lidar2img, weights)
    grad_feats = [torch.empty_like(f) for f in feats] if output_mask[0] else []

    def like(t, wanted):
        return torch.empty_like(t) if wanted and t is not None else grad_out.new_empty((0,))

    return (
        grad_feats,
        like(reference_points, output_mask[1]),
        like(lidar2img, output_mask[2]),
        like(weights, output_mask[3]),
    )


@torch.library.register_fake("detr3d_ops::feature_sampling_accumulate_grad")
def _feature_sampling_accumulate_grad_fake(
    grad_feats,
    grad_out,
    feats,
    reference_points,
    lidar2img,
    image_height,
    image_width,
    pc_range,
    weights,
    eps,
):
    check_tensors(feats, reference_points, lidar2img, weights)


def _setup_context(ctx, inputs, output):
    feats, reference_points, lidar2img, image_height, image_width, pc_range, weights, eps = inputs
    ctx.num_levels = len(feats)
    ctx.has_weights = weights is not None
    ctx.params = (image_height, image_width, pc_range, eps)
    ctx.save_for_backward(reference_points, lidar2img, *((weights,) if weights is not None else ()), *feats)


def _backward_formula(ctx, grad_out, _grad_mask):
    reference_points, lidar2img, *rest = ctx.saved_tensors
    weights = rest.pop(0) if ctx.has_weights else None
    feats = rest
    image_height, image_width, pc_range, eps = ctx.params
    needs = ctx.needs_input_grad
    want_feats = bool(needs[0]) if isinstance(needs[0], bool) else any(needs[0])
    want = [want_feats, bool(needs[1]), bool(needs[2]), bool(needs[6]) and weights is not None]
    if not any(want):
        return [None] * ctx.num_levels, None, None, None, None, None, None, None
    grad_feats, grad_points, grad_matrices, grad_weights = _backward(
        grad_out.contiguous(),
        feats,
        reference_points,
        lidar2img,
        image_height,
        image_width,
        pc_range,
        weights,
        eps,
        want,
    )
    return (
        list(grad_feats) if want[0] else [None] * ctx.num_levels,
        grad_points if want[1] else None,
        grad_matrices if want[2] else None,
        None,
        None,
        None,
        grad_weights if want[3] else None,
        None,
    )


torch.library.register_autograd(
    "detr3d_ops::feature_sampling", _backward_formula, setup_context=_setup_context
)
