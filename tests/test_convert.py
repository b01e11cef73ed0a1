"""detr3d.convert: the published DETR3D checkpoint layout (mmdet3d plugin) -> this project's model.

The source state dict is built here from the documented layout (WangYueFt/detr3d Detr3DHead /
Detr3DTransformer / Detr3DCrossAtten, mmcv MultiheadAttention / FFN / BaseTransformerLayer, mmdet ResNet and
FPN), small: ResNet-18, embed 32, 2 decoder layers, 10 queries.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from detr3d.boxes import decode_code
from detr3d.classes import CLASSES
from detr3d.cli import main
from detr3d.config import ModelConfig
from detr3d.convert import (
    ORIGINAL_CLASSES,
    ConversionError,
    convert_box_code_rows,
    convert_checkpoint,
)
from detr3d.models import build_model
from detr3d.training.checkpoint import load_checkpoint

C, LAYERS, QUERIES, FFN = 32, 2, 10, 512
RESNET18_CHANNELS = (64, 128, 256, 512)


def _bn(sd: dict, prefix: str, n: int, gen: torch.Generator) -> None:
    sd[f"{prefix}.weight"] = 1 + 0.1 * torch.randn(n, generator=gen)
    sd[f"{prefix}.bias"] = 0.1 * torch.randn(n, generator=gen)
    sd[f"{prefix}.running_mean"] = 0.1 * torch.randn(n, generator=gen)
    sd[f"{prefix}.running_var"] = 1 + torch.rand(n, generator=gen)
    sd[f"{prefix}.num_batches_tracked"] = torch.tensor(1000)


def _linear(sd: dict, prefix: str, out: int, inp: int, gen: torch.Generator) -> None:
    sd[f"{prefix}.weight"] = torch.randn(out, inp, generator=gen) / math.sqrt(inp)
    sd[f"{prefix}.bias"] = 0.1 * torch.randn(out, generator=gen)


def _layer_norm(sd: dict, prefix: str, n: int, gen: torch.Generator) -> None:
    sd[f"{prefix}.weight"] = 1 + 0.1 * torch.randn(n, generator=gen)
    sd[f"{prefix}.bias"] = 0.1 * torch.randn(n, generator=gen)


def original_state_dict(seed: int = 0, dcn: bool = False) -> dict[str, torch.Tensor]:
    """A DETR3D checkpoint state dict with the original key names and shapes (small dimensions)."""
    gen = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}
    # img_backbone: mmdet ResNet-18 (torchvision names)
    sd["img_backbone.conv1.weight"] = 0.1 * torch.randn(64, 3, 7, 7, generator=gen)
    _bn(sd, "img_backbone.bn1", 64, gen)
    inplanes = 64
    for stage, planes in enumerate(RESNET18_CHANNELS, start=1):
        for block in range(2):
            p = f"img_backbone.layer{stage}.{block}"
            cin = inplanes if block == 0 else planes
            sd[f"{p}.conv1.weight"] = 0.05 * torch.randn(planes, cin, 3, 3, generator=gen)
            _bn(sd, f"{p}.bn1", planes, gen)
            sd[f"{p}.conv2.weight"] = 0.05 * torch.randn(planes, planes, 3, 3, generator=gen)
            if dcn and stage >= 3:  # DCNv2: offsets (2 * 9) + masks (9) per position
                sd[f"{p}.conv2.conv_offset.weight"] = torch.zeros(27, planes, 3, 3)
                sd[f"{p}.conv2.conv_offset.bias"] = torch.zeros(27)
            _bn(sd, f"{p}.bn2", planes, gen)
            if block == 0 and stage > 1:
                sd[f"{p}.downsample.0.weight"] = 0.1 * torch.randn(planes, cin, 1, 1, generator=gen)
                _bn(sd, f"{p}.downsample.1", planes, gen)
        inplanes = planes
    # img_neck: mmdet FPN (ConvModule -> .conv), start_level 1, 1 extra level
    for i, cin in enumerate(RESNET18_CHANNELS[1:]):
        sd[f"img_neck.lateral_convs.{i}.conv.weight"] = 0.1 * torch.randn(C, cin, 1, 1, generator=gen)
        sd[f"img_neck.lateral_convs.{i}.conv.bias"] = 0.1 * torch.randn(C, generator=gen)
    for i in range(4):
        sd[f"img_neck.fpn_convs.{i}.conv.weight"] = 0.1 * torch.randn(C, C, 3, 3, generator=gen)
        sd[f"img_neck.fpn_convs.{i}.conv.bias"] = 0.1 * torch.randn(C, generator=gen)
    # pts_bbox_head
    head = "pts_bbox_head"
    sd[f"{head}.query_embedding.weight"] = torch.randn(QUERIES, 2 * C, generator=gen)
    _linear(sd, f"{head}.transformer.reference_points", 3, C, gen)
    for n in range(LAYERS):
        p = f"{head}.transformer.decoder.layers.{n}"
        sd[f"{p}.attentions.0.attn.in_proj_weight"] = torch.randn(3 * C, C, generator=gen) / math.sqrt(C)
        sd[f"{p}.attentions.0.attn.in_proj_bias"] = 0.1 * torch.randn(3 * C, generator=gen)
        _linear(sd, f"{p}.attentions.0.attn.out_proj", C, C, gen)
        _linear(sd, f"{p}.attentions.1.attention_weights", 6 * 4 * 1, C, gen)
        _linear(sd, f"{p}.attentions.1.output_proj", C, C, gen)
        _linear(sd, f"{p}.attentions.1.position_encoder.0", C, 3, gen)
        _layer_norm(sd, f"{p}.attentions.1.position_encoder.1", C, gen)
        _linear(sd, f"{p}.attentions.1.position_encoder.3", C, C, gen)
        _layer_norm(sd, f"{p}.attentions.1.position_encoder.4", C, gen)
        for k in range(3):
            _layer_norm(sd, f"{p}.norms.{k}", C, gen)
        _linear(sd, f"{p}.ffns.0.layers.0.0", FFN, C, gen)
        _linear(sd, f"{p}.ffns.0.layers.1", C, FFN, gen)
    for i in range(LAYERS):
        _linear(sd, f"{head}.cls_branches.{i}.0", C, C, gen)
        _layer_norm(sd, f"{head}.cls_branches.{i}.1", C, gen)
        _linear(sd, f"{head}.cls_branches.{i}.3", C, C, gen)
        _layer_norm(sd, f"{head}.cls_branches.{i}.4", C, gen)
        _linear(sd, f"{head}.cls_branches.{i}.6", 10, C, gen)
        _linear(sd, f"{head}.reg_branches.{i}.0", C, C, gen)
        _linear(sd, f"{head}.reg_branches.{i}.2", C, C, gen)
        _linear(sd, f"{head}.reg_branches.{i}.4", 10, C, gen)
    sd[f"{head}.code_weights"] = torch.tensor([1.0] * 8 + [0.2, 0.2])
    return sd


def _old_reg(sd: dict, i: int, x: torch.Tensor) -> torch.Tensor:
    p = f"pts_bbox_head.reg_branches.{i}"
    h = F.relu(F.linear(x, sd[f"{p}.0.weight"], sd[f"{p}.0.bias"]))
    h = F.relu(F.linear(h, sd[f"{p}.2.weight"], sd[f"{p}.2.bias"]))
    return F.linear(h, sd[f"{p}.4.weight"], sd[f"{p}.4.bias"])


def _old_cls(sd: dict, i: int, x: torch.Tensor) -> torch.Tensor:
    p = f"pts_bbox_head.cls_branches.{i}"
    h = x
    for lin, ln in ((0, 1), (3, 4)):
        h = F.linear(h, sd[f"{p}.{lin}.weight"], sd[f"{p}.{lin}.bias"])
        h = F.relu(F.layer_norm(h, (C,), sd[f"{p}.{ln}.weight"], sd[f"{p}.{ln}.bias"]))
    return F.linear(h, sd[f"{p}.6.weight"], sd[f"{p}.6.bias"])


@pytest.fixture(scope="module")
def converted():
    sd = original_state_dict()
    new, report = convert_checkpoint(sd)
    model = build_model(ModelConfig(**report.model_config)).eval()
    model.load_state_dict(new, strict=True)
    return sd, new, report, model


def test_loads_strictly_and_infers_the_config(converted):
    sd, new, report, model = converted
    assert report.model_config == {
        "backbone": "resnet",
        "depth": 18,
        "stage_with_dcn": (False, False, False, False),
        "num_queries": QUERIES,
        "num_layers": LAYERS,
        "embed_dims": C,
        "frozen_stages": 1,
        "norm": "frozen",
        "norm_eval": True,
        "style": "pytorch",
        "normalization": "pytorch",
    }
    assert report.ignored == {"pts_bbox_head.code_weights": report.ignored["pts_bbox_head.code_weights"]}
    assert report.not_mapped == {} and report.equivalent
    assert len(report.mapped) == len(sd) - 1
    # exactly the model's tensors (FrozenBatchNorm2d keeps no num_batches_tracked counters)
    assert set(new) == set(model.state_dict())
    # plain copies keep their values
    assert torch.equal(
        model.head.layers[1].self_attn.in_proj_weight,
        sd["pts_bbox_head.transformer.decoder.layers.1.attentions.0.attn.in_proj_weight"],
    )
    assert torch.equal(
        model.head.layers[0].ffn[3].weight,
        sd["pts_bbox_head.transformer.decoder.layers.0.ffns.0.layers.1.weight"],
    )
    assert torch.equal(
        model.head.layers[0].norm3.bias, sd["pts_bbox_head.transformer.decoder.layers.0.norms.2.bias"]
    )
    assert torch.equal(
        model.backbone.layer3[0].downsample[1].running_var,
        sd["img_backbone.layer3.0.downsample.1.running_var"],
    )


def test_fpn_equals_manual_computation(converted):
    sd, _, _, model = converted
    gen = torch.Generator().manual_seed(1)
    sizes = ((16, 24), (8, 12), (4, 6), (2, 3))
    inputs = [
        torch.randn(2, c, h, w, generator=gen) for c, (h, w) in zip(RESNET18_CHANNELS, sizes, strict=True)
    ]
    got = model.neck([x.contiguous() for x in inputs])

    def conv(x, name, stride=1, padding=0):
        return F.conv2d(
            x, sd[f"img_neck.{name}.conv.weight"], sd[f"img_neck.{name}.conv.bias"], stride, padding
        )

    lat = [conv(x, f"lateral_convs.{i}") for i, x in enumerate(inputs[1:])]
    for i in (2, 1):
        lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
    want = [conv(x, f"fpn_convs.{i}", padding=1) for i, x in enumerate(lat)]
    want.append(conv(want[-1], "fpn_convs.3", stride=2, padding=1))
    assert len(got) == 4
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


def test_regression_branch_box_convention(converted):
    """Our code = (cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy); the v0.17 code has the same
    sizes and (sin, cos) of -yaw - pi/2: new row 6 = -old row 7, new row 7 = -old row 6, all else equal."""
    sd, _, _, model = converted
    x = torch.randn(2, QUERIES, C, generator=torch.Generator().manual_seed(2))
    for i in range(LAYERS):
        old = _old_reg(sd, i, x)
        new = model.head.reg_branches[i](x)
        same = [0, 1, 2, 3, 4, 5, 8, 9]
        torch.testing.assert_close(new[..., same], old[..., same], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(new[..., 6], -old[..., 7], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(new[..., 7], -old[..., 6], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("yaw", [0.0, 0.4, 1.7, -2.9, math.pi / 2])
def test_known_v017_box_decodes_to_our_convention(yaw):
    """A v0.17 head whose last layer outputs the v0.17 code of a known box decodes, after conversion, to that
    box in our convention: same (w, l) order, yaw = -yaw_old - pi/2, velocity unchanged."""
    w, length, h, vx, vy = 1.9, 4.6, 1.7, 3.0, -1.5
    yaw_old = -yaw - math.pi / 2
    code_old = torch.tensor(
        [
            10.0,
            -5.0,
            math.log(w),
            math.log(length),
            -1.0,
            math.log(h),
            math.sin(yaw_old),
            math.cos(yaw_old),
            vx,
            vy,
        ]
    )
    sd = original_state_dict()
    sd["pts_bbox_head.reg_branches.0.4.weight"] = torch.zeros(10, C)
    sd["pts_bbox_head.reg_branches.0.4.bias"] = code_old
    new, _ = convert_checkpoint(sd)
    out = F.linear(torch.randn(1, C), new["head.reg_branches.0.4.weight"], new["head.reg_branches.0.4.bias"])
    box = decode_code(out)[0].double()
    want = torch.tensor([10.0, -5.0, -1.0, w, length, h, yaw, vx, vy], dtype=torch.float64)
    dyaw = math.remainder(box[6].item() - yaw, 2 * math.pi)
    assert abs(dyaw) < 1e-6
    torch.testing.assert_close(
        box[[0, 1, 2, 3, 4, 5, 7, 8]], want[[0, 1, 2, 3, 4, 5, 7, 8]], rtol=1e-5, atol=1e-5
    )


def test_v10_convention_swaps_sizes_only():
    rows = torch.arange(10.0)[:, None].expand(10, 3)
    out = convert_box_code_rows(rows, "mmdet3d-v1.0")
    assert out[:, 0].tolist() == [0, 1, 3, 2, 4, 5, 6, 7, 8, 9]
    out = convert_box_code_rows(rows, "mmdet3d-v0.17")
    assert out[:, 0].tolist() == [0, 1, 2, 3, 4, 5, -7, -6, 8, 9]
    assert torch.equal(convert_box_code_rows(rows, "detr3d"), rows)
    with pytest.raises(ValueError, match="box_convention"):
        convert_box_code_rows(rows, "v2")


def test_class_rows_follow_the_original_label_order(converted):
    sd, _, _, model = converted
    assert ORIGINAL_CLASSES != CLASSES and sorted(ORIGINAL_CLASSES) == sorted(CLASSES)
    x = torch.randn(3, QUERIES, C, generator=torch.Generator().manual_seed(3))
    old = _old_cls(sd, 1, x)
    new = model.head.cls_branches[1](x)
    for k, name in enumerate(CLASSES):
        torch.testing.assert_close(new[..., k], old[..., ORIGINAL_CLASSES.index(name)], rtol=1e-5, atol=1e-5)


def test_mmcv_checkpoint_meta_classes_and_module_prefix():
    sd = original_state_dict()
    classes = list(CLASSES)  # a checkpoint trained in our order: identity permutation
    wrapped = {"meta": {"CLASSES": classes}, "state_dict": {f"module.{k}": v for k, v in sd.items()}}
    new, report = convert_checkpoint(wrapped)
    assert report.class_order == tuple(CLASSES)
    assert torch.equal(new["head.cls_branches.0.6.weight"], sd["pts_bbox_head.cls_branches.0.6.weight"])
    with pytest.raises(ConversionError, match="permutation"):
        convert_checkpoint(sd, class_names=["car"] * 10)


def test_dcn_in_basic_blocks_and_unknown_keys_refused():
    # mmdet has no DCN in BasicBlock (ResNet-18/34) either: such a source has no equivalent here. The
    # R101-DCN conversion itself is proven by tests/test_original_equivalence.py.
    with pytest.raises(ConversionError, match="no detr3d equivalent: stage_with_dcn"):
        convert_checkpoint(original_state_dict(dcn=True))

    bad = dict(original_state_dict())
    bad["pts_bbox_head.transformer.decoder.layers.0.attentions.2.foo.weight"] = torch.zeros(1)
    bad["img_neck.extra_thing.weight"] = torch.zeros(1)
    with pytest.raises(ConversionError, match="2 keys have no mapping") as info:
        convert_checkpoint(bad)
    assert "img_neck.extra_thing.weight" in str(info.value)
    incomplete = original_state_dict()
    del incomplete["pts_bbox_head.transformer.decoder.layers.1.norms.2.weight"]
    with pytest.raises(ConversionError, match="missing from the checkpoint"):
        convert_checkpoint(incomplete)
    wrong = original_state_dict()
    wrong["img_neck.fpn_convs.3.conv.weight"] = torch.zeros(C, C, 1, 1)
    with pytest.raises(ConversionError, match="shape mismatches"):
        convert_checkpoint(wrong)


@pytest.mark.slow
def test_convert_checkpoint_command(tmp_path, capsys):
    src, out = tmp_path / "detr3d_orig.pth", tmp_path / "converted" / "model.pth"
    torch.save({"meta": {"CLASSES": list(ORIGINAL_CLASSES)}, "state_dict": original_state_dict()}, src)
    assert main(["convert-checkpoint", str(src), str(out)]) == 0
    assert "converted checkpoint written" in capsys.readouterr().out
    ckpt = load_checkpoint(out)
    model = build_model(ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"], strict=True)
    assert ckpt["converted_from"]["report"]["equivalent"] is True
    # a file that is not a checkpoint: exit code 2 and a message
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    assert main(["convert-checkpoint", str(tmp_path / "junk.pth"), str(tmp_path / "x.pth")]) == 2
    assert "cannot be loaded" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("pts_bbox_head.cls_branches.1.6.weight", math.nan),
        ("img_backbone.layer2.0.bn1.running_var", math.inf),
        ("img_neck.fpn_convs.3.conv.bias", -math.inf),
    ],
)
def test_non_finite_source_weights_are_refused_naming_them(key, value, tmp_path, capsys):
    """A published checkpoint of a diverged run is refused by name, by the library and by the command (which
    then writes nothing), instead of converting into a model that predicts nothing (issue #27, item 10)."""
    state = original_state_dict()
    state[key].view(-1)[1] = value
    with pytest.raises(ConversionError, match=rf"non-finite values \(NaN/inf\) in {key} \(1 of "):
        convert_checkpoint(state)
    src, out = tmp_path / "diverged.pth", tmp_path / "converted.pth"
    torch.save({"state_dict": state}, src)
    assert main(["convert-checkpoint", str(src), str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(src) in err and f"non-finite values (NaN/inf) in {key} (1 of " in err
    assert not out.exists()
