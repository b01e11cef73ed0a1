"""ResNet backbone: shapes, torchvision-compatible names, FrozenBatchNorm2d, freezing, stride styles, DCN."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from detr3d.datasets.sample import NORMALIZATIONS, resolve_normalization
from detr3d.models.backbone import FrozenBatchNorm2d, ResNet
from detr3d.models.dcn import ModulatedDeformConv2dPack

# torchvision.models.resnet as documented: (block, blocks per stage) and published parameter counts (with fc).
TV_ARCH = {
    18: ("basic", [2, 2, 2, 2]),
    34: ("basic", [3, 4, 6, 3]),
    50: ("bottle", [3, 4, 6, 3]),
    101: ("bottle", [3, 4, 23, 3]),
}
TV_PARAMS = {18: 11_689_512, 34: 21_797_672, 50: 25_557_032, 101: 44_549_160}
CHANNELS = {
    18: [64, 128, 256, 512],
    34: [64, 128, 256, 512],
    50: [256, 512, 1024, 2048],
    101: [256, 512, 1024, 2048],
}


def torchvision_shapes(depth: int) -> dict[str, tuple[int, ...]]:
    """Key -> shape of a torchvision ``resnet{depth}`` state dict, written from the architecture, not the code."""
    kind, blocks = TV_ARCH[depth]
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(name: str, c: int) -> None:
        for suffix in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.{suffix}"] = (c,)
        shapes[f"{name}.num_batches_tracked"] = ()

    shapes["conv1.weight"] = (64, 3, 7, 7)
    bn("bn1", 64)
    inplanes = 64
    for s, n in enumerate(blocks):
        planes = 64 * 2**s
        out = planes if kind == "basic" else 4 * planes
        for b in range(n):
            p = f"layer{s + 1}.{b}"
            if kind == "basic":
                convs = [(inplanes, planes, 3), (planes, planes, 3)]
            else:
                convs = [(inplanes, planes, 1), (planes, planes, 3), (planes, out, 1)]
            for k, (cin, cout, ks) in enumerate(convs, start=1):
                shapes[f"{p}.conv{k}.weight"] = (cout, cin, ks, ks)
                bn(f"{p}.bn{k}", cout)
            if b == 0 and (s > 0 or inplanes != out):
                shapes[f"{p}.downsample.0.weight"] = (out, inplanes, 1, 1)
                bn(f"{p}.downsample.1", out)
            inplanes = out
    shapes["fc.weight"] = (1000, inplanes)
    shapes["fc.bias"] = (1000,)
    return shapes


def meta_resnet(depth: int, **kwargs) -> ResNet:
    with torch.device("meta"):
        return ResNet(depth, **kwargs)


def test_key_generator_matches_published_torchvision_counts():
    for depth, total in TV_PARAMS.items():
        shapes = torchvision_shapes(depth)
        learnable = [k for k in shapes if k.endswith(("weight", "bias")) and "running" not in k]
        assert sum(torch.Size(shapes[k]).numel() for k in learnable) == total


@pytest.mark.parametrize("depth", [18, 34, 50, 101])
def test_parameter_names_and_counts(depth):
    sd = meta_resnet(depth, norm="batch").state_dict()
    expected = {k: v for k, v in torchvision_shapes(depth).items() if not k.startswith("fc.")}
    assert {k: tuple(v.shape) for k, v in sd.items()} == expected
    fc = 1000 * CHANNELS[depth][-1] + 1000
    assert sum(p.numel() for p in meta_resnet(depth, norm="batch").parameters()) == TV_PARAMS[depth] - fc
    frozen = meta_resnet(depth, norm="frozen")
    assert set(frozen.state_dict()) == {k for k in expected if not k.endswith("num_batches_tracked")}
    assert all(".bn" not in n and "downsample.1" not in n for n, _ in frozen.named_parameters())


@pytest.mark.parametrize("depth", [18, 34, 50, 101])
@pytest.mark.parametrize("norm", ["frozen", "batch"])
def test_torchvision_state_dict_loads_strict(depth, norm):
    # keys and shapes for every depth (meta: no memory), including fc.* and num_batches_tracked entries
    sd = {k: torch.empty(s, device="meta") for k, s in torchvision_shapes(depth).items()}
    meta_resnet(depth, norm=norm).load_state_dict(sd, strict=True, assign=True)


def test_torchvision_state_dict_values_are_copied():
    g = torch.Generator().manual_seed(0)
    sd = {}
    for k, s in torchvision_shapes(18).items():
        sd[k] = torch.tensor(7) if s == () else torch.rand(s, generator=g) + 0.5
    model = ResNet(18)
    model.load_state_dict(sd, strict=True)
    got = model.state_dict()
    assert "fc.weight" not in got and "bn1.num_batches_tracked" not in got
    for k, v in got.items():
        torch.testing.assert_close(v, sd[k], rtol=0, atol=0)


def test_strict_load_still_rejects_other_unexpected_keys():
    sd = {k: torch.empty(s, device="meta") for k, s in torchvision_shapes(18).items()}
    sd["head.weight"] = torch.empty(3, device="meta")
    with pytest.raises(RuntimeError, match="head.weight"):
        meta_resnet(18).load_state_dict(sd, strict=True, assign=True)


def test_frozen_and_batch_state_dicts_interchange():
    batch, frozen = ResNet(18, norm="batch"), ResNet(18, norm="frozen")
    frozen.load_state_dict(batch.state_dict(), strict=True)
    batch.load_state_dict(frozen.state_dict(), strict=True)


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_forward_shapes_and_strides(depth):
    model = ResNet(depth).eval()
    with torch.no_grad():
        feats = model(torch.randn(1, 3, 64, 96))
    assert model.out_channels == CHANNELS[depth]
    assert [tuple(f.shape) for f in feats] == [
        (1, c, 64 // s, 96 // s) for c, s in zip(CHANNELS[depth], (4, 8, 16, 32), strict=True)
    ]


def test_forward_r101_meta_and_tiny():
    model = meta_resnet(101, style="caffe")
    feats = model(torch.empty(2, 3, 64, 96, device="meta"))
    assert [tuple(f.shape) for f in feats] == [
        (2, c, 64 // s, 96 // s) for c, s in zip(CHANNELS[101], (4, 8, 16, 32), strict=True)
    ]
    with torch.no_grad():
        out = ResNet(101).eval()(torch.randn(1, 3, 32, 32))
    assert [tuple(f.shape[1:]) for f in out] == [(256, 8, 8), (512, 4, 4), (1024, 2, 2), (2048, 1, 1)]
    assert all(torch.isfinite(f).all() for f in out)


def test_odd_input_rounds_up():
    with torch.no_grad():
        feats = ResNet(18).eval()(torch.randn(1, 3, 58, 90))
    assert [tuple(f.shape[-2:]) for f in feats] == [(15, 23), (8, 12), (4, 6), (2, 3)]


def test_out_indices_subset():
    model = meta_resnet(50, out_indices=(3, 1))
    assert model.out_indices == (1, 3) and model.out_channels == [512, 2048]
    feats = model(torch.empty(1, 3, 64, 64, device="meta"))
    assert [tuple(f.shape) for f in feats] == [(1, 512, 8, 8), (1, 2048, 2, 2)]


def test_frozen_batchnorm_matches_batchnorm_eval():
    g = torch.Generator().manual_seed(1)
    bn = nn.BatchNorm2d(5, eps=1e-3)
    with torch.no_grad():
        bn.weight.copy_(torch.randn(5, generator=g))
        bn.bias.copy_(torch.randn(5, generator=g))
        bn.running_mean.copy_(torch.randn(5, generator=g))
        bn.running_var.copy_(torch.rand(5, generator=g) + 0.1)
    bn.eval()
    frozen = FrozenBatchNorm2d(5, eps=1e-3)
    frozen.load_state_dict(bn.state_dict(), strict=True)  # carries num_batches_tracked
    x = torch.randn(2, 5, 4, 3, generator=g)
    torch.testing.assert_close(frozen(x), bn(x))
    assert list(frozen.parameters()) == []
    assert sorted(dict(frozen.named_buffers())) == ["bias", "running_mean", "running_var", "weight"]


@pytest.mark.parametrize("frozen_stages", [-1, 0, 1, 2, 4])
def test_frozen_stages_requires_grad(frozen_stages):
    model = meta_resnet(50, frozen_stages=frozen_stages, norm="batch")
    prefixes = (
        [] if frozen_stages < 0 else ["conv1.", "bn1."] + [f"layer{i}." for i in range(1, frozen_stages + 1)]
    )
    for name, p in model.named_parameters():
        assert p.requires_grad == (not name.startswith(tuple(prefixes))), name


def test_frozen_parameters_get_no_gradient():
    torch.manual_seed(0)
    model = ResNet(18, frozen_stages=2, norm="batch", norm_eval=False)
    sum(f.sum() for f in model(torch.randn(2, 3, 64, 64))).backward()
    for name, p in model.named_parameters():
        if name.startswith(("conv1.", "bn1.", "layer1.", "layer2.")):
            assert p.grad is None, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_train_mode_keeps_frozen_and_norm_eval():
    model = ResNet(18, frozen_stages=1, norm="batch", norm_eval=False).train()
    assert not model.bn1.training and not model.layer1.training and not model.layer1[0].bn1.training
    assert model.layer2.training and model.layer2[0].bn1.training
    before = model.layer1[0].bn1.running_mean.clone()
    model(torch.randn(2, 3, 32, 32))
    torch.testing.assert_close(model.layer1[0].bn1.running_mean, before)  # frozen stage stats untouched

    model = ResNet(18, frozen_stages=-1, norm="batch", norm_eval=True).train()
    assert model.training and model.layer4.training and model.conv1.weight.requires_grad
    assert not any(m.training for m in model.modules() if isinstance(m, nn.BatchNorm2d))
    model.eval()
    assert not any(m.training for m in model.modules())


def test_caffe_vs_pytorch_stride_placement():
    pt, caffe = meta_resnet(50, style="pytorch"), meta_resnet(50, style="caffe")
    for i in (2, 3, 4):
        b_pt, b_caffe = getattr(pt, f"layer{i}")[0], getattr(caffe, f"layer{i}")[0]
        assert (b_pt.conv1.stride, b_pt.conv2.stride) == ((1, 1), (2, 2))
        assert (b_caffe.conv1.stride, b_caffe.conv2.stride) == ((2, 2), (1, 1))
        assert b_pt.downsample[0].stride == b_caffe.downsample[0].stride == (2, 2)
    assert caffe.layer1[0].conv1.stride == (1, 1)
    assert pt.state_dict().keys() == caffe.state_dict().keys()
    x = torch.empty(1, 3, 64, 96, device="meta")
    assert [f.shape for f in pt(x)] == [f.shape for f in caffe(x)]
    # BasicBlock has a single place for the stride: style changes nothing
    assert meta_resnet(18, style="caffe").layer2[0].conv1.stride == (2, 2)


def test_weight_init_is_kaiming_fan_out():
    torch.manual_seed(0)
    w = ResNet(50).layer3[0].conv2.weight  # (256, 256, 3, 3): fan_out = 256 * 9
    expected = (2.0 / (256 * 9)) ** 0.5
    assert abs(w.std().item() - expected) < 0.05 * expected


def test_normalization_conventions():
    mean, std, to_bgr = NORMALIZATIONS["caffe"]
    assert (mean, std, to_bgr) == ((103.530, 116.280, 123.675), (1.0, 1.0, 1.0), True)
    mean, std, to_bgr = NORMALIZATIONS["pytorch"]
    torch.testing.assert_close(torch.tensor(mean), torch.tensor([0.485, 0.456, 0.406]) * 255)
    torch.testing.assert_close(torch.tensor(std), torch.tensor([0.229, 0.224, 0.225]) * 255)
    assert to_bgr is False


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"depth": 152}, "depth"),
        ({"depth": 18, "style": "tf"}, "style"),
        ({"depth": 18, "norm": "group"}, "norm"),
        ({"depth": 18, "out_indices": (0, 4)}, "out_indices"),
        ({"depth": 18, "out_indices": ()}, "out_indices"),
        ({"depth": 18, "frozen_stages": 5}, "frozen_stages"),
        ({"depth": 18, "stage_with_dcn": (False, False, True, True)}, "stage_with_dcn"),
        ({"depth": 50, "stage_with_dcn": (False, True, True)}, "stage_with_dcn"),
        ({"depth": 50, "stage_with_dcn": (0, 0, 1, 1)}, "stage_with_dcn"),
    ],
)
def test_bad_arguments(kwargs, argument):
    with pytest.raises(ValueError, match=argument):
        meta_resnet(**kwargs)
    with pytest.raises(ValueError, match="normalization"):
        resolve_normalization("bgr")


# ----------------------------------------------------------------------------------------------------- DCN
DETR3D_DCN = (False, False, True, True)  # the published R101 (mmdet dcn=DCNv2, fallback_on_stride=False)


def dcn_extra_shapes(depth: int, stages: tuple[bool, ...]) -> dict[str, tuple[int, ...]]:
    """mmcv ModulatedDeformConv2dPack(P, P, 3) next to each DCN conv2: conv_offset (27, P, 3, 3) and (27,)."""
    shapes = {}
    for s, n in enumerate(TV_ARCH[depth][1]):
        if stages[s]:
            planes = 64 * 2**s
            for b in range(n):
                shapes[f"layer{s + 1}.{b}.conv2.conv_offset.weight"] = (27, planes, 3, 3)
                shapes[f"layer{s + 1}.{b}.conv2.conv_offset.bias"] = (27,)
    return shapes


@pytest.mark.parametrize("depth", [50, 101])
def test_dcn_state_dict_adds_exactly_the_conv_offset_keys(depth):
    sd = meta_resnet(depth, norm="batch", style="caffe", stage_with_dcn=DETR3D_DCN).state_dict()
    extra = dcn_extra_shapes(depth, DETR3D_DCN)
    assert len(extra) == 2 * (TV_ARCH[depth][1][2] + TV_ARCH[depth][1][3])
    expected = {k: v for k, v in torchvision_shapes(depth).items() if not k.startswith("fc.")} | extra
    assert {k: tuple(v.shape) for k, v in sd.items()} == expected
    if depth == 101:  # 23 + 3 DCN convs, 256 and 512 planes
        assert len(extra) == 2 * 26
        assert sd["layer3.22.conv2.conv_offset.weight"].shape == (27, 256, 3, 3)
        assert sd["layer4.2.conv2.conv_offset.weight"].shape == (27, 512, 3, 3)
        assert "layer3.0.conv2.bias" not in sd and "layer2.0.conv2.conv_offset.weight" not in sd
    n_params = sum(
        p.numel() for p in meta_resnet(depth, norm="batch", stage_with_dcn=DETR3D_DCN).parameters()
    )
    fc = 1000 * CHANNELS[depth][-1] + 1000
    assert n_params == TV_PARAMS[depth] - fc + sum(torch.Size(v).numel() for v in extra.values())


def test_dcn_checkpoint_keys_load_strict():
    shapes = {k: v for k, v in torchvision_shapes(101).items() if not k.startswith("fc.")}
    sd = {k: torch.empty(s, device="meta") for k, s in (shapes | dcn_extra_shapes(101, DETR3D_DCN)).items()}
    meta_resnet(101, style="caffe", stage_with_dcn=DETR3D_DCN).load_state_dict(sd, strict=True, assign=True)
    with pytest.raises(RuntimeError, match="conv_offset"):  # a plain ResNet checkpoint lacks the offsets
        meta_resnet(101, style="caffe", stage_with_dcn=DETR3D_DCN).load_state_dict(
            {k: v for k, v in sd.items() if "conv_offset" not in k}, strict=True, assign=True
        )


@pytest.mark.parametrize("style", ["pytorch", "caffe"])
def test_dcn_blocks_and_stride_placement(style):
    model = meta_resnet(50, style=style, stage_with_dcn=DETR3D_DCN)
    for i, dcn in enumerate(DETR3D_DCN, start=1):
        for j, block in enumerate(getattr(model, f"layer{i}")):
            assert isinstance(block.conv2, ModulatedDeformConv2dPack) == dcn
            assert isinstance(block.conv2, nn.Conv2d) != dcn
            stride = (2, 2) if (style == "pytorch" and j == 0 and i > 1) else (1, 1)
            assert block.conv2.stride == stride, (i, j)  # fallback_on_stride=False: the strided block too
            if dcn:
                c2 = block.conv2
                assert c2.conv_offset.stride == stride and c2.padding == (1, 1) and c2.dilation == (1, 1)
                assert c2.deform_groups == 1 and c2.bias is None
    feats = model(torch.empty(1, 3, 64, 96, device="meta"))
    assert [tuple(f.shape) for f in feats] == [
        (1, c, 64 // s, 96 // s) for c, s in zip(CHANNELS[50], (4, 8, 16, 32), strict=True)
    ]


def test_dcn_init_kaiming_weight_and_zero_offsets():
    torch.manual_seed(0)
    model = ResNet(50, stage_with_dcn=DETR3D_DCN)
    w = model.layer3[0].conv2.weight  # (256, 256, 3, 3): kaiming fan_out as the plain conv2
    expected = (2.0 / (256 * 9)) ** 0.5
    assert abs(w.std().item() - expected) < 0.05 * expected
    for m in model.modules():
        if isinstance(m, ModulatedDeformConv2dPack):
            assert (m.conv_offset.weight == 0).all() and (m.conv_offset.bias == 0).all()
    # switching DCN on changes nothing else: a plain model's init is as before (same RNG stream)
    torch.manual_seed(0)
    a = ResNet(50).state_dict()
    torch.manual_seed(0)
    b = ResNet(50, stage_with_dcn=(False,) * 4).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_dcn_resnet_with_zero_offsets_is_plain_resnet_with_half_conv2():
    """Zero conv_offset: offsets 0 and mask sigmoid(0) = 0.5, so each DCN conv2 is 0.5 x the plain conv2;
    with large mask logits (mask 1) it is the plain conv2."""
    torch.manual_seed(1)
    dcn = ResNet(50, norm="batch", stage_with_dcn=DETR3D_DCN).double().eval()
    plain = ResNet(50, norm="batch").double().eval()
    with torch.no_grad():  # non-trivial statistics so the halving cannot be absorbed
        for m in dcn.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2)
                m.bias.normal_(0, 0.1)
    sd = dcn.state_dict()
    x = torch.randn(1, 3, 64, 64, dtype=torch.float64)
    with torch.no_grad():
        out_dcn = dcn(x)
        halved = {
            k: (0.5 * v if k.startswith(("layer3.", "layer4.")) and k.endswith("conv2.weight") else v)
            for k, v in sd.items()
            if "conv_offset" not in k
        }
        plain.load_state_dict(halved, strict=True)
        out_half = plain(x)
        plain.load_state_dict({k: v for k, v in sd.items() if "conv_offset" not in k}, strict=True)
        out_plain = plain(x)
        for m in dcn.modules():
            if isinstance(m, ModulatedDeformConv2dPack):
                m.conv_offset.bias[18:] = 60.0
        out_mask1 = dcn(x)
    for a, b in zip(out_dcn, out_half, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    assert not torch.allclose(out_dcn[3], out_plain[3])
    for a, b in zip(out_mask1, out_plain, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("frozen_stages", [2, 3, 4])
def test_dcn_frozen_stages(frozen_stages):
    model = meta_resnet(50, frozen_stages=frozen_stages, stage_with_dcn=DETR3D_DCN)
    for name, p in model.named_parameters():
        stage = int(name[5]) if name.startswith("layer") else 0
        assert p.requires_grad == (stage > frozen_stages), name
    assert any("conv_offset" in n for n, _ in model.named_parameters())


def test_dcn_parameters_get_gradients():
    torch.manual_seed(2)
    model = ResNet(50, frozen_stages=1, out_indices=(3,), stage_with_dcn=DETR3D_DCN)
    model(torch.randn(1, 3, 64, 64))[0].square().sum().backward()
    for name, p in model.named_parameters():
        if ".conv2." in name and name.startswith(("layer3.", "layer4.")):
            assert p.grad is not None and p.grad.abs().sum() > 0, name
