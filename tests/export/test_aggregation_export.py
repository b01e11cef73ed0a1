"""A user's Sparse4D-style model calling `deformable_aggregation`, exported: torch.export (the op one node, .pt2
saved and reloaded) and ONNX through the project's path (export -> the ops' decompositions -> the dynamo
exporter), run in onnxruntime and OpenVINO against eager PyTorch (the op's kernel).

The module follows Sparse4D's DeformableFeatureAggregation (projects/mmdet3d_plugin/models/blocks.py, v3): key
points around each anchor, projected into every camera (`project_points`: homogeneous matmul, depth clamped
at 1e-5, divided by image_wh), weights from a linear layer softmaxed over cameras x levels x points per group,
the op on the flattened maps, then the output projection. The map layout reaches the op the three ways a model
has it: computed in forward from the levels' shapes as Sparse4D's `feature_maps_format` does (torch.tensor,
then a cumulative sum), from this project's `feature_maps_format`, or kept as buffers."""

from __future__ import annotations

import math

import pytest
import sparse4d_reference as s4d  # tests/ is on sys.path
import torch
from onnx_checks import RUNTIMES, assert_close, export_module, run
from test_ops_onnx import _pinhole

import detr3d_ops
from detr3d_ops.deformable_aggregation import deformable_aggregation, feature_maps_format
from detr3d_ops.onnx import deformable_aggregation_decomposition

pytestmark = pytest.mark.filterwarnings("ignore")

IMAGE = (32, 48)  # (H, W) pixels
LEVELS = ((8, 12), (4, 6))  # strides 4 and 8
B, N, C, A, P, G = 2, 3, 16, 24, 4, 4
LAYOUTS = ("sparse4d_forward", "feature_maps_format", "buffers")
NAMES_IN = ("f0", "f1", "instance_feature", "anchor", "projection_mat", "image_wh")


class Sparse4DAggregation(torch.nn.Module):
    """DeformableFeatureAggregation's forward with the op, at a fixed camera count and levels."""

    def __init__(self, layout: str) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.layout = layout
        L = len(LEVELS)
        self.fix_offsets = torch.nn.Parameter(torch.randn(P - 1, 3) * 2.0)  # plus the anchor centre itself
        self.learnable_fc = torch.nn.Linear(C, 3)  # one learned key point
        self.weights_fc = torch.nn.Linear(C, N * L * P * G)
        self.output_proj = torch.nn.Linear(C, C)
        with torch.no_grad():
            self.weights_fc.weight.mul_(10.0)  # weights far from uniform
        shapes, starts = s4d.sparse4d_feature_maps_format([torch.zeros(1, N, 1, h, w) for h, w in LEVELS])[1:]
        self.register_buffer("spatial_shape", shapes)
        self.register_buffer("scale_start_index", starts.to(torch.int32))  # int32 as some users keep it

    def key_points(self, anchor: torch.Tensor, instance_feature: torch.Tensor) -> torch.Tensor:
        fixed = anchor[:, :, None] + self.fix_offsets
        learned = anchor[:, :, None] + self.learnable_fc(instance_feature)[:, :, None]
        return torch.cat([anchor[:, :, None], fixed[:, :, : P - 2], learned], dim=2)  # (B, A, P, 3)

    def forward(self, f0, f1, instance_feature, anchor, projection_mat, image_wh):
        levels = [f0, f1]
        if self.layout == "sparse4d_forward":
            feat, shapes, starts = s4d.sparse4d_feature_maps_format(levels)
        elif self.layout == "feature_maps_format":
            feat, shapes, starts = feature_maps_format(levels)
        else:
            feat = feature_maps_format(levels)[0]
            shapes, starts = self.spatial_shape, self.scale_start_index
        points = self.key_points(anchor, instance_feature)
        # project_points: (B, N, A, P, 2), then the op's (B, A, P, N, 2)
        homogeneous = torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)
        projected = torch.matmul(projection_mat[:, :, None, None], homogeneous[:, None, ..., None])[..., 0]
        points_2d = projected[..., :2] / torch.clamp(projected[..., 2:3], min=1e-5)
        points_2d = points_2d / image_wh[:, :, None, None]
        location = points_2d.permute(0, 2, 3, 1, 4)
        # _get_weights: softmax over cameras x levels x points per group, then the op's layout
        weights = self.weights_fc(instance_feature).reshape(B, A, -1, G).softmax(dim=-2)
        weights = weights.reshape(B, A, N, len(LEVELS), P, G).permute(0, 1, 4, 2, 3, 5)
        features = deformable_aggregation(feat, shapes, starts, location.contiguous(), weights.contiguous())
        return self.output_proj(features), location


def _inputs(seed: int = 1) -> tuple[torch.Tensor, ...]:
    """Six-ish cameras around the origin; anchors at the origin (behind / on every camera plane), high above
    (outside every image), and around; a NaN in one camera's matrix of sample 1."""
    gen = torch.Generator().manual_seed(seed)
    levels = [torch.randn(B, N, C, h, w, generator=gen) for h, w in LEVELS]
    instance_feature = torch.randn(B, A, C, generator=gen)
    extent = torch.tensor([20.0, 20.0, 1.0])
    anchor = (torch.rand(B, A, 3, generator=gen) * 2 - 1) * extent
    anchor[:, :3] = 0.0  # the cameras' centre
    anchor[0, 3:6, 2] = 500.0  # far above: outside every image
    matrices = torch.stack([_pinhole(2 * math.pi * n / N, IMAGE) for n in range(N)])
    projection_mat = matrices.expand(B, N, 4, 4).clone()
    projection_mat[1, 2, 0, 1] = float("nan")
    image_wh = torch.tensor([float(IMAGE[1]), float(IMAGE[0])]).expand(B, N, 2).contiguous()
    return (*levels, instance_feature, anchor, projection_mat, image_wh)


