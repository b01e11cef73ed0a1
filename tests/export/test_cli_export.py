"""Bad input to ``detr3d export`` and ``predict --runtime``: one line naming the cause, exit code 2, nothing
written (these need no export extra)."""

from __future__ import annotations

import dataclasses

import pytest
from demo_config import demo_model

from detr3d.cli import main
from detr3d.export import load_runtime
from detr3d.models.detector import build_model
from detr3d.training.checkpoint import save_model


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    config = demo_model(num_queries=8, num_proposals=4, num_layers=1, embed_dims=32)
    path = tmp_path_factory.mktemp("ckpt") / "model.pth"
    save_model(
        build_model(config).state_dict(), dataclasses.asdict(config), path, dataset={"image_scale": 0.04}
    )
    return path


def test_existing_out_is_refused_without_force(tmp_path, checkpoint, capsys):
    out = tmp_path / "model.onnx"
    out.write_bytes(b"keep")
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(out)]) == 2
    assert "exists; give --force" in capsys.readouterr().err
    assert out.read_bytes() == b"keep"


@pytest.mark.parametrize("size", [["64", "70"], ["0", "64"]])
def test_image_size_must_be_padded(tmp_path, checkpoint, capsys, size):
    out = tmp_path / "model.onnx"
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--image-size", *size]) == 2
    assert "--image-size: expected H W, positive multiples of 32" in capsys.readouterr().err
    assert not out.exists()


def test_opset_below_deformconv_is_refused(tmp_path, checkpoint, capsys):
    pytest.importorskip("onnxscript")
    out = tmp_path / "model.onnx"
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--opset", "17"]) == 2
    assert "opset: expected an int >= 19" in capsys.readouterr().err
    assert not out.exists()


def test_predict_runtime_needs_onnx(tmp_path, checkpoint, capsys):
    args = [
        "predict",
        "--checkpoint",
        str(checkpoint),
        "--num-samples",
        "1",
        "--output",
        str(tmp_path / "r.json"),
    ]
    assert main([*args, "--runtime", "onnxruntime"]) == 2
    assert "--runtime onnxruntime: needs --onnx" in capsys.readouterr().err
    assert main([*args, "--onnx", "model.onnx"]) == 2
    assert "--onnx: give --runtime" in capsys.readouterr().err


def test_unknown_runtime_and_unloadable_graph(tmp_path):
    with pytest.raises(ValueError, match="runtime: expected one of"):
        load_runtime("model.onnx", "tensorrt")
    pytest.importorskip("onnxruntime")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a graph")
    with pytest.raises(ValueError, match="runtime onnxruntime: cannot load"):
        load_runtime(bad, "onnxruntime")
