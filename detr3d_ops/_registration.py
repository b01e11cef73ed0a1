"""Fake (meta) kernels and autograd formulas of the C++ ops, so they work under torch.compile and autograd."""

from __future__ import annotations

import torch

from detr3d_ops import _C  # noqa: F401  (loads the library that defines the ops)
from detr3d_ops._validation import OpArgs, check_tensors, points_per_query

_forward = torch.ops.detr3d_ops.feature_sampling.default
_backward = torch.ops.detr3d_ops.feature_sampling_backward.default


def _check(args: OpArgs) -> None:
    check_tensors(args.feats, args.reference_points, args.lidar2img, args.weights)


@torch.library.register_fake("detr3d_ops::feature_sampling")
def _feature_sampling_fake(*inputs):
    args = OpArgs(*inputs)
    _check(args)
    B, Q = args.reference_points.shape[:2]
    P = points_per_query(args.reference_points)
    N, C = args.feats[0].shape[1], args.feats[0].shape[2]
    out = args.reference_points.new_empty((B, Q, C))
    mask = args.reference_points.new_empty((B, Q, N, P), dtype=torch.bool)
    return out, mask


@torch.library.register_fake("detr3d_ops::feature_sampling_backward")
def _feature_sampling_backward_fake(grad_out, *inputs):
    *op_inputs, output_mask = inputs
    args = OpArgs(*op_inputs)
    _check(args)
    grad_feats = [torch.empty_like(f) for f in args.feats] if output_mask[0] else []

    def like(t, wanted):
        return torch.empty_like(t) if wanted and t is not None else grad_out.new_empty((0,))

    return (
        grad_feats,
        like(args.reference_points, output_mask[1]),
        like(args.lidar2img, output_mask[2]),
        like(args.weights, output_mask[3]),
    )


@torch.library.register_fake("detr3d_ops::feature_sampling_accumulate_grad")
def _feature_sampling_accumulate_grad_fake(grad_feats, grad_out, *inputs):
    args = OpArgs(*inputs)
    _check(args)
    # The buffers decide the dispatch too: a meta buffer next to CPU inputs lands here, not in the C++ checks.
    if len(grad_feats) != len(args.feats):
        raise ValueError(
            f"grad_feats: expected {len(args.feats)} tensors (one per level), got {len(grad_feats)}"
        )
    for level, (g, f) in enumerate(zip(grad_feats, args.feats, strict=True)):
        name = f"grad_feats[{level}]"
        if g.dtype != f.dtype:
            raise TypeError(f"{name}: expected dtype {f.dtype} like feats[{level}], got {g.dtype}")
        if g.device != f.device:
            raise ValueError(f"{name}: expected device {f.device} like feats[{level}], got {g.device}")
        if g.shape != f.shape:
            raise ValueError(
                f"{name}: expected the shape {tuple(f.shape)} of feats[{level}], got {tuple(g.shape)}"
            )


def _setup_context(ctx, inputs, output):
    args = OpArgs(*inputs)
    ctx.num_levels = len(args.feats)
    ctx.has_weights = args.weights is not None
    ctx.scalars = args.scalars()
    weights = (args.weights,) if args.weights is not None else ()
    ctx.save_for_backward(args.reference_points, args.lidar2img, *weights, *args.feats)


def _backward_formula(ctx, grad_out, _grad_mask):
    reference_points, lidar2img, *rest = ctx.saved_tensors
    weights = rest.pop(0) if ctx.has_weights else None
    args = ctx.scalars.with_tensors(rest, reference_points, lidar2img, weights)
    needs = OpArgs(*ctx.needs_input_grad)
    want_feats = bool(needs.feats) if isinstance(needs.feats, bool) else any(needs.feats)
    want = [
        want_feats,
        bool(needs.reference_points),
        bool(needs.lidar2img),
        bool(needs.weights) and ctx.has_weights,
    ]
    no_feats = [None] * ctx.num_levels
    if not any(want):
        return tuple(OpArgs(no_feats, None, None, None, None, None, None, None))
    grad_feats, grad_points, grad_matrices, grad_weights = _backward(grad_out.contiguous(), *args, want)
    return tuple(
        OpArgs(
            feats=list(grad_feats) if want[0] else no_feats,
            reference_points=grad_points if want[1] else None,
            lidar2img=grad_matrices if want[2] else None,
            image_height=None,
            image_width=None,
            pc_range=None,
            weights=grad_weights if want[3] else None,
            eps=None,
        )
    )


torch.library.register_autograd(
    "detr3d_ops::feature_sampling", _backward_formula, setup_context=_setup_context
)


def _no_double_backward(ctx, *grads):
    raise NotImplementedError(
        "detr3d_ops.feature_sampling: its gradients are not differentiable (double backward through the op, "
        "e.g. torch.autograd.grad(..., create_graph=True) followed by a backward of those gradients, is not "
        "supported)"
    )


# Without an autograd kernel, PyTorch's fallback would let a double backward silently skip the op (its
# contribution would be missing from the second-order gradients): it raises instead.
torch.library.register_autograd("detr3d_ops::feature_sampling_backward", _no_double_backward)
