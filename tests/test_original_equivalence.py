"""A published DETR3D checkpoint runs here exactly: the original network (tests/original_detr3d.py, written from
WangYueFt/detr3d + mmcv 1.x + mmdet 2.x, independent of this package) against ``detr3d convert-checkpoint`` +
``detr3d.load_model`` on the same random original weights and the same 6-camera input, in float64.

First self-checks of the oracle (each can fail): its feature_sampling against a hand projection, its DCNv2
against hand-computed taps and plain convolutions, its VoVNet OSA module against a hand-written conv / BN /
ReLU / eSE chain and its V-99 output strides and channels, its decoder against a brute-force sort, its key
names. Then the equivalence, per decoder layer and after decoding, for a plain ResNet-50 (pytorch style), the
published ResNet-101-DCN (caffe style) and the published VoVNet-99 (DD3D's V-99-eSE, BGR mean / std)
configuration.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import pytest
import torch
import torch.nn.functional as F
from original_detr3d import (  # tests/ is on sys.path
    IMG_NORM_CAFFE,
    IMG_NORM_VOVNET,
    ORIGINAL_CLASSES,
    PC_RANGE,
    POST_CENTER_RANGE,
    R50,
    R101_DCN,
    VOVNET99,
    _dcn_pack,
    _osa_module,
    _vovnet,
    config_from_state_dict,
    feature_sampling,
    modulated_deform_conv2d,
    original_decode,
    original_forward,
    random_original_state_dict,
)

import detr3d
from detr3d.boxes import decode_code, decode_predictions
from detr3d.classes import CLASSES
from detr3d.cli import main
from detr3d.datasets.rig import camera_rig

DT = torch.float64

# ------------------------------------------------------------------------------ oracle: feature_sampling


def _pinhole(focal: float, image: tuple[int, int]) -> torch.Tensor:
    """(1, 1, 4, 4): camera at the lidar origin looking along +x; u = f * (-y) / x + W/2, v = f * (-z) / x + H/2."""
    to_cam = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=DT)
    K = torch.eye(4, dtype=DT)
    K[0, 0] = K[1, 1] = focal
    K[0, 2], K[1, 2] = image[1] / 2, image[0] / 2
    return (K @ to_cam)[None, None]


def _normalise(points_m: torch.Tensor) -> torch.Tensor:
    lo, hi = torch.tensor(PC_RANGE[:3], dtype=DT), torch.tensor(PC_RANGE[3:], dtype=DT)
    return (points_m - lo) / (hi - lo)


def test_feature_sampling_matches_a_hand_projection():
    image, feat_hw, focal = (64, 128), (8, 16), 100.0
    # a feature that is linear in the feature-map pixel coordinates: bilinear sampling reproduces it exactly
    a, b, c = 0.7, -1.3, 2.0
    ys, xs = torch.meshgrid(
        torch.arange(feat_hw[0], dtype=DT), torch.arange(feat_hw[1], dtype=DT), indexing="ij"
    )
    feat = torch.stack((a * xs + b * ys + c, xs * 0 + 5.0))[None, None]  # (1, 1, 2, 8, 16)
    points = torch.tensor([[20.0, -3.0, 1.5], [20.0, 0.0, 0.0], [-20.0, 1.0, 0.0], [5.0, 9.0, 0.0]], dtype=DT)
    ref3d, sampled, mask = feature_sampling(
        [feat, feat], _normalise(points)[None], PC_RANGE, _pinhole(focal, image), image
    )
    assert sampled.shape == (1, 2, 4, 1, 1, 2) and mask.shape == (1, 1, 4, 1, 1, 1)
    torch.testing.assert_close(ref3d[0], _normalise(points), rtol=0, atol=0)
    x, y, z = points[0]
    u, v = focal * (-y) / x + image[1] / 2, focal * (-z) / x + image[0] / 2  # (79, 24.5)
    fx, fy = u / image[1] * feat_hw[1] - 0.5, v / image[0] * feat_hw[0] - 0.5  # align_corners=False
    expected = a * fx + b * fy + c
    assert sampled[0, 0, 0, 0, 0, 0].item() == pytest.approx(expected.item(), abs=1e-12)
    assert sampled[0, 1, 0, 0, 0, 1].item() == pytest.approx(5.0, abs=1e-12)
    # the image centre; behind the camera (depth < eps); off the right edge (u = 100 * -9 / 5 + 64 < 0)
    assert mask[0, 0, :, 0, 0, 0].tolist() == [True, True, False, False]
    assert sampled[0, 0, 1, 0, 0, 0].item() == pytest.approx(a * 7.5 + b * 3.5 + c, abs=1e-12)


# ------------------------------------------------------------------------------------ oracle: DCNv2


def test_modulated_deform_conv_zero_offsets_is_a_convolution():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 7, 9, generator=gen, dtype=DT)
    w = torch.randn(4, 3, 3, 3, generator=gen, dtype=DT)
    for stride in (1, 2):
        ref = F.conv2d(x, w, None, stride, 1)
        off = torch.zeros(2, 18, *ref.shape[2:], dtype=DT)
        out = modulated_deform_conv2d(x, off, torch.ones(2, 9, *ref.shape[2:], dtype=DT), w, None, stride, 1)
        torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    # integer offsets: every tap reads one row down and one column left; zero outside the image
    off = torch.zeros(2, 18, 7, 9, dtype=DT)
    off[:, 0::2], off[:, 1::2] = 1.0, -1.0
    # output (h, w), tap (i, j) reads x[h - 1 + i + 1, w - 1 + j - 1] = P[h + i + 2, w + j], P = x padded by 2
    window = F.pad(x, (2, 2, 2, 2))[:, :, 2:, : 9 + 2]
    out = modulated_deform_conv2d(x, off, torch.full((2, 9, 7, 9), 0.5, dtype=DT), w, None, 1, 1)
    torch.testing.assert_close(out, 0.5 * F.conv2d(window, w), rtol=1e-12, atol=1e-12)


def test_modulated_deform_conv_fractional_taps_by_hand():
    x = torch.arange(25, dtype=DT).view(1, 1, 5, 5) ** 1.5
    w = torch.zeros(1, 1, 3, 3, dtype=DT)
    w[0, 0, 1, 1] = 1.0  # the centre tap only (k = 4: offset channels 8 (h), 9 (w), mask channel 4)
    off = torch.zeros(1, 18, 5, 5, dtype=DT)
    mask = torch.ones(1, 9, 5, 5, dtype=DT)
    off[0, 8, 2, 2], off[0, 9, 2, 2], mask[0, 4, 2, 2] = 0.3, -0.6, 0.8  # reads (2.3, 1.4)
    off[0, 8, 0, 3], off[0, 9, 0, 3] = -0.5, 0.0  # reads (-0.5, 3): half of row 0, half zero padding
    off[0, 8, 4, 0], off[0, 9, 4, 0] = 0.0, -1.0  # reads (4, -1): on the -1 border, 0
    out = modulated_deform_conv2d(x, off, mask, w)
    X = x[0, 0]
    expected = 0.8 * (0.7 * 0.6 * X[2, 1] + 0.7 * 0.4 * X[2, 2] + 0.3 * 0.6 * X[3, 1] + 0.3 * 0.4 * X[3, 2])
    assert out[0, 0, 2, 2].item() == pytest.approx(expected.item(), rel=1e-12)
    assert out[0, 0, 0, 3].item() == pytest.approx(0.5 * X[0, 3].item(), rel=1e-12)
    assert out[0, 0, 4, 0].item() == 0.0
    assert out[0, 0, 1, 1].item() == pytest.approx(X[1, 1].item(), rel=1e-12)


def test_dcn_pack_splits_offsets_and_mask_as_mmcv():
    """ModulatedDeformConv2dPack: zero conv_offset -> offsets 0 and masks sigmoid(0) = 1/2 (half a plain conv);
    then only the last 9 channels (mask logits) move the mask, the first 18 the taps."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(1, 4, 6, 6, generator=gen, dtype=DT)
    w = torch.randn(5, 4, 3, 3, generator=gen, dtype=DT)
    sd = {"c.weight": w, "c.conv_offset.weight": torch.zeros(27, 4, 3, 3, dtype=DT)}
    sd["c.conv_offset.bias"] = torch.zeros(27, dtype=DT)
    torch.testing.assert_close(_dcn_pack(x, sd, "c", 1, None), 0.5 * F.conv2d(x, w, None, 1, 1))
    sd["c.conv_offset.bias"] = torch.cat((torch.zeros(18, dtype=DT), torch.full((9,), 30.0, dtype=DT)))
    torch.testing.assert_close(_dcn_pack(x, sd, "c", 1, None), F.conv2d(x, w, None, 1, 1))
    sd["c.conv_offset.bias"] = torch.cat(
        (torch.ones(9, dtype=DT), torch.zeros(9, dtype=DT), torch.full((9,), 30.0, dtype=DT))
    )
    # o1 = the first 9 channels = (h, w) of taps 0..3 and h of tap 4: every one of them shifts by +1
    off = torch.zeros(1, 18, 6, 6, dtype=DT)
    off[:, :9] = 1.0
    ref = modulated_deform_conv2d(x, off, torch.ones(1, 9, 6, 6, dtype=DT), w)
    torch.testing.assert_close(_dcn_pack(x, sd, "c", 1, None), ref, rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------------- oracle: VoVNet


def _hand_bn(x: torch.Tensor, w, b, mean, var, eps: float = 1e-5) -> torch.Tensor:
    """Eval-mode BatchNorm2d written out: (x - running_mean) / sqrt(running_var + eps) * weight + bias."""
    shape = (1, -1, 1, 1)
    return (x - mean.view(shape)) / torch.sqrt(var.view(shape) + eps) * w.view(shape) + b.view(shape)


@pytest.mark.parametrize("identity", [False, True])
def test_osa_module_matches_a_hand_written_chain(identity):
    """One OSA module (2 layers, stage_ch 2, concat_ch 4) on a 2 x 4 x 5 x 6 input, against conv -> BN -> ReLU
    twice, the concat of input and both outputs -> 1x1 conv -> BN -> ReLU, x * clamp((fc(mean) + 3) / 6, 0, 1)
    and (identity) + input; the fc biases put one gate at 0, one at 1 and two inside."""
    gen = torch.Generator().manual_seed(4)

    def rnd(*shape, low=-1.0, high=1.0):
        return torch.rand(*shape, generator=gen, dtype=DT) * (high - low) + low

    cin, stage, out = 4, 2, 4
    x = rnd(2, cin, 5, 6, low=-2.0, high=2.0)
    sd, bns = {}, {}
    name, p = "OSA3_2", "img_backbone.stage3.OSA3_2"
    units = [(f"{p}.layers.0.{name}_0", stage, cin, 3), (f"{p}.layers.1.{name}_1", stage, stage, 3)]
    units.append((f"{p}.concat.{name}_concat", out, cin + 2 * stage, 1))
    for unit, o, i, k in units:
        sd[unit + "/conv.weight"] = rnd(o, i, k, k)
        bn = (rnd(o, low=0.5, high=1.5), rnd(o), rnd(o), rnd(o, low=0.5, high=2.0))
        bns[unit] = bn
        for field, value in zip(("weight", "bias", "running_mean", "running_var"), bn, strict=True):
            sd[f"{unit}/norm.{field}"] = value
    sd[p + ".ese.fc.weight"] = rnd(out, out, 1, 1, low=-0.05, high=0.05)
    sd[p + ".ese.fc.bias"] = torch.tensor([-5.0, 5.0, 0.4, -1.1], dtype=DT)

    def unit(inp, u, pad):
        return torch.clamp(_hand_bn(F.conv2d(inp, sd[u + "/conv.weight"], padding=pad), *bns[u]), min=0)

    y1 = unit(x, units[0][0], 1)
    y2 = unit(y1, units[1][0], 1)
    c = unit(torch.cat((x, y1, y2), 1), units[2][0], 0)
    pooled = c.mean(dim=(2, 3))  # (2, 4)
    gate = torch.clamp(
        (pooled @ sd[p + ".ese.fc.weight"][:, :, 0, 0].T + sd[p + ".ese.fc.bias"] + 3) / 6, 0, 1
    )
    expected = c * gate[:, :, None, None] + (x if identity else 0.0)
    trace: dict = {}
    got = _osa_module(x, sd, p, name, 2, identity, trace)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    assert gate[:, 0].eq(0).all() and gate[:, 1].eq(1).all() and ((gate[:, 2:] > 0) & (gate[:, 2:] < 1)).all()
    assert trace["ese_gate_open"] == [0.5]


@functools.cache
def _random_state(name: str) -> dict[str, torch.Tensor]:
    """The random original weights of a case (shared by the tests that need them; nobody mutates them)."""
    return random_original_state_dict(CASES[name], seed=11)


@pytest.mark.slow
def test_vovnet99_keys_strides_and_channels():
    """The V-99-eSE state dict (626 tensors, 69,523,520 parameters, as the original module has) and its stage
    outputs' shapes (strides 4, 8, 16, 32; channels 256, 512, 768, 1024; the ceil-mode pooling's sizes)."""
    sd = _random_state("vovnet99")
    backbone = {k: v for k, v in sd.items() if k.startswith("img_backbone.")}
    assert len(backbone) == 626
    buffers = ("running_mean", "running_var", "num_batches_tracked")
    assert sum(v.numel() for k, v in backbone.items() if not k.endswith(buffers)) == 69_523_520
    shapes = {
        "stem.stem_1/conv.weight": (64, 3, 3, 3),
        "stem.stem_3/conv.weight": (128, 64, 3, 3),
        "stem.stem_3/norm.num_batches_tracked": (),
        "stage2.OSA2_1.layers.0.OSA2_1_0/conv.weight": (128, 128, 3, 3),
        "stage2.OSA2_1.concat.OSA2_1_concat/conv.weight": (256, 768, 1, 1),
        "stage2.OSA2_1.ese.fc.weight": (256, 256, 1, 1),
        "stage2.OSA2_1.ese.fc.bias": (256,),
        "stage3.OSA3_1.layers.0.OSA3_1_0/conv.weight": (160, 256, 3, 3),
        "stage3.OSA3_2.layers.4.OSA3_2_4/norm.running_var": (160,),
        "stage3.OSA3_3.concat.OSA3_3_concat/conv.weight": (512, 512 + 5 * 160, 1, 1),
        "stage4.OSA4_9.concat.OSA4_9_concat/norm.running_mean": (768,),
        "stage5.OSA5_1.layers.0.OSA5_1_0/conv.weight": (224, 768, 3, 3),
        "stage5.OSA5_3.ese.fc.weight": (1024, 1024, 1, 1),
    }
    for key, shape in shapes.items():
        assert tuple(sd["img_backbone." + key].shape) == shape, key
    assert not [k for k in backbone if "Pooling" in k or "conv_reduction" in k or "layers.5." in k]
    assert sum(k.endswith(".ese.fc.bias") for k in backbone) == 1 + 3 + 9 + 3
    assert sum(k.endswith("/norm.num_batches_tracked") for k in backbone) == 3 + 16 * 6
    neck = {k: tuple(v.shape) for k, v in sd.items() if k.startswith("img_neck.")}
    assert len(neck) == 16 and "img_neck.fpn_convs.4.conv.weight" not in neck
    assert [neck[f"img_neck.lateral_convs.{i}.conv.weight"][1] for i in range(4)] == [256, 512, 768, 1024]
    assert config_from_state_dict(sd) == CASES["vovnet99"]
    # a 68 x 96 image: stage 2 is 17 x 24, so the Pooling's padding 0 (17 -> 8, not 9 as padding 1 would
    # give) and its ceil_mode (8 -> 4 -> 2, not 3 -> 1) both show; 928 x 1600 gives 232 x 400 ... 29 x 50
    double = {k: (v.double() if v.is_floating_point() else v) for k, v in backbone.items()}
    image = torch.randn(1, 3, 68, 96, generator=torch.Generator().manual_seed(5), dtype=DT)
    outs = _vovnet(image, double, None)
    assert [tuple(o.shape[1:]) for o in outs] == [(256, 17, 24), (512, 8, 12), (768, 4, 6), (1024, 2, 3)]


# ------------------------------------------------------------------------------------ oracle: decode


def test_decode_matches_a_brute_force_sort():
    gen = torch.Generator().manual_seed(2)
    B, Q, K = 2, 50, 10
    cls = torch.randn(B, Q, K, generator=gen, dtype=DT) * 3
    box = torch.randn(B, Q, 10, generator=gen, dtype=DT)
    box[..., [0, 1]] *= 15  # well inside post_center_range (+-61.2 m) but for the two below
    box[0, 3, 0] = 70.0  # outside post_center_range in x
    box[1, 7, 4] = -10.5  # outside in z
    decoded = original_decode(cls, box, max_num=120)
    for b in range(B):
        scored = sorted(
            ((torch.sigmoid(cls[b, q, c]).item(), q, c) for q in range(Q) for c in range(K)), reverse=True
        )
        kept = [(s, q, c) for s, q, c in scored[:120] if not (b == 0 and q == 3) and not (b == 1 and q == 7)]
        d = decoded[b]
        assert d.query.tolist() == [q for _, q, _ in kept]
        assert d.labels.tolist() == [c for _, _, c in kept]
        torch.testing.assert_close(
            d.scores, torch.tensor([s for s, _, _ in kept], dtype=DT), rtol=1e-15, atol=0
        )
        code = box[b, d.query]
        expected = torch.stack(
            (
                code[:, 0],
                code[:, 1],
                code[:, 4],
                code[:, 2].exp(),
                code[:, 3].exp(),
                code[:, 5].exp(),
                torch.atan2(code[:, 6], code[:, 7]),
                code[:, 8],
                code[:, 9],
            ),
            1,
        )
        torch.testing.assert_close(d.bboxes, expected, rtol=0, atol=0)


@pytest.mark.slow
def test_random_dcn_offsets_are_realistic():
    """The random R101-DCN weights move the taps by about a pixel and masks away from 1/2 (else the DCN
    equivalence below could not tell DCNv2 from a plain or half-weighted convolution)."""
    config = dataclasses.replace(R101_DCN, embed_dims=64, num_query=10, num_layers=1)
    state = random_original_state_dict(config, seed=11)
    gen = torch.Generator().manual_seed(0)
    mean = torch.tensor((103.530, 116.280, 123.675), dtype=DT).view(1, 1, 3, 1, 1)
    imgs = torch.rand(1, 6, 3, 64, 96, generator=gen, dtype=DT) * 255.0 - mean  # caffe-normalised
    lidar2img = torch.from_numpy(camera_rig(image_size=(64, 96)).lidar2img)[None]
    trace: dict = {}
    original_forward(state, imgs, lidar2img, (64, 96), config, trace=trace)
    offsets = torch.tensor(trace["dcn_offset_std"])
    masks = torch.tensor(trace["dcn_mask_mean"])
    assert len(offsets) == 26
    assert 0.4 < offsets.median() < 1.5 and offsets.min() > 0.2 and offsets.max() < 3.0, offsets
    assert ((masks - 0.5).abs() > 0.02).float().mean() > 0.5 and masks.min() > 0.1 and masks.max() < 0.9, (
        masks
    )


# ------------------------------------------------------------------------------- oracle: key naming


def test_random_state_dict_has_the_published_key_scheme():
    sd = random_original_state_dict(R101_DCN, seed=0)
    shapes = {
        "img_backbone.conv1.weight": (64, 3, 7, 7),
        "img_backbone.bn1.num_batches_tracked": (),
        "img_backbone.layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "img_backbone.layer3.0.conv2.conv_offset.weight": (27, 256, 3, 3),
        "img_backbone.layer3.22.conv2.conv_offset.bias": (27,),
        "img_backbone.layer4.2.conv2.weight": (512, 512, 3, 3),
        "img_backbone.layer4.2.bn3.running_var": (2048,),
        "img_neck.lateral_convs.2.conv.weight": (256, 2048, 1, 1),
        "img_neck.fpn_convs.3.conv.bias": (256,),
        "pts_bbox_head.code_weights": (10,),
        "pts_bbox_head.query_embedding.weight": (900, 512),
        "pts_bbox_head.transformer.reference_points.weight": (3, 256),
        "pts_bbox_head.transformer.decoder.layers.5.attentions.0.attn.in_proj_weight": (768, 256),
        "pts_bbox_head.transformer.decoder.layers.0.attentions.1.attention_weights.weight": (24, 256),
        "pts_bbox_head.transformer.decoder.layers.0.attentions.1.position_encoder.4.bias": (256,),
        "pts_bbox_head.transformer.decoder.layers.0.ffns.0.layers.0.0.weight": (512, 256),
        "pts_bbox_head.transformer.decoder.layers.0.ffns.0.layers.1.weight": (256, 512),
        "pts_bbox_head.transformer.decoder.layers.0.norms.2.weight": (256,),
        "pts_bbox_head.cls_branches.0.0.weight": (256, 256),
        "pts_bbox_head.cls_branches.5.6.bias": (10,),
        "pts_bbox_head.reg_branches.5.4.weight": (10, 256),
    }
    for key, shape in shapes.items():
        assert tuple(sd[key].shape) == shape, key
    assert not [
        k
        for k in sd
        if "conv_offset" in k and not k.startswith(("img_backbone.layer3", "img_backbone.layer4"))
    ]
    assert not [k for k in sd if k.endswith("conv2.bias")]  # DCN bias=False, plain convs bias=False
    assert sum("conv_offset" in k for k in sd) == 2 * (23 + 3)
    # 5 BN tensors x (1 stem + 3 per block + 4 shortcuts) + 3 convs per block + 4 shortcut convs + 1 stem conv
    blocks = 3 + 4 + 23 + 3
    backbone = 5 * (1 + 3 * blocks + 4) + 3 * blocks + 4 + 1 + 2 * 26
    head = 1 + 2 + 6 * (4 + 4 + 8 + 4 + 6) + 6 * 10 + 6 * 6  # query, reference_points, layers, branches
    assert sum(k.startswith("img_backbone.") for k in sd) == backbone
    assert sum(k.startswith("img_neck.") for k in sd) == 14
    assert sum(k.startswith("pts_bbox_head.") for k in sd) == head + 1  # + code_weights
    cfg = config_from_state_dict(sd)
    assert cfg == R101_DCN
    assert config_from_state_dict(random_original_state_dict(R50, seed=0)) == R50


# ----------------------------------------------------------------------------------------- equivalence

IMAGE_SIZE = (90, 160)  # resized 900 x 1600 / 10; padded to (96, 160) as PadMultiViewImage(size_divisor=32)
SMALL = {"embed_dims": 64, "num_query": 100, "num_layers": 6}  # 100 queries x 10 classes > 300 kept
CASES = {
    "r50": dataclasses.replace(R50, **SMALL),
    "r101_dcn": dataclasses.replace(R101_DCN, **SMALL),
    "vovnet99": dataclasses.replace(VOVNET99, **SMALL),  # the full V-99 depth (1 / 3 / 9 / 3 OSA modules)
}
#: (the converted checkpoint's model_config backbone / normalization; the network input's mean, std, BGR)
EXPECTED_INPUT = {
    "r50": ("resnet", "pytorch", (123.675, 116.28, 103.53), (58.395, 57.12, 57.375), False),
    "r101_dcn": ("resnet", "caffe", IMG_NORM_CAFFE["mean"], IMG_NORM_CAFFE["std"], True),
    # the VoVNet config's img_norm_cfg: to_rgb=False on mmcv's BGR images, mean and std in B, G, R order
    "vovnet99": ("vovnet", "dd3d", IMG_NORM_VOVNET["mean"], IMG_NORM_VOVNET["std"], True),
}
PERM = [CLASSES.index(name) for name in ORIGINAL_CLASSES]  # original label i = project label PERM[i]
#: Largest relative difference allowed, per network: float64 on both sides, only the order of operations
#: differs. Measured: at most 1.0e-12 for the ResNets; the VoVNet-99's grows through the decoder layers from
#: 4e-13 to 8.7e-9. (Rounding the sampled features and weights to float32 gives 8e-8 at the first layer and
#: 1e-5 (ResNets) to 3e-4 (VoVNet-99) at the last.)
TOLERANCE = {"r50": 1e-11, "r101_dcn": 1e-11, "vovnet99": 1e-7}


def _inputs(
    batch: int, mean: tuple[float, ...], std: tuple[float, ...], seed: int = 3
) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
    """``batch`` (1 or 2) samples of the real rig (the second turned by 30 deg about z): random 0-255 images
    in the network's channel order, ``(pixel - mean) / std``, zero in the padding (PadMultiViewImage pads
    the normalised image with 0)."""
    rig = camera_rig(image_size=IMAGE_SIZE)
    H, W = rig.padded_size
    l2i = torch.from_numpy(rig.lidar2img).to(DT)
    t = math.radians(30.0)
    turn = torch.eye(4, dtype=DT)
    turn[:2, :2] = torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]], dtype=DT)
    lidar2img = torch.stack((l2i, l2i @ turn))[:batch]
    gen = torch.Generator().manual_seed(seed)
    pixels = torch.rand(batch, 6, 3, H, W, generator=gen, dtype=DT) * 255.0
    imgs = (pixels - torch.tensor(mean, dtype=DT).view(1, 1, 3, 1, 1)) / torch.tensor(std, dtype=DT).view(
        1, 1, 3, 1, 1
    )
    imgs[..., IMAGE_SIZE[0] :, :] = 0.0
    return imgs, lidar2img, (H, W)


