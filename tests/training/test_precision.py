"""The training precision (``train.precision``, ``--precision``): "float32" is the plain forward, "bfloat16"
really runs the convolutions and linear layers in bfloat16 under autocast and hands float32 to the losses,
and any other value is refused naming the key. Nothing picks the precision automatically: the config's
value (demo: float32) is what runs."""

from __future__ import annotations

import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path
from torch import nn

from detr3d.cli import main
from detr3d.config import load_config
from detr3d.datasets.sample import collate
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.models import build_model
from detr3d.training.step import forward

SCALE = 0.035  # 56 x 32 images, padded to 64 x 32


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def model_and_batch():
    torch.manual_seed(0)
    model = build_model(demo_model(num_queries=20, num_proposals=10, num_layers=2, embed_dims=32)).eval()
    batch = collate([SyntheticNuScenes("train", num_samples=1, image_scale=SCALE)[0]])
    return model, batch


def _forward_recording_dtypes(model: nn.Module, batch: dict, precision: str):
    """`forward` in ``precision``, and the output dtypes of every Conv2d and Linear module it ran."""
    seen: dict[str, set[torch.dtype]] = {"Conv2d": set(), "Linear": set()}

    def record(module, inputs, output):
        seen[type(module).__name__].add(output.dtype)

    hooks = [m.register_forward_hook(record) for m in model.modules() if type(m) in (nn.Conv2d, nn.Linear)]
    try:
        with torch.no_grad():
            outputs = forward(model, batch, precision)
    finally:
        for hook in hooks:
            hook.remove()
    return outputs, seen


def test_float32_is_the_forward_without_autocast(model_and_batch):
    model, batch = model_and_batch
    outputs, seen = _forward_recording_dtypes(model, batch, "float32")
    assert seen == {"Conv2d": {torch.float32}, "Linear": {torch.float32}}
    with torch.no_grad():
        plain = model(batch["images"], batch["lidar2img"], batch["image_size"])
    assert len(outputs) == len(plain) == 2
    for got, expected in zip(outputs, plain, strict=True):
        assert got.keys() == expected.keys()
        for key, value in expected.items():
            assert got[key].dtype == value.dtype == torch.float32, key
            # Equal up to the BLAS's alignment-dependent last bits (tests/training_checks.py): a bfloat16
            # rounding anywhere in the network would show as differences near 1e-2.
            torch.testing.assert_close(got[key], value, rtol=1e-5, atol=1e-5, msg=key)


def test_bfloat16_runs_convolutions_and_linears_in_bfloat16_and_returns_float32(model_and_batch):
    model, batch = model_and_batch
    outputs, seen = _forward_recording_dtypes(model, batch, "bfloat16")
    assert seen == {"Conv2d": {torch.bfloat16}, "Linear": {torch.bfloat16}}
    reference, _ = _forward_recording_dtypes(model, batch, "float32")
    for got, expected in zip(outputs, reference, strict=True):
        for key in ("cls_logits", "box_code", "dense_logits"):
            if key not in expected:
                continue
            assert got[key].dtype == torch.float32, key  # matching and losses run in float32
            difference = float((got[key] - expected[key]).norm() / expected[key].norm())
            assert 0 < difference < 0.05, (key, difference)  # bfloat16 has 8 mantissa bits


def test_precision_is_float32_unless_configured():
    assert load_config("demo").train.precision == "float32"
    assert load_config("demo", ["train.precision=bfloat16"]).train.precision == "bfloat16"


@pytest.mark.parametrize("bad", ["float16", "fp32", "BFLOAT16", "auto"])
def test_an_unknown_precision_is_refused_naming_the_key(bad):
    expected = rf"train\.precision: expected one of \('float32', 'bfloat16'\), got '{bad}'"
    with pytest.raises(ValueError, match=expected):
        load_config("demo", [f"train.precision={bad}"])


def test_the_precision_flag_is_checked_before_training(tmp_path, capsys):
    out = tmp_path / "run"
    tiny = [
        "--steps",
        "1",
        "--num-samples",
        "1",
        "--image-scale",
        str(SCALE),
        "--queries",
        "4",
        "--layers",
        "1",
    ]
    tiny += ["--embed-dims", "32", "--num-proposals", "0"]  # were it not refused, one short step would run
    args = ["train", "--precision", "float16", "--out", str(out), "--quiet", "--threads", "1", *tiny]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "train.precision" in err and "'float16'" in err and "bfloat16" in err
    assert "Traceback" not in err
    assert not out.exists()  # refused before a run directory was made


def test_forward_refuses_an_unknown_precision_from_a_library_call():
    """Library callers bypass the config check: `forward` itself must not silently run float32 for "bf16"."""
    from detr3d.training.step import forward

    with pytest.raises(ValueError, match=r"precision: expected one of \('float32', 'bfloat16'\), got 'bf16'"):
        forward(torch.nn.Identity(), {"images": torch.zeros(1)}, "bf16")
