"""Both ops skip torch.library's autograd layer when nothing is differentiated (detr3d_ops._dispatch.call_op).

The short route must give the same bits as the autograd route, and autograd must still see every call that
needs a gradient: grad mode on and any one input requiring grad.
"""

from __future__ import annotations

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch

import detr3d_ops

pytestmark = pytest.mark.usefixtures("one_thread")


def problem(layout: str) -> op.Problem:
    p = op.rig_problem(weights="6d", visible=0.5, dtype=torch.float32, C=16)
    return op.relayout(p, layout)


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
def test_without_gradients_the_result_has_no_graph_and_the_same_bits(layout):
    p = problem(layout)
    with torch.no_grad():
        out, mask = detr3d_ops.feature_sampling(**p.leaves().kwargs())
    with torch.inference_mode():
        out_inference, _ = detr3d_ops.feature_sampling(**p.kwargs())
    graph_out, graph_mask = detr3d_ops.feature_sampling(**p.leaves().kwargs())
    assert out.grad_fn is None and not out.requires_grad
    assert graph_out.grad_fn is not None
    assert torch.equal(out, graph_out.detach()) and torch.equal(out_inference, out)
    assert torch.equal(mask, graph_mask)


@pytest.mark.parametrize("which", ["feats", "reference_points", "lidar2img", "weights"])
def test_one_input_requiring_grad_is_enough_for_autograd(which):
    p = problem("channels_last")
    tensors = [t.detach().clone() for t in p.tensors()]
    names = ["feats"] * len(p.feats) + ["reference_points", "lidar2img", "weights"]
    leaf = names.index(which)
    tensors[leaf].requires_grad_(True)
    out, _ = detr3d_ops.feature_sampling(**p.with_tensors(tensors).kwargs())
    assert out.requires_grad
    (grad,) = torch.autograd.grad(out.sum(), [tensors[leaf]])
    assert grad.shape == tensors[leaf].shape and torch.isfinite(grad).all()
    assert grad.abs().sum() > 0


def aggregation_inputs() -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    maps = [torch.randn(1, 2, 8, h, w, generator=gen) for h, w in ((6, 10), (3, 5))]
    feat, shapes, starts = detr3d_ops.feature_maps_format(maps)
    locations = torch.rand(1, 5, 3, 2, 2, generator=gen) * 1.2 - 0.1  # some outside the image
    weights = torch.rand(1, 5, 3, 2, 2, 4, generator=gen)
    return [feat, shapes, starts, locations, weights]


def test_aggregation_without_gradients_has_no_graph_and_the_same_bits():
    feat, shapes, starts, locations, weights = aggregation_inputs()
    with torch.no_grad():
        out = detr3d_ops.deformable_aggregation(feat, shapes, starts, locations, weights)
    graph_out = detr3d_ops.deformable_aggregation(feat.requires_grad_(), shapes, starts, locations, weights)
    assert out.grad_fn is None and graph_out.grad_fn is not None
    assert torch.equal(out, graph_out.detach())


@pytest.mark.parametrize("which", [0, 3, 4])  # mc_ms_feat, sampling_location, weights
def test_aggregation_one_input_requiring_grad_is_enough_for_autograd(which):
    inputs = aggregation_inputs()
    inputs[which].requires_grad_(True)
    out = detr3d_ops.deformable_aggregation(*inputs)
    (grad,) = torch.autograd.grad(out.sum(), [inputs[which]])
    assert grad.shape == inputs[which].shape and grad.abs().sum() > 0
