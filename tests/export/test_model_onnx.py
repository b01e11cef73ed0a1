"""The whole detector as an ONNX graph against PyTorch eager, in onnxruntime and OpenVINO (CPU): random weights
in the published R101-DCN and VoVNet-99 layouts and the demo's (with its dense head's proposals), shrunk to few
queries and tiny images. Every output within 1e-4 of its scale, the top-K (query, label) sets identical, the
graph's ops all in the default domain. Then ``detr3d export`` and ``detr3d predict --runtime`` end to end."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from demo_config import demo_model
from onnx_checks import RUNTIMES, assert_close, run

from detr3d.cli import main
from detr3d.config import ModelConfig, load_config
from detr3d.datasets.rig import camera_rig
from detr3d.export import OUTPUT_NAMES, GraphModule, to_onnx
from detr3d.models.detector import build_model
from detr3d.training.checkpoint import save_model

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore")]

IMAGE = (64, 96)
SHRINK = {"num_queries": 24, "num_layers": 2, "embed_dims": 64}
LAYOUTS = {
    "r101_dcn": lambda: dataclasses.replace(load_config("detr3d_r101_dcn").model, **SHRINK),
    "vovnet99": lambda: dataclasses.replace(load_config("detr3d_vovnet99_trainval").model, **SHRINK),
    "demo": lambda: demo_model(num_queries=24, num_proposals=12, num_layers=2, embed_dims=64),
}


def _random_model(config: ModelConfig, seed: int = 0):
    """Random weights with well-separated scores (so that the top-K has no near-ties) and live DCN offsets
    (fractional, different per tap, masks away from 0.5)."""
    torch.manual_seed(seed)
    model = build_model(config).eval()
    with torch.no_grad():
        for branch in model.head.cls_branches:
            branch[-1].weight.normal_(0.0, 0.5)
        if model.dense_head is not None:  # zero-initialised: every heatmap pixel would tie
            model.dense_head.out.weight.normal_(0.0, 0.1)
            model.dense_head.out.bias.normal_(0.0, 0.5)
        for module in model.modules():
            if hasattr(module, "conv_offset"):
                # Offsets and masks from the bias only: with feature-dependent offsets (weight std 0.02) a
                # random R101-DCN is chaotic in eager itself (a 1e-6 input change moves logits by 0.57 of 12,
                # channels-last against NCHW by 1.3), so no runtime could match it to 1e-4.
                module.conv_offset.weight.zero_()
                module.conv_offset.bias.normal_(0.0, 0.5)
            if isinstance(module, torch.nn.BatchNorm2d) or type(module).__name__ == "FrozenBatchNorm2d":
                module.running_mean.normal_(0.0, 0.1)
    return model


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.randn(1, 6, 3, *IMAGE, generator=gen)
    lidar2img = torch.tensor(camera_rig(image_size=IMAGE).lidar2img, dtype=torch.float32)[None]
    return images, lidar2img


@pytest.fixture(scope="module", params=sorted(LAYOUTS))
def exported(request, tmp_path_factory):
    pytest.importorskip("onnxscript")
    onnx = pytest.importorskip("onnx")
    model = _random_model(LAYOUTS[request.param]())
    path = tmp_path_factory.mktemp("onnx") / f"{request.param}.onnx"
    report = to_onnx(model, path, IMAGE, max_num=60)
    domains = {n.domain for n in onnx.load(str(path)).graph.node}
    return request.param, model, path, report, domains


def test_graph_uses_standard_ops_only(exported):
    name, model, _, report, domains = exported
    assert domains <= {"", "ai.onnx"}
    assert "GridSample" in report.ops
    if name == "r101_dcn":
        assert report.ops["DeformConv"] == 23 + 3  # layer3's 23 blocks and layer4's 3
    else:
        assert "DeformConv" not in report.ops


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_graph_equals_eager(exported, runtime):
    name, model, path, _, _ = exported
    images, lidar2img = _inputs()
    with torch.no_grad():
        expected = dict(
            zip(OUTPUT_NAMES, GraphModule(model, IMAGE, max_num=60)(images, lidar2img), strict=True)
        )
        eager = model.predict(images, lidar2img, IMAGE, max_num=60, post_center_range=None)[0]
    got = run(path, runtime, {"images": images.numpy(), "lidar2img": lidar2img.numpy()})
    for key in ("cls_logits", "box_codes"):
        assert_close(f"{name} {runtime} {key}", got[key], expected[key])
    # the top-K: the same (query, label) set as a full sort of the eager scores (queries x classes)
    pairs = list(zip(got["queries"][0].tolist(), got["labels"][0].tolist(), strict=True))
    scores = torch.sigmoid(expected["cls_logits"][0]).numpy()
    order = np.argsort(-scores.ravel(), kind="stable")[:60]
    num_classes = scores.shape[1]
    assert set(pairs) == {(int(i) // num_classes, int(i) % num_classes) for i in order}
    # each pair's score and box as the eager graph module's (near-equal scores may swap places in the order)
    where = {
        (q, c): i
        for i, (q, c) in enumerate(
            zip(expected["queries"][0].tolist(), expected["labels"][0].tolist(), strict=True)
        )
    }
    index = torch.tensor([where[p] for p in pairs])
    for key in ("scores", "boxes"):
        assert_close(f"{name} {runtime} {key}", got[key][0], expected[key][0][index])
    # and the model's own decoder (detr3d.boxes.decode_predictions) gives the same scores, in order
    assert_close(f"{name} {runtime} predict scores", got["scores"][0], eager["scores"])


def test_export_and_predict_commands(tmp_path, capsys):
    pytest.importorskip("onnxscript")
    pytest.importorskip("onnxruntime")
    config = demo_model(num_queries=24, num_proposals=12, num_layers=2, embed_dims=64)
    model = _random_model(config)
    ckpt = tmp_path / "model.pth"
    save_model(model.state_dict(), dataclasses.asdict(config), ckpt, dataset={"image_scale": 0.04, "seed": 0})
    out = tmp_path / "model.onnx"
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "GridSample" in printed and "images (1, 6, 3, 64, 64)" in printed
    assert main(["export", "--checkpoint", str(ckpt), "--out", str(out)]) == 2  # exists: --force needed
    common = ["predict", "--checkpoint", str(ckpt), "--num-samples", "2", "--frame", "lidar"]
    assert main([*common, "--output", str(tmp_path / "torch.json")]) == 0
    for runtime in RUNTIMES:
        pytest.importorskip(runtime)
        result = tmp_path / f"{runtime}.json"
        assert main([*common, "--runtime", runtime, "--onnx", str(out), "--output", str(result)]) == 0
        a = json.loads((tmp_path / "torch.json").read_text())["results"]
        b = json.loads(result.read_text())["results"]
        assert a.keys() == b.keys()
        for token in a:
            assert len(a[token]) == len(b[token])
            for da, db in zip(a[token], b[token], strict=True):
                assert da["detection_name"] == db["detection_name"]
                assert math.isclose(da["detection_score"], db["detection_score"], rel_tol=1e-4, abs_tol=1e-5)
                np.testing.assert_allclose(da["translation"], db["translation"], rtol=1e-4, atol=1e-3)