def _to_original_code(code: torch.Tensor) -> torch.Tensor:
    """This project's box code (cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy) -> the v0.17 code
    with r = -yaw - pi/2: sin r = -cos yaw, cos r = -sin yaw; centres in metres in both."""
    out = code.clone()
    out[..., 6], out[..., 7] = -code[..., 7], -code[..., 6]
    return out


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max over the last dimension's entries (classes, code rows) of max |a - b| / max |b|: each row on its
    own scale (centres are tens of metres, sin / cos and log sizes of order 1)."""
    dims = tuple(range(a.dim() - 1))
    return float(((a - b).abs().amax(dims) / b.abs().amax(dims)).max())


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(angle), torch.cos(angle))


@pytest.fixture(
    scope="module",
    params=[
        "r50",
        # The published configuration: random DCNv2 offsets (~0.3-1.2 px) and masks (see the test above).
        # (To tell a DCN mismatch from the rest, zero every conv_offset tensor and set the 9 mask-logit biases
        # to 40: sigmoid(40) == 1.0 in float64, so the original then equals plain 3x3 convolutions.)
        "r101_dcn",
        # The published VoVNet model: V-99-eSE, FPN on all four stages (strides 4-32), BGR mean / std input.
        "vovnet99",
    ],
)
def both(request, tmp_path_factory):
    """(name, original per-layer outputs, this project's per-layer outputs, its decoded predictions, the
    original's trace)."""
    name = request.param
    config = CASES[name]
    state = _random_state(name)
    folder = tmp_path_factory.mktemp(name)
    src, out = folder / "original.pth", folder / "converted.pth"
    torch.save({"meta": {"CLASSES": list(ORIGINAL_CLASSES)}, "state_dict": state}, src)
    assert main(["convert-checkpoint", str(src), str(out)]) == 0
    backbone, normalization, mean, std, to_bgr = EXPECTED_INPUT[name]
    model_config = torch.load(out, map_location="cpu", weights_only=True)["model_config"]
    assert (model_config["backbone"], model_config["normalization"]) == (backbone, normalization)
    model = detr3d.load_model(out).double()
    assert not model.training
    # the input convention the converted model asks for is the one the original config normalises with
    assert model.normalization.to_bgr is to_bgr
    torch.testing.assert_close(
        torch.tensor(model.normalization.mean, dtype=DT), torch.tensor(mean, dtype=DT), rtol=0, atol=1e-9
    )
    torch.testing.assert_close(
        torch.tensor(model.normalization.std, dtype=DT), torch.tensor(std, dtype=DT), rtol=0, atol=1e-9
    )
    imgs, lidar2img, img_shape = _inputs(2 if name == "r50" else 1, mean, std)  # batching once
    trace: dict = {}
    original = original_forward(state, imgs, lidar2img, img_shape, config, trace=trace)
    with torch.no_grad():
        ours = model(imgs, lidar2img, img_shape)
    # what model.predict returns, without running the network a second time
    last = ours[-1]
    predictions = decode_predictions(last["cls_logits"], last["box_code"], max_num=300)
    return name, original, ours, predictions, trace


@pytest.mark.slow
@pytest.mark.parametrize("both", ["vovnet99"], indirect=True)
def test_random_vovnet_weights_exercise_the_ese(both):
    """On the equivalence inputs the random V-99 is a working network: stage outputs of order 1 at strides
    4-32 and eSE gates mostly inside (0, 1), neither all 1 (eSE a no-op) nor all 0 (the block's branch cut)."""
    *_, trace = both
    shapes = [tuple(o.shape[1:]) for o in trace["backbone"]]
    assert shapes == [(256, 24, 40), (512, 12, 20), (768, 6, 10), (1024, 3, 5)]
    stds = [float(o.std()) for o in trace["backbone"]]
    gate_open = torch.tensor(trace["ese_gate_open"])
    print(f"\nvovnet99: stage output std {[round(v, 2) for v in stds]}; eSE gates in (0, 1): {gate_open}")
    assert all(0.1 < v < 5.0 for v in stds), stds
    assert len(gate_open) == 16 and gate_open.median() > 0.7 and gate_open.min() > 0.2, gate_open
    assert min(trace["ese_gate_std"]) > 0.1


@pytest.mark.slow
def test_every_decoder_layer_matches_the_original(both):
    name, original, ours, *_ = both
    assert len(ours) == len(original) == CASES[name].num_layers
    report = []
    for layer, ((cls, box), out) in enumerate(zip(original, ours, strict=True)):
        cls_ours = out["cls_logits"][..., PERM]
        box_ours = _to_original_code(out["box_code"])
        assert cls_ours.shape == cls.shape and box_ours.shape == box.shape
        report.append((layer, _rel(cls_ours, cls), _rel(box_ours, box)))
    print(
        f"\n{name}: per layer (max rel. diff cls logits, box code): "
        + ", ".join(f"{i}: {c:.1e} / {b:.1e}" for i, c, b in report)
    )
    for layer, rel_cls, rel_box in report:
        assert max(rel_cls, rel_box) < TOLERANCE[name], f"layer {layer}: cls {rel_cls:.2e}, box {rel_box:.2e}"


@pytest.mark.slow
def test_decoded_detections_match_the_original(both):
    name, original, ours, predictions, _ = both
    cls, box = original[-1]
    decoded = original_decode(cls, box, max_num=300, post_center_range=POST_CENTER_RANGE)
    per_query = decode_code(ours[-1]["box_code"])  # (B, Q, 9): this project's boxes of every query
    worst = 0.0
    for b, (theirs, mine) in enumerate(zip(decoded, predictions, strict=True)):
        assert len(theirs.query) == len(mine["scores"]) == 300
        # the query each of this project's detections came from: its box is that query's decoded box
        dist = (mine["boxes"][:, None, :] - per_query[b][None]).nan_to_num().abs().amax(-1)
        assert dist.min(1).values.max() < 1e-9
        mine_query = dist.argmin(1)
        mine_label = torch.tensor([ORIGINAL_CLASSES.index(CLASSES[i]) for i in mine["labels"].tolist()])
        theirs_pairs = {
            (int(q), int(lab)): i for i, (q, lab) in enumerate(zip(theirs.query, theirs.labels, strict=True))
        }
        mine_pairs = {
            (int(q), int(lab)): i for i, (q, lab) in enumerate(zip(mine_query, mine_label, strict=True))
        }
        assert set(theirs_pairs) == set(mine_pairs)
        order = torch.tensor([mine_pairs[key] for key in theirs_pairs])
        torch.testing.assert_close(mine["scores"][order], theirs.scores, rtol=TOLERANCE[name], atol=0)
        mine_boxes = mine["boxes"][order]
        theirs_boxes = theirs.bboxes
        # rot_original = -yaw - pi/2 (v0.17), sizes (w, l, h) in the same order
        d_rot = _wrap(-mine_boxes[:, 6] - math.pi / 2 - theirs_boxes[:, 6]).abs().max()
        keep = [0, 1, 2, 3, 4, 5, 7, 8]
        worst = max(worst, _rel(mine_boxes[:, keep], theirs_boxes[:, keep]), float(d_rot))
    print(f"\n{name}: decoded top-300 identical (query, label) sets; max box difference {worst:.1e}")
    assert worst < TOLERANCE[name]