def _check_cases(location: torch.Tensor) -> None:
    """The inputs reach every case: inside, outside, behind the camera (depth clamped), NaN."""
    x, y = location[..., 0], location[..., 1]
    inside = (x > 0) & (x < 1) & (y > 0) & (y < 1)
    assert inside.any() and not inside.all()
    assert not inside[0, 3:6].any()  # the anchors high above
    assert torch.isnan(location[1, :, :, 2, 0]).all()  # the NaN camera (its x row)
    assert (x.abs() > 1e3).any()  # depths clamped at 1e-5: behind or on the camera plane


def _call_targets(program: torch.export.ExportedProgram) -> list[str]:
    return [str(n.target) for n in program.graph.nodes if n.op == "call_function"]


@pytest.mark.slow  # ~5 s: an export and a save / load
@pytest.mark.parametrize("layout", LAYOUTS)
def test_exported_program_has_the_op_saves_reloads_and_equals_eager(tmp_path, layout):
    module = Sparse4DAggregation(layout).eval()
    args = _inputs()
    with torch.no_grad():
        expected, location = module(*args)
        _check_cases(location)
        program = torch.export.export(module, args, strict=False)
        assert _call_targets(program).count("detr3d_ops.deformable_aggregation.default") == 1
        torch.export.save(program, tmp_path / "model.pt2")
        got = torch.export.load(tmp_path / "model.pt2").module()(*args)
    torch.testing.assert_close(got[0], expected, rtol=1e-6, atol=1e-6)


@pytest.fixture(scope="module")
def onnx_graphs(tmp_path_factory):
    """One ONNX file per layout, exported on first use."""
    made: dict[str, object] = {}

    def graph(layout: str):
        if layout not in made:
            path = tmp_path_factory.mktemp("aggregation") / f"{layout}.onnx"
            export_module(
                Sparse4DAggregation(layout).eval(), _inputs(), path, NAMES_IN, ("features", "location")
            )
            made[layout] = path
        return made[layout]

    return graph


@pytest.mark.slow  # ~10 s: an export
@pytest.mark.parametrize("runtime", RUNTIMES)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_onnx_graph_has_standard_ops_and_equals_eager(onnx_graphs, layout, runtime):
    onnx = pytest.importorskip("onnx")
    path = onnx_graphs(layout)
    nodes = onnx.load(str(path)).graph.node
    assert {n.domain for n in nodes} <= {"", "ai.onnx"}, "only default-domain ops"
    assert "Gather" in {n.op_type for n in nodes}
    module = Sparse4DAggregation(layout).eval()
    for seed in (1, 2):  # the export's own inputs and others: nothing of the first is baked in
        args = _inputs(seed)
        with torch.no_grad():
            expected, location = module(*args)
        _check_cases(location)
        got = run(path, runtime, {n: a.numpy() for n, a in zip(NAMES_IN, args, strict=True)})
        assert_close("features", got["features"], expected)


def _layout_problem(dtype: torch.dtype, index_dtype: torch.dtype, seed: int = 3):
    """Maps of different sizes per camera, stored out of order with a gap, and locations everywhere."""
    gen = torch.Generator().manual_seed(seed)
    shapes = torch.tensor([[[5, 7], [2, 3]], [[4, 9], [1, 1]], [[3, 2], [6, 5]]], dtype=index_dtype)
    starts = torch.tensor([[90, 10], [40, 3], [0, 120]], dtype=index_dtype)  # rows 6..9 unused
    rows, Bp, Cp, Ap, Pp, Np, Lp, Gp = 150, 2, 6, 7, 3, 3, 2, 3
    feat = torch.randn(Bp, rows, Cp, generator=gen, dtype=dtype)
    locations = torch.rand(Bp, Ap, Pp, Np, 2, generator=gen, dtype=dtype) * 1.4 - 0.2
    locations[0, 0, 0, 0, 0] = float("nan")
    locations[1, 1, 1, 1] = torch.tensor([1e-7, 1 - 1e-7], dtype=dtype)  # at the edges, inside
    weights = torch.randn(Bp, Ap, Pp, Np, Lp, Gp, generator=gen, dtype=dtype)
    return feat, shapes, starts, locations, weights


@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decomposition_equals_sparse4d_kernel_on_any_layout(dtype, index_dtype):
    """The decomposition eagerly, against Sparse4D's CUDA kernel written independently (tests/
    sparse4d_reference.py) and against the op, on a layout with unequal, out-of-order maps."""
    problem = _layout_problem(dtype, index_dtype)
    got = deformable_aggregation_decomposition(*problem)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got, s4d.cuda_kernel_aggregation(*problem), rtol=tol, atol=tol)
    torch.testing.assert_close(got, detr3d_ops.deformable_aggregation(*problem), rtol=tol, atol=tol)
    assert torch.isfinite(got).all()  # the NaN location contributes nothing


def test_decomposition_reads_the_layout_it_is_given():
    """Swapping two cameras' map starts must change the answer (the layout is not assumed)."""
    feat, shapes, starts, locations, weights = _layout_problem(torch.float64, torch.int64)
    moved = starts.clone()
    moved[0, 1], moved[1, 1] = starts[1, 1], starts[0, 1]
    shapes_moved = shapes.clone()
    shapes_moved[0, 1], shapes_moved[1, 1] = shapes[1, 1], shapes[0, 1]
    expected = s4d.cuda_kernel_aggregation(feat, shapes_moved, moved, locations, weights)
    got = deformable_aggregation_decomposition(feat, shapes_moved, moved, locations, weights)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    original = deformable_aggregation_decomposition(feat, shapes, starts, locations, weights)
    assert (got - original).abs().max() > 1e-3
