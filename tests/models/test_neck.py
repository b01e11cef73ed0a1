"""FPN neck: names for checkpoint conversion, strides with odd sizes, top-down sums, extra-level ReLU."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from detr3d.models.backbone import ResNet
from detr3d.models.neck import FPN


def test_parameter_names_and_shapes_detr3d_config():
    with torch.device("meta"):
        fpn = FPN([256, 512, 1024, 2048])
    shapes = {k: tuple(v.shape) for k, v in fpn.state_dict().items()}
    expected = {}
    for i, c in enumerate([512, 1024, 2048]):
        expected[f"lateral_convs.{i}.weight"] = (256, c, 1, 1)
        expected[f"lateral_convs.{i}.bias"] = (256,)
    for i in range(4):
        expected[f"fpn_convs.{i}.weight"] = (256, 256, 3, 3)
        expected[f"fpn_convs.{i}.bias"] = (256,)
    assert shapes == expected
    assert [c.stride for c in fpn.fpn_convs] == [(1, 1)] * 3 + [(2, 2)]
    # the converter's mapping: mmdet ConvModule key minus "img_neck." and ".conv"
    mmdet_keys = [f"img_neck.{k.rsplit('.', 1)[0]}.conv.{k.rsplit('.', 1)[1]}" for k in expected]
    assert {k.removeprefix("img_neck.").replace(".conv.", ".") for k in mmdet_keys} == set(expected)


def test_xavier_uniform_init():
    torch.manual_seed(0)
    fpn = FPN([8, 16, 32, 64], out_channels=16)
    for conv in [*fpn.lateral_convs, *fpn.fpn_convs]:
        fan_in = conv.in_channels * conv.kernel_size[0] * conv.kernel_size[1]
        fan_out = conv.out_channels * conv.kernel_size[0] * conv.kernel_size[1]
        bound = (6.0 / (fan_in + fan_out)) ** 0.5
        assert conv.weight.abs().max() <= bound and conv.weight.abs().max() > 0.8 * bound
        assert torch.count_nonzero(conv.bias) == 0


def test_odd_sizes_strides():
    # 116x200 style chain (900x1600 images): sizes halve rounding up, top-down upsampling uses size=
    sizes = [(30, 50), (15, 25), (8, 13), (4, 7)]
    chans = [8, 16, 32, 64]
    inputs = [torch.randn(2, c, h, w) for c, (h, w) in zip(chans, sizes, strict=True)]
    with torch.no_grad():
        outs = FPN(chans, out_channels=16)(inputs)
    assert [tuple(o.shape) for o in outs] == [(2, 16, 15, 25), (2, 16, 8, 13), (2, 16, 4, 7), (2, 16, 2, 4)]


def test_with_backbone_strides_8_to_64():
    backbone = ResNet(18).eval()
    fpn = FPN(backbone.out_channels, out_channels=32)
    with torch.no_grad():
        outs = fpn(backbone(torch.randn(1, 3, 64, 128)))
    assert [tuple(o.shape) for o in outs] == [(1, 32, 64 // s, 128 // s) for s in (8, 16, 32, 64)]


def identity_fpn(channels: int, num_levels: int, num_outs: int, relu: bool) -> FPN:
    """FPN whose 1x1 and 3x3 convs are identities (centre tap), so outputs are plain top-down sums."""
    fpn = FPN(
        [channels] * num_levels,
        out_channels=channels,
        start_level=0,
        num_outs=num_outs,
        relu_before_extra_convs=relu,
    )
    with torch.no_grad():
        for conv in [*fpn.lateral_convs, *fpn.fpn_convs]:
            conv.weight.zero_()
            conv.bias.zero_()
            k = conv.kernel_size[0] // 2
            conv.weight[:, :, k, k] = torch.eye(channels)
    return fpn


def test_top_down_sums_nearest_upsampled_coarser_levels():
    values = [1.0, 10.0, 100.0]
    inputs = [
        torch.full((1, 2, h, w), v) for v, (h, w) in zip(values, [(9, 11), (5, 6), (3, 3)], strict=True)
    ]
    with torch.no_grad():
        outs = identity_fpn(2, 3, 3, relu=True)(inputs)
    for out, expected in zip(outs, [111.0, 110.0, 100.0], strict=True):
        torch.testing.assert_close(out, torch.full_like(out, expected))


def test_coarse_outputs_ignore_finer_inputs():
    torch.manual_seed(0)
    fpn = FPN([4, 4, 4], out_channels=4, start_level=0, num_outs=4)
    inputs = [torch.randn(1, 4, 12, 12), torch.randn(1, 4, 6, 6), torch.randn(1, 4, 3, 3)]
    with torch.no_grad():
        a = fpn(inputs)
        b = fpn([torch.randn(1, 4, 12, 12), *inputs[1:]])
    assert not torch.allclose(a[0], b[0])
    for x, y in zip(a[1:], b[1:], strict=True):
        torch.testing.assert_close(x, y)


@pytest.mark.parametrize("relu", [True, False])
def test_relu_before_extra_convs(relu):
    # negative last level: ReLU before an extra conv zeroes it. mmdet applies ReLU before the 2nd+ extra
    # conv only, so the first extra level (the only one in the DETR3D config) is unaffected.
    inputs = [torch.full((1, 2, 16, 16), -1.0), torch.full((1, 2, 8, 8), -2.0)]
    with torch.no_grad():
        outs = identity_fpn(2, 2, 5, relu=relu)(inputs)
    assert [tuple(o.shape[-2:]) for o in outs] == [(16, 16), (8, 8), (4, 4), (2, 2), (1, 1)]
    torch.testing.assert_close(outs[2], torch.full_like(outs[2], -2.0))  # first extra: no ReLU
    expected = 0.0 if relu else -2.0
    for out in outs[3:]:
        torch.testing.assert_close(out, torch.full_like(out, expected))


def test_relu_flag_no_effect_with_single_extra_level():
    torch.manual_seed(0)
    a = FPN([4, 8, 16], out_channels=8, start_level=1, num_outs=3, relu_before_extra_convs=True)
    b = FPN([4, 8, 16], out_channels=8, start_level=1, num_outs=3, relu_before_extra_convs=False)
    b.load_state_dict(a.state_dict())
    inputs = [torch.randn(1, c, s, s) for c, s in zip([4, 8, 16], [16, 8, 4], strict=True)]
    with torch.no_grad():
        for x, y in zip(a(inputs), b(inputs), strict=True):
            torch.testing.assert_close(x, y)


def test_no_extra_levels_and_gradients():
    fpn = FPN([4, 8], out_channels=4, start_level=0, num_outs=2)
    assert len(fpn.fpn_convs) == 2
    inputs = [torch.randn(1, 4, 8, 8, requires_grad=True), torch.randn(1, 8, 4, 4, requires_grad=True)]
    sum(o.sum() for o in fpn(inputs)).backward()
    assert all(x.grad is not None for x in inputs)
    assert all(p.grad is not None for p in fpn.parameters())
    assert all(isinstance(m, nn.Conv2d) for m in [*fpn.lateral_convs, *fpn.fpn_convs])


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"in_channels": []}, "in_channels"),
        ({"in_channels": [8, 0]}, "in_channels"),
        ({"in_channels": [8, 16], "start_level": 2}, "start_level"),
        ({"in_channels": [8, 16, 32], "num_outs": 1}, "num_outs"),
        ({"in_channels": [8, 16], "out_channels": 0}, "out_channels"),
    ],
)
def test_bad_arguments(kwargs, argument):
    with pytest.raises(ValueError, match=argument):
        FPN(**kwargs)


def test_wrong_number_of_inputs():
    with pytest.raises(ValueError, match="inputs"):
        FPN([4, 8], out_channels=4)([torch.randn(1, 4, 8, 8)])
