"""The custom ops' ONNX forms against the ops: feature_sampling's decomposition (with points behind the camera,
outside every image, NaN in lidar2img and in the points), deformable_aggregation's (eagerly), DCNv2 as DeformConv (the
offset order), and the 4x4 inverse the proposals need. Each graph runs in onnxruntime and OpenVINO (CPU)."""

from __future__ import annotations

import math

import pytest
import torch
from onnx_checks import RUNTIMES, assert_close, export_module, run

import detr3d_ops
from detr3d.models.dcn import ModulatedDeformConv2dPack, modulated_deform_conv2d, onnx_translations
from detr3d.models.proposals import inverse_4x4
from detr3d_ops.onnx import deformable_aggregation_decomposition

pytestmark = pytest.mark.filterwarnings("ignore")


def _pinhole(yaw: float, image: tuple[int, int], focal: float = 40.0) -> torch.Tensor:
    """4x4 lidar2img of a camera at the origin looking along (cos yaw, sin yaw, 0)."""
    c, s = math.cos(yaw), math.sin(yaw)
    # camera axes: x right = (s, -c, 0), y down = (0, 0, -1), z forward = (c, s, 0)
    to_cam = torch.tensor([[s, -c, 0, 0], [0, 0, -1, 0], [c, s, 0, 0], [0, 0, 0, 1.0]])
    k = torch.eye(4)
    k[0, 0] = k[1, 1] = focal
    k[0, 2], k[1, 2] = image[1] / 2, image[0] / 2
    return k @ to_cam


class _Sampling(torch.nn.Module):
    def __init__(self, image_size, pc_range, weighted: bool) -> None:
        super().__init__()
        self.image_size, self.pc_range, self.weighted = image_size, pc_range, weighted

    def forward(self, f0, f1, points, lidar2img, weights):
        return detr3d_ops.feature_sampling(
            [f0, f1],
            points,
            lidar2img,
            self.image_size,
            pc_range=self.pc_range,
            weights=weights if self.weighted else None,
        )


def _sampling_problem(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    image = (32, 48)
    B, N, C, Q, P, L = 2, 3, 8, 40, 2, 2
    feats = [torch.randn(B, N, C, 8, 12, generator=gen), torch.randn(B, N, C, 4, 6, generator=gen)]
    points = torch.rand(B, Q, P, 3, generator=gen)  # in [0, 1] of pc_range
    points[:, :5] = torch.tensor([0.5, 0.5, 0.5])  # the lidar origin: behind / on every camera plane
    points[0, 5:8, :, 2] = 5.0  # far above the range: outside every image
    points[1, 8, 0, 0] = float("nan")
    matrices = torch.stack([_pinhole(2 * math.pi * n / N, image) for n in range(N)])
    lidar2img = matrices.expand(B, N, 4, 4).clone()
    lidar2img[1, 2, 0, 1] = float("nan")  # one camera's matrix unusable in sample 1
    weights = torch.rand(B, Q, N, P, L, 2, generator=gen)
    return feats, points, lidar2img, weights, image


@pytest.mark.slow  # ~4 s: an export
@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("runtime", RUNTIMES)
def test_feature_sampling_graph_equals_the_op(tmp_path, runtime, weighted):
    feats, points, lidar2img, weights, image = _sampling_problem()
    pc_range = (-10.0, -10.0, -2.0, 10.0, 10.0, 2.0)
    module = _Sampling(image, pc_range, weighted)
    args = (*feats, points, lidar2img, weights)
    expected_out, expected_mask = module(*args)
    # the problem has every case: valid, behind, outside, NaN point, NaN matrix
    assert expected_mask.any() and not expected_mask.all()
    assert not expected_mask[1, :, 2].any() and not expected_mask[1, 8, :, 0].any()
    path = tmp_path / "sampling.onnx"
    names = ("f0", "f1", "points", "lidar2img", "weights")
    export_module(module, args, path, names, ("out", "mask"))
    got = run(path, runtime, {n: a.numpy() for n, a in zip(names, args, strict=True)})
    assert_close("out", got["out"], expected_out)
    assert_close("mask", got["mask"], expected_mask)
    assert (got["out"][:, :5] == 0).all()  # nothing valid: exactly zero, as the op


def test_deformable_aggregation_decomposition_equals_the_op():
    """The decomposition the exporter applies, run eagerly against the fused op (exported models that call the
    op: test_aggregation_export.py)."""
    gen = torch.Generator().manual_seed(1)
    shapes = torch.tensor([[[6, 8], [3, 4]], [[6, 8], [3, 4]]])
    starts = torch.tensor([[0, 48], [60, 108]])
    rows = 120
    B, C, A, P, N, L, G = 2, 8, 12, 3, 2, 2, 2
    feat = torch.randn(B, rows, C, generator=gen)
    locations = torch.rand(B, A, P, N, 2, generator=gen) * 1.4 - 0.2  # some outside the unit square
    locations[0, 0, 0, 0, 0] = float("nan")
    weights = torch.rand(B, A, P, N, L, G, generator=gen)
    expected = detr3d_ops.deformable_aggregation(feat, shapes, starts, locations, weights)
    got = deformable_aggregation_decomposition(feat, shapes, starts, locations, weights)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def _dcn(seed: int = 2) -> ModulatedDeformConv2dPack:
    torch.manual_seed(seed)
    layer = ModulatedDeformConv2dPack(8, 6, 3, stride=1, padding=1, deform_groups=2).eval()
    with torch.no_grad():  # offsets of a few pixels, different in y and x, and masks away from 0.5
        layer.conv_offset.weight.normal_(0.0, 0.3)
        layer.conv_offset.bias.normal_(0.0, 1.0)
    return layer


@pytest.mark.slow  # ~4 s: an export
@pytest.mark.parametrize("runtime", RUNTIMES)
def test_dcn_is_one_deformconv_with_mmcv_offset_order(tmp_path, runtime):
    onnx = pytest.importorskip("onnx")
    layer = _dcn()
    x = torch.randn(1, 8, 9, 11, generator=torch.Generator().manual_seed(3))
    path = tmp_path / "dcn.onnx"
    export_module(layer, (x,), path, ("x",), ("y",), onnx_translations())
    assert [n.op_type for n in onnx.load(str(path)).graph.node].count("DeformConv") == 1
    got = run(path, runtime, {"x": x.numpy()})["y"]
    with torch.no_grad():
        expected = layer(x)
        offset, mask = layer.offsets_and_mask(x)
        # (dy, dx) read as (dx, dy): what a wrong mapping computes; it must be far from the graph's answer
        swapped = offset.view(1, 2, 9, 2, 9, 11).flip(3).reshape(offset.shape)
        wrong = modulated_deform_conv2d(x, swapped, mask, layer.weight, None, 1, 1, 1, 2)
    assert_close("y", got, expected)
    assert float((torch.from_numpy(got) - wrong).abs().max()) > 1e-2 * float(expected.abs().max())


def test_inverse_4x4_equals_linalg_inv():
    gen = torch.Generator().manual_seed(4)
    matrices = torch.randn(5, 3, 4, 4, dtype=torch.float64, generator=gen) + 3 * torch.eye(
        4, dtype=torch.float64
    )
    torch.testing.assert_close(inverse_4x4(matrices), torch.linalg.inv(matrices), rtol=1e-10, atol=1e-12)
