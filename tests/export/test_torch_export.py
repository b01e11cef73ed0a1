"""torch.export of the detector (the custom ops as single nodes, DCNv2 as detr3d::modulated_deform_conv2d):
the ExportedProgram saves as .pt2, reloads and gives eager's outputs (the demo layout with proposals and the
R101-DCN layout, shrunk). AOTInductor packages of it: test_aoti.py."""

from __future__ import annotations

import pytest
import torch
from test_model_onnx import IMAGE, LAYOUTS, _inputs, _random_model

from detr3d.export import OUTPUT_NAMES, GraphModule


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("layout", ["demo", "r101_dcn"])
def test_exported_program_saves_reloads_and_equals_eager(tmp_path, layout):
    module = GraphModule(_random_model(LAYOUTS[layout]()), IMAGE, max_num=60)
    images, lidar2img = _inputs()
    with torch.no_grad():
        program = torch.export.export(module, (images, lidar2img), strict=False)
        targets = {str(n.target) for n in program.graph.nodes if n.op == "call_function"}
        assert "detr3d_ops.feature_sampling.default" in targets
        assert ("detr3d.modulated_deform_conv2d.default" in targets) == (layout == "r101_dcn")
        torch.export.save(program, tmp_path / "model.pt2")
        reloaded = torch.export.load(tmp_path / "model.pt2").module()
        got, expected = reloaded(images, lidar2img), module(images, lidar2img)
    for name, a, b in zip(OUTPUT_NAMES, got, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5, msg=name)
