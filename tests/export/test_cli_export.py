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


@pytest.mark.parametrize("batch", ["0", "-2", "1025"])
def test_export_batch_size_is_validated(tmp_path, checkpoint, capsys, batch):
    out = tmp_path / "model.onnx"
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--batch-size", batch]) == 2
    assert "--batch-size: expected a whole number from 1 to 1024" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("batch", [0, 2.0, True, "2"])
def test_to_onnx_batch_size_is_validated(tmp_path, checkpoint, batch):
    from detr3d import load_model
    from detr3d.export import to_onnx

    with pytest.raises(ValueError, match="batch_size: expected an int from 1 to 1024"):
        to_onnx(load_model(checkpoint), tmp_path / "model.onnx", (64, 64), batch_size=batch)
    assert not (tmp_path / "model.onnx").exists()


def test_evaluate_runtime_flags(tmp_path, checkpoint, capsys):
    """evaluate shares predict's --runtime / --onnx (and their checks); --per-layer and a GPU are refused."""
    args = [
        "evaluate",
        "--checkpoint",
        str(checkpoint),
        "--num-samples",
        "1",
        "--output",
        str(tmp_path / "m.json"),
    ]
    assert main([*args, "--runtime", "openvino"]) == 2
    assert "--runtime openvino: needs --onnx" in capsys.readouterr().err
    assert main([*args, "--onnx", "model.onnx"]) == 2
    assert "--onnx: give --runtime" in capsys.readouterr().err
    assert main([*args, "--runtime", "onnxruntime", "--onnx", "model.onnx", "--per-layer"]) == 2
    assert "--per-layer: not with --runtime onnxruntime" in capsys.readouterr().err
    assert main([*args, "--runtime", "onnxruntime", "--onnx", "model.onnx", "--device", "cuda"]) == 2
    assert "--device cuda: --runtime onnxruntime runs on the CPU" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()
