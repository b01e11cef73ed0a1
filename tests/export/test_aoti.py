"""AOTInductor packages (`detr3d.export.to_aoti`, ``detr3d export --format aoti``): loaded in a fresh process
that imports only torch and the op library (``detr3d_ops``), they give eager's outputs; ``predict --runtime aoti``
writes eager's submission. DCNv2's export op is compiled as ATen ops (the package needs no Python kernel).

Tolerance: 1e-5 of each output's largest magnitude. Inductor fuses and vectorises the float32 arithmetic
(other summation orders, its own exp / sigmoid), so the package is not bit-identical to eager; measured on the
demo layout the largest difference is ~1e-6 of scale (boxes 4.5e-6 of 45, class logits 1.3e-5 of 10.6), and
a wrong kernel or a swapped input is off by far more. Labels and queries: the same top-K set (near-equal
scores may swap places). The submission comparison uses the ONNX tests' 1e-4 (scores pass through the host's
decode and threshold)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from demo_config import demo_model
from test_model_onnx import _random_model

from detr3d.cli import main
from detr3d.export import OUTPUT_NAMES, GraphModule, load_runtime, to_aoti
from detr3d.export.aoti import aoti_program, compile_package, load_package
from detr3d.models.dcn import ModulatedDeformConv2dPack
from detr3d.models.detector import build_model
from detr3d.training.checkpoint import save_model

IMAGE = (64, 64)  # the padded size of image_scale 0.04, which `detr3d export` takes from the checkpoint

# Run in a fresh interpreter: only torch and the op library are imported, not detr3d.
_FRESH = textwrap.dedent(
    """
    import sys, torch
    import detr3d_ops
    package_path, inputs_path, outputs_path = sys.argv[1:]
    inputs = torch.load(inputs_path)
    run = torch._inductor.aoti_load_package(package_path)
    with torch.no_grad():
        outputs = run(*inputs)
    outputs = [outputs] if isinstance(outputs, torch.Tensor) else list(outputs)  # one output: the tensor itself
    assert not any(name == "detr3d" or name.startswith("detr3d.") for name in sys.modules), "detr3d imported"
    torch.save(outputs, outputs_path)
    """
)


def _run_fresh(package, inputs, tmp_path) -> list[torch.Tensor]:
    torch.save(list(inputs), tmp_path / "inputs.pt")
    out = tmp_path / "outputs.pt"
    done = subprocess.run(
        [sys.executable, "-c", _FRESH, str(package), str(tmp_path / "inputs.pt"), str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return torch.load(out)


def _assert_close(name: str, got: torch.Tensor, expected: torch.Tensor) -> None:
    assert got.shape == expected.shape and got.dtype == expected.dtype, name
    if not expected.is_floating_point():
        assert torch.equal(got, expected), name
        return
    scale = max(expected.abs().max().item(), 1e-6)
    error = (got - expected).abs().max().item()
    assert error <= 1e-5 * scale, f"{name}: max abs error {error:.3g}, scale {scale:.3g}"


def _inputs(num_cams: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    from detr3d.datasets.rig import camera_rig

    gen = torch.Generator().manual_seed(1)
    images = torch.randn(1, num_cams, 3, *IMAGE, generator=gen)
    lidar2img = torch.tensor(camera_rig(image_size=IMAGE).lidar2img, dtype=torch.float32)[None]
    return images, lidar2img


@pytest.fixture(scope="module")
def exported_demo(tmp_path_factory):
    """The shrunk demo layout (ResNet-18, dense head, proposals) as a checkpoint and its package, written
    by ``detr3d export --format aoti`` (one compilation serves every test below)."""
    tmp = tmp_path_factory.mktemp("aoti")
    config = demo_model(num_queries=24, num_proposals=12, num_layers=2, embed_dims=64)
    ckpt = tmp / "model.pth"
    model = _random_model(config)
    save_model(model.state_dict(), dataclasses.asdict(config), ckpt, dataset={"image_scale": 0.04, "seed": 0})
    package = tmp / "model.pt2"
    assert main(["export", "--format", "aoti", "--checkpoint", str(ckpt), "--out", str(package)]) == 0
    return model, ckpt, package


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_demo_package_in_fresh_process_equals_eager(exported_demo, tmp_path, capsys):
    model, _, package = exported_demo
    images, lidar2img = _inputs()
    with torch.no_grad():
        expected = GraphModule(model, IMAGE, max_num=300)(images, lidar2img)
    got = _run_fresh(package, (images, lidar2img), tmp_path)
    assert len(got) == len(OUTPUT_NAMES)
    got, expected = dict(zip(OUTPUT_NAMES, got, strict=True)), dict(zip(OUTPUT_NAMES, expected, strict=True))
    for name in ("cls_logits", "box_codes", "scores"):  # scores: descending in both, so equal position-wise
        _assert_close(name, got[name], expected[name])
    # the top-K (query, label) pairs: the same set, and each pair's box as eager's (near-equal scores may swap)
    pairs = list(zip(got["queries"][0].tolist(), got["labels"][0].tolist(), strict=True))
    eager_pairs = zip(expected["queries"][0].tolist(), expected["labels"][0].tolist(), strict=True)
    where = {p: i for i, p in enumerate(eager_pairs)}
    assert set(pairs) == set(where)
    index = torch.tensor([where[p] for p in pairs])
    _assert_close("boxes", got["boxes"][0], expected["boxes"][0][index])
    # in-process through load_runtime (numpy in and out), and a shape the package was not compiled for
    run = load_runtime(package, "aoti")
    out = run(images.numpy(), lidar2img.numpy())
    _assert_close("cls_logits", torch.from_numpy(out["cls_logits"]), expected["cls_logits"])
    with pytest.raises(
        ValueError, match=r"images: the package was compiled for a torch.float32 \(1, 6, 3, 64"
    ):
        load_package(package)(images[:, :, :, :32], lidar2img)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_export_aoti_refuses_existing_out_and_predict_runtime_aoti_equals_torch(
    exported_demo, tmp_path, capsys
):
    _, ckpt, package = exported_demo
    before = package.read_bytes()
    assert main(["export", "--format", "aoti", "--checkpoint", str(ckpt), "--out", str(package)]) == 2
    assert "exists; give --force" in capsys.readouterr().err
    assert package.read_bytes() == before
    common = ["predict", "--checkpoint", str(ckpt), "--num-samples", "2", "--frame", "lidar"]
    assert main([*common, "--output", str(tmp_path / "torch.json")]) == 0
    assert (
        main([*common, "--runtime", "aoti", "--onnx", str(package), "--output", str(tmp_path / "aoti.json")])
        == 0
    )
    a = json.loads((tmp_path / "torch.json").read_text())["results"]
    b = json.loads((tmp_path / "aoti.json").read_text())["results"]
    assert a.keys() == b.keys()
    for token in a:
        assert len(a[token]) == len(b[token]) > 0
        for da, db in zip(a[token], b[token], strict=True):
            assert da["detection_name"] == db["detection_name"]
            assert math.isclose(da["detection_score"], db["detection_score"], rel_tol=1e-4, abs_tol=1e-5)
            np.testing.assert_allclose(da["translation"], db["translation"], rtol=1e-4, atol=1e-3)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_dcn_is_compiled_as_aten_ops_and_runs_without_detr3d(tmp_path):
    torch.manual_seed(0)
    layer = ModulatedDeformConv2dPack(8, 16, deform_groups=2).eval()
    with torch.no_grad():  # live offsets (fractional, different per tap) and masks away from 0.5
        layer.conv_offset.bias.normal_(0.0, 0.5)
        layer.conv_offset.weight.normal_(0.0, 0.01)
    x = torch.randn(1, 8, 12, 20)
    program = aoti_program(layer, (x,))
    targets = {str(n.target) for n in program.graph.nodes if n.op == "call_function"}
    assert not any(t.startswith("detr3d.") for t in targets), targets
    report = compile_package(layer, (x,), tmp_path / "dcn.pt2")
    assert report.custom_ops == () and report.path.is_file()
    with torch.no_grad():
        expected = layer(x)
        plain = torch.nn.functional.conv2d(x, layer.weight, padding=1)  # what zero offsets would give
    (got,) = _run_fresh(report.path, (x,), tmp_path)
    _assert_close("dcn", got, expected)
    assert (got - plain).abs().max() > 1e-2 * plain.abs().max()  # not a plain convolution


def test_to_aoti_refuses_bad_arguments(tmp_path):
    model = build_model(demo_model(num_queries=8, num_proposals=4, num_layers=1, embed_dims=32))
    with pytest.raises(ValueError, match="image_size: expected"):
        to_aoti(model, tmp_path / "m.pt2", (64,))
    with pytest.raises(ValueError, match="max_num: expected a positive int"):
        to_aoti(model, tmp_path / "m.pt2", IMAGE, max_num=0)
    assert not list(tmp_path.iterdir())


def test_load_runtime_aoti_names_the_file(tmp_path):
    with pytest.raises(ValueError, match="runtime aoti: cannot load .*does not exist"):
        load_runtime(tmp_path / "missing.pt2", "aoti")
    bad = tmp_path / "bad.pt2"
    bad.write_bytes(b"not a package")
    with pytest.raises(ValueError, match="runtime aoti: cannot load .*not an AOTInductor package"):
        load_runtime(bad, "aoti")


def test_predict_runtime_aoti_needs_the_package(tmp_path, capsys):
    config = demo_model(num_queries=8, num_proposals=4, num_layers=1, embed_dims=32)
    ckpt = tmp_path / "model.pth"
    save_model(
        build_model(config).state_dict(), dataclasses.asdict(config), ckpt, dataset={"image_scale": 0.04}
    )
    args = ["predict", "--checkpoint", str(ckpt), "--num-samples", "1", "--output", str(tmp_path / "r.json")]
    assert main([*args, "--runtime", "aoti"]) == 2
    assert "--runtime aoti: needs --onnx MODEL.onnx" in capsys.readouterr().err
