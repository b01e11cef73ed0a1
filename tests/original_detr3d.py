"""The ORIGINAL DETR3D network (WangYueFt/detr3d on mmcv 1.x / mmdet 2.x / mmdet3d v0.17), inference only,
written from the original sources in plain torch, on the original's state-dict keys.

This is a test oracle: it imports nothing from ``detr3d`` / ``detr3d_ops``, so agreeing with it is evidence
that the converter and this project's model compute what a published checkpoint computes.

Sources read (the operation order below follows them line by line):

- WangYueFt/detr3d ``projects/mmdet3d_plugin/models/utils/detr3d_transformer.py``: ``inverse_sigmoid``,
  ``Detr3DTransformer.forward``, ``Detr3DTransformerDecoder.forward`` (box-refine update), ``Detr3DCrossAtten``
  and ``feature_sampling``; ``models/dense_heads/detr3d_head.py`` (``_init_layers``, ``forward``);
  ``models/detectors/detr3d.py`` (``extract_img_feat``: B*N images through backbone and neck, no grid mask at
  test time); ``core/bbox/coders/nms_free_coder.py``; ``core/bbox/util.py``;
  ``projects/configs/detr3d/detr3d_res101_gridmask.py``; ``tools/data_converter/nuscenes_converter.py``
  (v0.17 box convention: ``dims = Box.wlh``, ``rot = -yaw - pi/2``);
  ``datasets/pipelines/transform_3d.py`` (``PadMultiViewImage`` sets ``img_shape`` = the PADDED shape).
- open-mmlab/mmcv v1.3.9 ``mmcv/cnn/bricks/transformer.py`` (``MultiheadAttention``, ``FFN``,
  ``BaseTransformerLayer``), ``mmcv/ops/modulated_deform_conv.py`` (``ModulatedDeformConv2dPack``) and
  ``mmcv/ops/csrc/modulated_deform_conv_cuda_kernel.cuh`` (``modulated_deformable_im2col_gpu_kernel``,
  ``dmcn_im2col_bilinear``).
- open-mmlab/mmdetection 2.x ``mmdet/models/backbones/resnet.py`` (``Bottleneck``, ``ResNet``),
  ``mmdet/models/utils/res_layer.py`` (``ResLayer`` downsample), ``mmdet/models/necks/fpn.py`` (2.13:
  ``add_extra_convs='on_output'``). The stored open-mmlab/mmdetection ``resnet.py`` is an early 2.x one; the
  parts used here (stride placement by style, DCN on ``conv2`` unless ``fallback_on_stride``, stem, names)
  are unchanged through 2.x.
- WangYueFt/detr3d ``projects/mmdet3d_plugin/models/backbones/vovnet.py`` (commit 34a4767: ``_STAGE_SPECS``
  ``"V-99-eSE"``, ``conv3x3`` / ``conv1x1`` name lists, ``Hsigmoid``, ``eSEModule``, ``_OSA_module``,
  ``_OSA_stage``, ``VoVNet``) and ``projects/configs/detr3d/detr3d_vovnet_gridmask_det_final_trainval_cbgs.py``
  (the published ``detr3d_vovnet_trainval.pth``: ``out_features`` stage2..stage5, FPN ``in_channels``
  [256, 512, 768, 1024], ``start_level=0``, ``num_outs=4``, i.e. no extra conv; BGR images, mean (103.530,
  116.280, 123.675), std (57.375, 57.120, 58.395)). mmdet's FPN: extra levels = num_outs - (4 - start_level).

Published checkpoint key scheme (``torch.load(...)["state_dict"]``; R101-DCN: 3 + 4 + 23 + 3 Bottlenecks, 946 tensors;
every BN (mmdet ``BN2d``, ``requires_grad=False`` but still ``nn.BatchNorm2d``) stores ``weight``, ``bias``,
``running_mean``, ``running_var``, ``num_batches_tracked``)::

    img_backbone.conv1.weight                                   (64, 3, 7, 7)      stem, stride 2, pad 3
    img_backbone.bn1.<bn>                                       (64,)              then ReLU, maxpool 3/2/1
    img_backbone.layer{s}.{b}.conv1.weight                      (P, Cin, 1, 1)     P = 64 * 2**(s-1)
    img_backbone.layer{s}.{b}.bn1.<bn>
    img_backbone.layer{s}.{b}.conv2.weight                      (P, P, 3, 3)       (DCN stages: the DCN weight;
                                                                                   no conv2.bias, bias=False)
    img_backbone.layer{3,4}.{b}.conv2.conv_offset.weight        (27, P, 3, 3)      DCNv2 only (stage_with_dcn
    img_backbone.layer{3,4}.{b}.conv2.conv_offset.bias          (27,)              = F, F, T, T): 18 offsets
                                                                                   (o1, o2) then 9 mask logits
    img_backbone.layer{s}.{b}.bn2.<bn>
    img_backbone.layer{s}.{b}.conv3.weight                      (4P, P, 1, 1)
    img_backbone.layer{s}.{b}.bn3.<bn>
    img_backbone.layer{s}.0.downsample.0.weight                 (4P, Cin, 1, 1)    1x1, the stage's stride
    img_backbone.layer{s}.0.downsample.1.<bn>
    img_neck.lateral_convs.{0,1,2}.conv.{weight,bias}           (C, 512|1024|2048, 1, 1)  ConvModule, bias
    img_neck.fpn_convs.{0,1,2}.conv.{weight,bias}               (C, C, 3, 3)       pad 1
    img_neck.fpn_convs.3.conv.{weight,bias}                     (C, C, 3, 3)       stride 2 on fpn out 2
    pts_bbox_head.code_weights                                  (10,)              loss weights (a Parameter)
    pts_bbox_head.query_embedding.weight                        (Q, 2C)            [:C] query_pos, [C:] query
    pts_bbox_head.transformer.reference_points.{weight,bias}    (3, C), (3,)
    pts_bbox_head.transformer.decoder.layers.{n}.
        attentions.0.attn.in_proj_weight, in_proj_bias          (3C, C), (3C,)     rows q | k | v
        attentions.0.attn.out_proj.{weight,bias}                (C, C), (C,)
        attentions.1.attention_weights.{weight,bias}            (N*P*L, C)         viewed (cams, points, levels)
        attentions.1.output_proj.{weight,bias}                  (C, C)
        attentions.1.position_encoder.{0,3}.{weight,bias}       Linear(3, C), Linear(C, C)
        attentions.1.position_encoder.{1,4}.{weight,bias}       LayerNorm(C)       (2, 5 are ReLUs)
        norms.{0,1,2}.{weight,bias}                             LayerNorm(C)       after self, cross, ffn
        ffns.0.layers.0.0.{weight,bias}                         (512, C)           Sequential(Linear, ReLU, Drop)
        ffns.0.layers.1.{weight,bias}                           (C, 512)           then Dropout (layers.2)
    pts_bbox_head.cls_branches.{n}.{0,3}.{weight,bias}          Linear(C, C)
    pts_bbox_head.cls_branches.{n}.{1,4}.{weight,bias}          LayerNorm(C)       (2, 5 ReLU)
    pts_bbox_head.cls_branches.{n}.6.{weight,bias}              (10, C)            ORIGINAL class order
    pts_bbox_head.reg_branches.{n}.{0,2}.{weight,bias}          Linear(C, C)       (1, 3 ReLU)
    pts_bbox_head.reg_branches.{n}.4.{weight,bias}              (10, C)            v0.17 box code

(C = 256, Q = 900, n = 0..5, N = 6 cameras, P = 1 point, L = 4 levels in the published R101-DCN model.)

VoVNet-99 (``VOVNET99``; 626 ``img_backbone`` tensors) instead of the ResNet keys; every ``<unit>`` is a
``conv3x3`` / ``conv1x1`` list of the original, ``<unit>/conv.weight`` (bias=False), ``<unit>/norm.<bn>``, ReLU::

    img_backbone.stem.stem_{1,2,3}/conv.weight                  (64, 3|64, 3, 3), (128, 64, 3, 3)  strides 2, 1, 2
    img_backbone.stage{s}.OSA{s}_{b}.layers.{i}.OSA{s}_{b}_{i}/conv.weight   (S, Cin|S, 3, 3)  i = 0..4, pad 1
    img_backbone.stage{s}.OSA{s}_{b}.concat.OSA{s}_{b}_concat/conv.weight    (O, Cin + 5S, 1, 1)
    img_backbone.stage{s}.OSA{s}_{b}.ese.fc.{weight,bias}       (O, O, 1, 1), (O,)  eSE (with bias, no reduction)
    img_neck.lateral_convs.{0,1,2,3}.conv.{weight,bias}         (C, 256|512|768|1024, 1, 1)
    img_neck.fpn_convs.{0,1,2,3}.conv.{weight,bias}             (C, C, 3, 3)       no stride-2 extra level

(s = 2..5 with b = 1..(1, 3, 9, 3), S = 128, 160, 192, 224, O = 256, 512, 768, 1024; stage 3-5 start with
a parameter-less ``Pooling`` (MaxPool 3/2, ceil_mode); blocks b >= 2 add their input back.)
No other module of ``Detr3D`` (GridMask, SinePositionalEncoding, losses, assigner) holds a tensor. mmcv
checkpoints wrap it as ``{"meta": {..., "CLASSES": class_names}, "state_dict": ..., "optimizer": ...}``.

Outputs (`original_forward`): per decoder layer ``(cls_scores (B, Q, 10), bbox_preds (B, Q, 10))`` =
``all_cls_scores[l]`` (logits, ORIGINAL_CLASSES order) and ``all_bbox_preds[l]`` = ``(cx, cy, log w, log l,
cz, log h, sin r, cos r, vx, vy)`` with cx, cy, cz in metres (sigmoid then pc_range scaling) and, for a v0.17
checkpoint, r = -yaw - pi/2 and (w, l) = nuScenes ``Box.wlh[:2]``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "ORIGINAL_CLASSES",
    "PC_RANGE",
    "POST_CENTER_RANGE",
    "R50",
    "R101_DCN",
    "VOVNET99",
    "Decoded",
    "OriginalConfig",
    "config_from_state_dict",
    "denormalize_bbox",
    "feature_sampling",
    "inverse_sigmoid",
    "modulated_deform_conv2d",
    "original_decode",
    "original_forward",
    "random_original_state_dict",
]

#: ``class_names`` of projects/configs/detr3d/detr3d_res101_gridmask.py (the label order of the checkpoints).
ORIGINAL_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
#: ``point_cloud_range`` of the config.
PC_RANGE: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
#: ``bbox_coder.post_center_range`` of the config.
POST_CENTER_RANGE: tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
#: ``img_norm_cfg`` of the R101 config (BGR, caffe: mean subtraction only).
IMG_NORM_CAFFE = {"mean": (103.530, 116.280, 123.675), "std": (1.0, 1.0, 1.0), "to_rgb": False}
#: ``img_norm_cfg`` of the VoVNet config (BGR, to_rgb=False; std too).
IMG_NORM_VOVNET = {"mean": (103.530, 116.280, 123.675), "std": (57.375, 57.120, 58.395), "to_rgb": False}

_BLOCKS = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}


class _VoVSpec(NamedTuple):
    stem: tuple[int, int, int]
    stage_conv_ch: tuple[int, int, int, int]
    stage_out_ch: tuple[int, int, int, int]
    layer_per_block: int
    block_per_stage: tuple[int, int, int, int]


#: vovnet.py ``VoVNet99_eSE`` (``_STAGE_SPECS["V-99-eSE"]``; ``dw`` False; its ``eSE`` flag is never read:
#: every ``_OSA_module`` builds and applies its ``ese``).
_V99 = _VoVSpec((64, 64, 128), (128, 160, 192, 224), (256, 512, 768, 1024), 5, (1, 3, 9, 3))
_RESNET_FPN_IN = (256, 512, 1024, 2048)
_BN_EPS = 1e-5  # nn.BatchNorm2d default (mmdet BN2d)
_LN_EPS = 1e-5  # nn.LayerNorm default (mmcv build_norm_layer "LN")


@dataclass(frozen=True)
class OriginalConfig:
    """The configuration knobs of the original network that the weights do not fully determine.

    Defaults: the published ``detr3d_res101_gridmask.py`` (ResNet-101 caffe with DCNv2 in stages 3 and 4,
    ``fallback_on_stride=False``, 900 queries, 6 layers, 256 dims, FFN 512, 8 heads, 1 point, 4 levels).
    The backbone widths are always the standard ones (64 base channels); ``embed_dims`` sets the FPN's
    output channels and the transformer width together, as in the original.
    ``backbone`` "resnet" (``depth`` 50 / 101, ``style``, ``stage_with_dcn``) or "vovnet" (V-99-eSE: ``depth``
    99, no DCN; ``style`` unused), whose FPN takes all four stages (start_level=0) instead of the last three.
    """

    backbone: str = "resnet"
    depth: int = 101
    style: str = "caffe"
    stage_with_dcn: tuple[bool, bool, bool, bool] = (False, False, True, True)
    embed_dims: int = 256
    num_query: int = 900
    num_layers: int = 6
    num_heads: int = 8
    feedforward_channels: int = 512
    num_cams: int = 6
    num_levels: int = 4
    num_points: int = 1
    num_classes: int = 10
    code_size: int = 10
    num_reg_fcs: int = 2
    pc_range: tuple[float, ...] = field(default=PC_RANGE)

    def __post_init__(self) -> None:
        if self.backbone not in ("resnet", "vovnet"):
            raise ValueError(f"backbone: expected 'resnet' or 'vovnet', got {self.backbone!r}")
        if self.backbone == "vovnet":
            if self.depth != 99 or any(self.stage_with_dcn):
                raise ValueError("vovnet: only V-99-eSE (depth 99), without DCN")
        elif self.depth not in _BLOCKS:
            raise ValueError(
                f"depth: expected one of {sorted(_BLOCKS)} (Bottleneck ResNets), got {self.depth}"
            )
        if self.style not in ("pytorch", "caffe"):
            raise ValueError(f"style: expected 'pytorch' or 'caffe', got {self.style!r}")
        if self.embed_dims % self.num_heads:
            raise ValueError(f"num_heads={self.num_heads} must divide embed_dims={self.embed_dims}")


#: The published R101-DCN model (detr3d_res101_gridmask.py).
R101_DCN = OriginalConfig()
#: The same detector on a plain ResNet-50, pytorch style (stride on the 3x3 conv), no DCN.
R50 = OriginalConfig(depth=50, style="pytorch", stage_with_dcn=(False, False, False, False))
#: The published VoVNet model (detr3d_vovnet_gridmask_det_final_trainval_cbgs.py): DD3D's V-99-eSE.
VOVNET99 = OriginalConfig(backbone="vovnet", depth=99, style="pytorch", stage_with_dcn=(False,) * 4)


def _fpn_layout(cfg: OriginalConfig) -> tuple[tuple[int, ...], int]:
    """(FPN in_channels, start_level) of the config: ResNet (256, 512, 1024, 2048) from level 1, VoVNet
    (256, 512, 768, 1024) from level 0."""
    if cfg.backbone == "vovnet":
        return _V99.stage_out_ch, 0
    return _RESNET_FPN_IN, 1


def config_from_state_dict(
    state_dict: Mapping[str, Tensor], style: str | None = None, num_cams: int = 6, **overrides: Any
) -> OriginalConfig:
    """Read depth, DCN stages, dims, queries, layers, FFN width and points off the tensors' keys and shapes.

    A ``stem.stem_1/conv.weight`` key means the VoVNet (its blocks per stage and layers per block are checked
    against V-99-eSE). ``style`` is not recorded in the weights: default "caffe" for ResNet-101 (the
    published model), else "pytorch". ``overrides`` (e.g. ``num_heads``, ``pc_range``) are passed on.
    """
    sd = state_dict
    backbone = "resnet"
    if "img_backbone.stem.stem_1/conv.weight" in sd:
        backbone, depth, dcn = "vovnet", 99, (False,) * 4
        counts = tuple(
            len({m.group(1) for k in sd if (m := re.match(rf"^img_backbone\.stage{s}\.OSA{s}_(\d+)\.", k))})
            for s in range(2, 6)
        )
        layers = {
            m.group(1) for k in sd if (m := re.match(r"^img_backbone\.stage2\.OSA2_1\.layers\.(\d+)\.", k))
        }
        if counts != _V99.block_per_stage or len(layers) != _V99.layer_per_block:
            raise ValueError(
                f"img_backbone: VoVNet blocks per stage {counts}, {len(layers)} layers: not V-99"
            )
        style = style or "pytorch"
    else:
        counts = []
        for s in range(1, 5):
            blocks = {int(m.group(1)) for k in sd if (m := re.match(rf"^img_backbone\.layer{s}\.(\d+)\.", k))}
            counts.append(len(blocks))
        depth = next((d for d, b in _BLOCKS.items() if tuple(counts) == b), None)
        if depth is None:
            raise ValueError(f"img_backbone: blocks per stage {tuple(counts)} match no ResNet-50/101")
        dcn = tuple(
            any(re.match(rf"^img_backbone\.layer{s}\.\d+\.conv2\.conv_offset\.", k) for k in sd)
            for s in range(1, 5)
        )
    query = sd["pts_bbox_head.query_embedding.weight"]
    prefix = "pts_bbox_head.transformer.decoder.layers."
    layers = {int(m.group(1)) for k in sd if (m := re.match(rf"^{re.escape(prefix)}(\d+)\.", k))}
    attn_rows = int(sd[prefix + "0.attentions.1.attention_weights.weight"].shape[0])
    num_levels = int(overrides.pop("num_levels", 4))
    values: dict[str, Any] = {
        "backbone": backbone,
        "depth": depth,
        "style": style if style is not None else ("caffe" if depth == 101 else "pytorch"),
        "stage_with_dcn": dcn,
        "embed_dims": int(query.shape[1]) // 2,
        "num_query": int(query.shape[0]),
        "num_layers": len(layers),
        "feedforward_channels": int(sd[prefix + "0.ffns.0.layers.0.0.weight"].shape[0]),
        "num_cams": num_cams,
        "num_levels": num_levels,
        "num_points": attn_rows // (num_cams * num_levels),
        "num_classes": int(sd["pts_bbox_head.cls_branches.0.6.weight"].shape[0]),
        "code_size": int(sd["pts_bbox_head.reg_branches.0.4.weight"].shape[0]),
    }
    values.update(overrides)
    return OriginalConfig(**values)


# ------------------------------------------------------------------------------------------- primitives


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """detr3d_transformer.inverse_sigmoid: clamp to [0, 1], both terms clamped to >= eps, log ratio."""
    x = x.clamp(min=0, max=1)
    x1 = x.clamp(min=eps)
    x2 = (1 - x).clamp(min=eps)
    return torch.log(x1 / x2)


def _linear(x: Tensor, sd: Mapping[str, Tensor], prefix: str) -> Tensor:
    return F.linear(x, sd[prefix + ".weight"], sd[prefix + ".bias"])


def _layer_norm(x: Tensor, sd: Mapping[str, Tensor], prefix: str) -> Tensor:
    w = sd[prefix + ".weight"]
    return F.layer_norm(x, (w.shape[0],), w, sd[prefix + ".bias"], _LN_EPS)


def _batch_norm(x: Tensor, sd: Mapping[str, Tensor], prefix: str) -> Tensor:
    """nn.BatchNorm2d in eval mode (norm_eval=True, requires_grad=False: running statistics)."""
    return F.batch_norm(
        x,
        sd[prefix + ".running_mean"],
        sd[prefix + ".running_var"],
        sd[prefix + ".weight"],
        sd[prefix + ".bias"],
        training=False,
        eps=_BN_EPS,
    )


def _im2col_bilinear(img: Tensor, h: Tensor, w: Tensor) -> Tensor:
    """mmcv ``dmcn_im2col_bilinear`` for all channels: img (B, C, H, W), h, w (B, Ho, Wo) fractional pixel
    coordinates -> (B, C, Ho, Wo). Corners outside the image contribute 0."""
    B, C, H, W = img.shape
    h_low = torch.floor(h)
    w_low = torch.floor(w)
    lh = h - h_low
    lw = w - w_low
    hh = 1 - lh
    hw = 1 - lw
    h_low = h_low.long()
    w_low = w_low.long()
    h_high = h_low + 1
    w_high = w_low + 1
    flat = img.reshape(B, C, H * W)

    def corner(hi: Tensor, wi: Tensor, valid: Tensor) -> Tensor:
        index = (hi.clamp(0, H - 1) * W + wi.clamp(0, W - 1)).reshape(B, 1, -1).expand(B, C, -1)
        values = torch.gather(flat, 2, index).reshape(B, C, *hi.shape[1:])
        return values * valid.unsqueeze(1).to(values.dtype)

    v1 = corner(h_low, w_low, (h_low >= 0) & (w_low >= 0))
    v2 = corner(h_low, w_high, (h_low >= 0) & (w_high <= W - 1))
    v3 = corner(h_high, w_low, (h_high <= H - 1) & (w_low >= 0))
    v4 = corner(h_high, w_high, (h_high <= H - 1) & (w_high <= W - 1))
    w1 = (hh * hw).unsqueeze(1)
    w2 = (hh * lw).unsqueeze(1)
    w3 = (lh * hw).unsqueeze(1)
    w4 = (lh * lw).unsqueeze(1)
    return w1 * v1 + w2 * v2 + w3 * v3 + w4 * v4


def modulated_deform_conv2d(
    x: Tensor,
    offset: Tensor,
    mask: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    stride: int = 1,
    padding: int = 1,
    dilation: int = 1,
) -> Tensor:
    """mmcv ``modulated_deform_conv2d`` (groups = deform_groups = 1) as its im2col kernel computes it.

    x (B, C, H, W); offset (B, 2K, Ho, Wo) with channel ``2k`` the row (h) and ``2k + 1`` the column (w)
    offset of kernel tap ``k = i * kw + j``; mask (B, K, Ho, Wo); weight (O, C, kh, kw). Tap k of output
    pixel (ho, wo) reads ``x`` at ``(ho * stride - padding + i * dilation + dh, wo * stride - padding + j *
    dilation + dw)`` by ``dmcn_im2col_bilinear`` if ``-1 < h < H`` and ``-1 < w < W`` (else 0), times the mask;
    the columns (C * K rows, c-major) are multiplied by ``weight.view(O, C * K)``; then the bias.
    """
    B, C, H, W = x.shape
    out_ch, _, kh, kw = weight.shape
    Ho = (H + 2 * padding - (dilation * (kh - 1) + 1)) // stride + 1
    Wo = (W + 2 * padding - (dilation * (kw - 1) + 1)) // stride + 1
    if offset.shape != (B, 2 * kh * kw, Ho, Wo) or mask.shape != (B, kh * kw, Ho, Wo):
        raise ValueError(
            f"offset {tuple(offset.shape)} / mask {tuple(mask.shape)} do not fit output {Ho}x{Wo}"
        )
    h_in = (torch.arange(Ho, dtype=x.dtype) * stride - padding).view(1, Ho, 1)
    w_in = (torch.arange(Wo, dtype=x.dtype) * stride - padding).view(1, 1, Wo)
    columns = []
    for i in range(kh):
        for j in range(kw):
            k = i * kw + j
            h_im = h_in + i * dilation + offset[:, 2 * k]
            w_im = w_in + j * dilation + offset[:, 2 * k + 1]
            inside = (h_im > -1) & (w_im > -1) & (h_im < H) & (w_im < W)
            val = _im2col_bilinear(x, h_im, w_im) * inside.unsqueeze(1).to(x.dtype)
            columns.append(val * mask[:, k].unsqueeze(1))
    cols = torch.stack(columns, 2).reshape(B, C * kh * kw, Ho * Wo)  # row c * K + k, as c_col = c_im * K + k
    out = torch.matmul(weight.reshape(out_ch, C * kh * kw), cols).view(B, out_ch, Ho, Wo)
    if bias is not None:
        out = out + bias.view(1, -1, 1, 1)
    return out


def _dcn_pack(x: Tensor, sd: Mapping[str, Tensor], prefix: str, stride: int, trace: dict | None) -> Tensor:
    """ModulatedDeformConv2dPack.forward (kernel 3, padding = dilation = 1, bias=False)."""
    out = F.conv2d(x, sd[prefix + ".conv_offset.weight"], sd[prefix + ".conv_offset.bias"], stride, 1)
    o1, o2, mask = torch.chunk(out, 3, dim=1)
    offset = torch.cat((o1, o2), dim=1)
    mask = torch.sigmoid(mask)
    if trace is not None:
        trace.setdefault("dcn_offset_std", []).append(float(offset.std()))
        trace.setdefault("dcn_mask_mean", []).append(float(mask.mean()))
    return modulated_deform_conv2d(x, offset, mask, sd[prefix + ".weight"], None, stride, 1, 1)


# --------------------------------------------------------------------------------------- backbone, neck


def _bottleneck(
    x: Tensor, sd: Mapping[str, Tensor], p: str, stride: int, style: str, dcn: bool, trace: dict | None
) -> Tensor:
    """mmdet Bottleneck.forward: pytorch style puts the stride on conv2, caffe on conv1."""
    s1, s2 = (1, stride) if style == "pytorch" else (stride, 1)
    identity = x
    out = F.relu(_batch_norm(F.conv2d(x, sd[p + ".conv1.weight"], None, s1), sd, p + ".bn1"))
    if dcn:
        out = _dcn_pack(out, sd, p + ".conv2", s2, trace)
    else:
        out = F.conv2d(out, sd[p + ".conv2.weight"], None, s2, 1)
    out = F.relu(_batch_norm(out, sd, p + ".bn2"))
    out = _batch_norm(F.conv2d(out, sd[p + ".conv3.weight"], None), sd, p + ".bn3")
    if p + ".downsample.0.weight" in sd:
        identity = _batch_norm(
            F.conv2d(x, sd[p + ".downsample.0.weight"], None, stride), sd, p + ".downsample.1"
        )
    return F.relu(out + identity)


def _resnet(x: Tensor, sd: Mapping[str, Tensor], cfg: OriginalConfig, trace: dict | None) -> list[Tensor]:
    """mmdet ResNet.forward, out_indices (0, 1, 2, 3), strides (1, 2, 2, 2)."""
    x = F.relu(_batch_norm(F.conv2d(x, sd["img_backbone.conv1.weight"], None, 2, 3), sd, "img_backbone.bn1"))
    x = F.max_pool2d(x, kernel_size=3, stride=2, padding=1)
    outs = []
    for s, num_blocks in enumerate(_BLOCKS[cfg.depth]):
        for b in range(num_blocks):
            stride = (1 if s == 0 else 2) if b == 0 else 1
            x = _bottleneck(
                x, sd, f"img_backbone.layer{s + 1}.{b}", stride, cfg.style, cfg.stage_with_dcn[s], trace
            )
        outs.append(x)
    return outs


def _vov_unit(
    x: Tensor, sd: Mapping[str, Tensor], p: str, stride: int, padding: int, trace: dict | None = None
) -> Tensor:
    """vovnet.py ``conv3x3`` (padding 1) / ``conv1x1`` (padding 0) as an nn.Sequential: ``{p}/conv``
    (bias=False), ``{p}/norm`` (nn.BatchNorm2d, eval), ``{p}/relu``."""
    x = F.conv2d(x, sd[p + "/conv.weight"], None, stride, padding)
    if trace is not None and "calibrate" in trace:  # random_original_state_dict only
        _calibrate_bn(x, sd, p + "/norm", trace["calibrate"])
    return F.relu(_batch_norm(x, sd, p + "/norm"))


def _ese(x: Tensor, sd: Mapping[str, Tensor], p: str, trace: dict | None) -> Tensor:
    """eSEModule.forward: AdaptiveAvgPool2d(1), fc (1x1 conv with bias, channel -> channel), Hsigmoid
    (``relu6(x + 3) / 6``), ``input * gate``."""
    pooled = x.mean(dim=(2, 3), keepdim=True)
    if trace is not None and "calibrate" in trace:  # random_original_state_dict only
        _calibrate_ese(pooled, sd, p + ".fc")
    gate = F.conv2d(pooled, sd[p + ".fc.weight"], sd[p + ".fc.bias"])
    gate = F.relu6(gate + 3.0) / 6.0
    if trace is not None:
        trace.setdefault("ese_gate_std", []).append(float(gate.std()))
        trace.setdefault("ese_gate_open", []).append(float(((gate > 0) & (gate < 1)).double().mean()))
    return x * gate


def _osa_module(
    x: Tensor,
    sd: Mapping[str, Tensor],
    p: str,
    module_name: str,
    layer_per_block: int,
    identity: bool,
    trace: dict | None = None,
) -> Tensor:
    """_OSA_module.forward (depthwise=False, so no conv_reduction): the block input and each of the chained
    ``layers`` (3x3 conv, BN, ReLU) concatenated, ``concat`` (1x1 conv, BN, ReLU), ``ese``, then ``+ input``
    when ``identity`` (no ReLU after the sum)."""
    identity_feat = x
    output = [x]
    for i in range(layer_per_block):
        x = _vov_unit(x, sd, f"{p}.layers.{i}.{module_name}_{i}", 1, 1, trace)
        output.append(x)
    xt = _vov_unit(torch.cat(output, dim=1), sd, f"{p}.concat.{module_name}_concat", 1, 0, trace)
    xt = _ese(xt, sd, p + ".ese", trace)
    if identity:
        xt = xt + identity_feat
    return xt


def _vovnet(x: Tensor, sd: Mapping[str, Tensor], trace: dict | None, spec: _VoVSpec = _V99) -> list[Tensor]:
    """VoVNet.forward with out_features stage2..stage5 (the dict's insertion order, as extract_img_feat
    lists it): stem (conv3x3 stride 2, 1, 2), then per ``_OSA_stage`` a ``Pooling`` MaxPool2d(3, 2,
    ceil_mode=True) for stages 3-5, ``OSA{s}_1`` (no identity), ``OSA{s}_2`` ... (identity)."""
    p = "img_backbone"
    x = _vov_unit(x, sd, f"{p}.stem.stem_1", 2, 1, trace)
    x = _vov_unit(x, sd, f"{p}.stem.stem_2", 1, 1, trace)
    x = _vov_unit(x, sd, f"{p}.stem.stem_3", 2, 1, trace)
    outs = []
    for i, blocks in enumerate(spec.block_per_stage):
        stage_num = i + 2
        if stage_num != 2:
            x = F.max_pool2d(x, kernel_size=3, stride=2, padding=0, ceil_mode=True)
        for b in range(blocks):
            name = f"OSA{stage_num}_{b + 1}"
            x = _osa_module(x, sd, f"{p}.stage{stage_num}.{name}", name, spec.layer_per_block, b > 0, trace)
        outs.append(x)
    return outs


def _fpn(
    inputs: Sequence[Tensor], sd: Mapping[str, Tensor], num_outs: int = 4, start_level: int = 1
) -> list[Tensor]:
    """mmdet FPN.forward with add_extra_convs='on_output', relu_before_extra_convs=True: start_level=1 for the
    ResNets (3 laterals + 1 extra stride-2 conv), 0 for the VoVNet (4 laterals, num_outs=4: no extra conv)."""
    used = len(inputs) - start_level
    laterals = [
        F.conv2d(
            inputs[i + start_level],
            sd[f"img_neck.lateral_convs.{i}.conv.weight"],
            sd[f"img_neck.lateral_convs.{i}.conv.bias"],
        )
        for i in range(used)
    ]
    for i in range(used - 1, 0, -1):
        prev_shape = laterals[i - 1].shape[2:]
        laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=prev_shape, mode="nearest")
    outs = [
        F.conv2d(
            laterals[i],
            sd[f"img_neck.fpn_convs.{i}.conv.weight"],
            sd[f"img_neck.fpn_convs.{i}.conv.bias"],
            1,
            1,
        )
        for i in range(used)
    ]
    if num_outs > len(outs):
        extra_source = outs[-1]  # 'on_output'
        outs.append(
            F.conv2d(
                extra_source,
                sd[f"img_neck.fpn_convs.{used}.conv.weight"],
                sd[f"img_neck.fpn_convs.{used}.conv.bias"],
                2,
                1,
            )
        )
        for i in range(used + 1, num_outs):  # relu_before_extra_convs (empty range for num_outs=4)
            outs.append(
                F.conv2d(
                    F.relu(outs[-1]),
                    sd[f"img_neck.fpn_convs.{i}.conv.weight"],
                    sd[f"img_neck.fpn_convs.{i}.conv.bias"],
                    2,
                    1,
                )
            )
    return outs


# --------------------------------------------------------------------------------------------- the head


def feature_sampling(
    mlvl_feats: Sequence[Tensor],
    reference_points: Tensor,
    pc_range: Sequence[float],
    lidar2img: Tensor,
    img_shape: Sequence[int],
) -> tuple[Tensor, Tensor, Tensor]:
    """detr3d_transformer.feature_sampling, with ``img_metas`` given as ``lidar2img`` (B, N, 4, 4) and
    ``img_shape`` = ``img_metas[0]['img_shape'][0][:2]`` (H, W).

    mlvl_feats L x (B, N, C, H_l, W_l); reference_points (B, Q, 3) in [0, 1] -> (reference_points_3d (B, Q, 3),
    sampled_feats (B, C, Q, N, 1, L), mask (B, 1, Q, N, 1, 1) bool).
    """
    # upstream: np.asarray(img_meta['lidar2img'] ...) then reference_points.new_tensor: same dtype and device
    lidar2img = torch.as_tensor(lidar2img, dtype=reference_points.dtype, device=reference_points.device)
    reference_points = reference_points.clone()
    reference_points_3d = reference_points.clone()
    reference_points[..., 0:1] = reference_points[..., 0:1] * (pc_range[3] - pc_range[0]) + pc_range[0]
    reference_points[..., 1:2] = reference_points[..., 1:2] * (pc_range[4] - pc_range[1]) + pc_range[1]
    reference_points[..., 2:3] = reference_points[..., 2:3] * (pc_range[5] - pc_range[2]) + pc_range[2]
    reference_points = torch.cat((reference_points, torch.ones_like(reference_points[..., :1])), -1)
    B, num_query = reference_points.size()[:2]
    num_cam = lidar2img.size(1)
    reference_points = reference_points.view(B, 1, num_query, 4).repeat(1, num_cam, 1, 1).unsqueeze(-1)
    lidar2img = lidar2img.view(B, num_cam, 1, 4, 4).repeat(1, 1, num_query, 1, 1)
    reference_points_cam = torch.matmul(lidar2img, reference_points).squeeze(-1)
    eps = 1e-5
    mask = reference_points_cam[..., 2:3] > eps
    reference_points_cam = reference_points_cam[..., 0:2] / torch.maximum(
        reference_points_cam[..., 2:3], torch.ones_like(reference_points_cam[..., 2:3]) * eps
    )
    reference_points_cam[..., 0] /= img_shape[1]
    reference_points_cam[..., 1] /= img_shape[0]
    reference_points_cam = (reference_points_cam - 0.5) * 2
    mask = (
        mask
        & (reference_points_cam[..., 0:1] > -1.0)
        & (reference_points_cam[..., 0:1] < 1.0)
        & (reference_points_cam[..., 1:2] > -1.0)
        & (reference_points_cam[..., 1:2] < 1.0)
    )
    mask = mask.view(B, num_cam, 1, num_query, 1, 1).permute(0, 2, 3, 1, 4, 5)
    mask = torch.nan_to_num(mask)
    sampled_feats = []
    for feat in mlvl_feats:
        B, N, C, H, W = feat.size()
        feat = feat.reshape(B * N, C, H, W)
        reference_points_cam_lvl = reference_points_cam.view(B * N, num_query, 1, 2)
        # F.grid_sample's defaults of the time: bilinear, zeros padding, align_corners=False
        sampled_feat = F.grid_sample(
            feat, reference_points_cam_lvl, mode="bilinear", padding_mode="zeros", align_corners=False
        )
        sampled_feat = sampled_feat.view(B, N, C, num_query, 1).permute(0, 2, 3, 1, 4)
        sampled_feats.append(sampled_feat)
    sampled_feats = torch.stack(sampled_feats, -1)
    sampled_feats = sampled_feats.view(B, C, num_query, num_cam, 1, len(mlvl_feats))
    return reference_points_3d, sampled_feats, mask


def _multihead_attention(
    query: Tensor, key: Tensor, value: Tensor, sd: Mapping[str, Tensor], p: str, num_heads: int
) -> Tensor:
    """torch.nn.MultiheadAttention (batch_first=False, eval) on (L, B, E) inputs, written out."""
    L, B, E = query.shape
    S = key.shape[0]
    w, b = sd[p + ".in_proj_weight"], sd[p + ".in_proj_bias"]
    q = F.linear(query, w[:E], b[:E])
    k = F.linear(key, w[E : 2 * E], b[E : 2 * E])
    v = F.linear(value, w[2 * E :], b[2 * E :])
    d = E // num_heads
    q = q.reshape(L, B * num_heads, d).transpose(0, 1)
    k = k.reshape(S, B * num_heads, d).transpose(0, 1)
    v = v.reshape(S, B * num_heads, d).transpose(0, 1)
    attn = torch.softmax(torch.bmm(q, k.transpose(1, 2)) / math.sqrt(d), dim=-1)  # attn_drop off (eval)
    out = torch.bmm(attn, v).transpose(0, 1).reshape(L, B, E)
    return _linear(out, sd, p + ".out_proj")


def _mmcv_multihead_attention(
    query: Tensor, query_pos: Tensor, sd: Mapping[str, Tensor], p: str, num_heads: int
) -> Tensor:
    """mmcv MultiheadAttention as BaseTransformerLayer calls it for 'self_attn' (post-norm, so identity=None):
    key = value = query; key_pos = query_pos; identity = query; ``identity + dropout(proj_drop(out))``."""
    key = value = query
    identity = query
    q = query + query_pos
    k = key + query_pos
    out = _multihead_attention(q, k, value, sd, p + ".attn", num_heads)
    return identity + out


def _cross_attention(
    query: Tensor,
    query_pos: Tensor,
    mlvl_feats: Sequence[Tensor],
    reference_points: Tensor,
    sd: Mapping[str, Tensor],
    p: str,
    cfg: OriginalConfig,
    lidar2img: Tensor,
    img_shape: Sequence[int],
) -> Tensor:
    """Detr3DCrossAtten.forward (residual=None, eval): query, query_pos (Q, B, C) -> (Q, B, C)."""
    inp_residual = query
    query = query + query_pos
    query = query.permute(1, 0, 2)  # (bs, num_query, embed_dims)
    bs, num_query, _ = query.size()
    attention_weights = _linear(query, sd, p + ".attention_weights").view(
        bs, 1, num_query, cfg.num_cams, cfg.num_points, cfg.num_levels
    )
    reference_points_3d, output, mask = feature_sampling(
        mlvl_feats, reference_points, cfg.pc_range, lidar2img, img_shape
    )
    output = torch.nan_to_num(output)
    mask = torch.nan_to_num(mask)
    attention_weights = attention_weights.sigmoid() * mask
    output = output * attention_weights
    output = output.sum(-1).sum(-1).sum(-1)
    output = output.permute(2, 0, 1)
    output = _linear(output, sd, p + ".output_proj")
    pe = inverse_sigmoid(reference_points_3d)
    pe = F.relu(_layer_norm(_linear(pe, sd, p + ".position_encoder.0"), sd, p + ".position_encoder.1"))
    pe = F.relu(_layer_norm(_linear(pe, sd, p + ".position_encoder.3"), sd, p + ".position_encoder.4"))
    pos_feat = pe.permute(1, 0, 2)
    return output + inp_residual + pos_feat  # self.dropout is off in eval


def _ffn(x: Tensor, sd: Mapping[str, Tensor], p: str) -> Tensor:
    """mmcv FFN (num_fcs=2, ReLU, add_identity): ``x + layers(x)``."""
    out = F.relu(_linear(x, sd, p + ".layers.0.0"))
    out = _linear(out, sd, p + ".layers.1")
    return x + out


def _decoder_layer(
    query: Tensor,
    query_pos: Tensor,
    mlvl_feats: Sequence[Tensor],
    reference_points: Tensor,
    sd: Mapping[str, Tensor],
    p: str,
    cfg: OriginalConfig,
    lidar2img: Tensor,
    img_shape: Sequence[int],
) -> Tensor:
    """BaseTransformerLayer.forward, operation_order ('self_attn', 'norm', 'cross_attn', 'norm', 'ffn', 'norm')."""
    query = _mmcv_multihead_attention(query, query_pos, sd, p + ".attentions.0", cfg.num_heads)
    query = _layer_norm(query, sd, p + ".norms.0")
    query = _cross_attention(
        query, query_pos, mlvl_feats, reference_points, sd, p + ".attentions.1", cfg, lidar2img, img_shape
    )
    query = _layer_norm(query, sd, p + ".norms.1")
    query = _ffn(query, sd, p + ".ffns.0")
    return _layer_norm(query, sd, p + ".norms.2")


def _cls_branch(x: Tensor, sd: Mapping[str, Tensor], p: str, num_reg_fcs: int) -> Tensor:
    """[Linear, LayerNorm, ReLU] x num_reg_fcs, Linear (module indices 0, 1, 2, 3, 4, 5, 6 for 2 fcs)."""
    for i in range(num_reg_fcs):
        x = F.relu(_layer_norm(_linear(x, sd, f"{p}.{3 * i}"), sd, f"{p}.{3 * i + 1}"))
    return _linear(x, sd, f"{p}.{3 * num_reg_fcs}")


def _reg_branch(x: Tensor, sd: Mapping[str, Tensor], p: str, num_reg_fcs: int) -> Tensor:
    """[Linear, ReLU] x num_reg_fcs, Linear (indices 0, 1, 2, 3, 4 for 2 fcs)."""
    for i in range(num_reg_fcs):
        x = F.relu(_linear(x, sd, f"{p}.{2 * i}"))
    return _linear(x, sd, f"{p}.{2 * num_reg_fcs}")


def _head(
    mlvl_feats: Sequence[Tensor],
    sd: Mapping[str, Tensor],
    cfg: OriginalConfig,
    lidar2img: Tensor,
    img_shape: Sequence[int],
) -> list[tuple[Tensor, Tensor]]:
    """Detr3DHead.forward (with_box_refine=True) with Detr3DTransformer / Detr3DTransformerDecoder inlined."""
    pc_range = cfg.pc_range
    reg = [f"pts_bbox_head.reg_branches.{i}" for i in range(cfg.num_layers)]
    # Detr3DTransformer.forward
    query_embed = sd["pts_bbox_head.query_embedding.weight"]
    bs = mlvl_feats[0].size(0)
    query_pos, query = torch.split(query_embed, cfg.embed_dims, dim=1)
    query_pos = query_pos.unsqueeze(0).expand(bs, -1, -1)
    query = query.unsqueeze(0).expand(bs, -1, -1)
    reference_points = _linear(query_pos, sd, "pts_bbox_head.transformer.reference_points").sigmoid()
    init_reference_out = reference_points
    query = query.permute(1, 0, 2)
    query_pos = query_pos.permute(1, 0, 2)
    # Detr3DTransformerDecoder.forward (return_intermediate=True)
    output = query
    intermediate, intermediate_reference_points = [], []
    for lid in range(cfg.num_layers):
        output = _decoder_layer(
            output,
            query_pos,
            mlvl_feats,
            reference_points,
            sd,
            f"pts_bbox_head.transformer.decoder.layers.{lid}",
            cfg,
            lidar2img,
            img_shape,
        )
        output = output.permute(1, 0, 2)
        tmp = _reg_branch(output, sd, reg[lid], cfg.num_reg_fcs)
        new_reference_points = torch.zeros_like(reference_points)
        new_reference_points[..., :2] = tmp[..., :2] + inverse_sigmoid(reference_points[..., :2])
        new_reference_points[..., 2:3] = tmp[..., 4:5] + inverse_sigmoid(reference_points[..., 2:3])
        new_reference_points = new_reference_points.sigmoid()
        reference_points = new_reference_points.detach()
        output = output.permute(1, 0, 2)
        intermediate.append(output)
        intermediate_reference_points.append(reference_points)
    hs = torch.stack(intermediate).permute(0, 2, 1, 3)  # (layers, bs, Q, C)
    inter_references = torch.stack(intermediate_reference_points)
    # Detr3DHead.forward
    outputs = []
    for lvl in range(hs.shape[0]):
        reference = init_reference_out if lvl == 0 else inter_references[lvl - 1]
        reference = inverse_sigmoid(reference)
        outputs_class = _cls_branch(hs[lvl], sd, f"pts_bbox_head.cls_branches.{lvl}", cfg.num_reg_fcs)
        tmp = _reg_branch(hs[lvl], sd, reg[lvl], cfg.num_reg_fcs)
        tmp[..., 0:2] += reference[..., 0:2]
        tmp[..., 0:2] = tmp[..., 0:2].sigmoid()
        tmp[..., 4:5] += reference[..., 2:3]
        tmp[..., 4:5] = tmp[..., 4:5].sigmoid()
        tmp[..., 0:1] = tmp[..., 0:1] * (pc_range[3] - pc_range[0]) + pc_range[0]
        tmp[..., 1:2] = tmp[..., 1:2] * (pc_range[4] - pc_range[1]) + pc_range[1]
        tmp[..., 4:5] = tmp[..., 4:5] * (pc_range[5] - pc_range[2]) + pc_range[2]
        outputs.append((outputs_class, tmp))
    return outputs


@torch.no_grad()
def original_forward(
    state_dict: Mapping[str, Tensor],
    imgs: Tensor,
    lidar2img: Tensor,
    img_shape: Sequence[int],
    config: OriginalConfig | None = None,
    trace: dict | None = None,
) -> list[tuple[Tensor, Tensor]]:
    """The original Detr3D ``simple_test`` up to ``pts_bbox_head`` (eval: dropout off, no grid mask), float64.

    state_dict: original keys (``img_backbone.*``, ``img_neck.*``, ``pts_bbox_head.*``; an mmcv checkpoint
    dict with ``state_dict`` is unwrapped); imgs (B, N, 3, H, W) normalised and padded; lidar2img
    (B, N, 4, 4); img_shape (H, W) as ``img_metas[0]['img_shape'][0]`` gives it (the padded size);
    config: None reads it off the state dict (`config_from_state_dict`; style caffe for R101, else pytorch).
    ``trace`` (a dict) collects diagnostics: ``dcn_offset_std`` / ``dcn_mask_mean`` per DCN conv,
    ``ese_gate_std`` / ``ese_gate_open`` (fraction of eSE gates strictly inside (0, 1)) per OSA module,
    ``backbone`` (the backbone's outputs) and ``feats`` (the neck's, (B, N, C, H, W)).

    Returns per decoder layer ``(cls_scores (B, Q, num_classes), bbox_preds (B, Q, code_size))``.
    """
    if "state_dict" in state_dict and isinstance(state_dict["state_dict"], Mapping):
        state_dict = state_dict["state_dict"]
    sd = {k: (v.double() if v.is_floating_point() else v) for k, v in state_dict.items()}
    if config is None:
        config = config_from_state_dict(sd, num_cams=imgs.shape[1])
    if imgs.dim() != 5 or imgs.shape[1] != config.num_cams:
        raise ValueError(f"imgs: expected (B, {config.num_cams}, 3, H, W), got {tuple(imgs.shape)}")
    imgs = imgs.double()
    lidar2img = lidar2img.double()
    B, N = imgs.shape[:2]
    # Detr3D.extract_img_feat: (B * N) images through img_backbone and img_neck, then (B, N, C, H, W)
    x = imgs.reshape(B * N, *imgs.shape[2:])
    backbone = _vovnet(x, sd, trace) if config.backbone == "vovnet" else _resnet(x, sd, config, trace)
    feats = _fpn(backbone, sd, config.num_levels, _fpn_layout(config)[1])
    if trace is not None:
        trace["backbone"] = backbone
    mlvl_feats = [f.view(B, N, *f.shape[1:]) for f in feats]
    if trace is not None:
        trace["feats"] = mlvl_feats
    return _head(mlvl_feats, sd, config, lidar2img, img_shape)


# --------------------------------------------------------------------------------------------- decoding


class Decoded(NamedTuple):
    """One sample's NMSFreeCoder output (plus the query each detection came from), sorted by score."""

    query: Tensor  # (K,) int64, bbox_index = index // num_classes
    labels: Tensor  # (K,) int64, index % num_classes, ORIGINAL_CLASSES order
    scores: Tensor  # (K,) sigmoid scores, descending
    bboxes: Tensor  # (K, 9) denormalize_bbox: cx, cy, cz (gravity centre), w, l, h, rot, vx, vy


def denormalize_bbox(normalized_bboxes: Tensor, pc_range: Sequence[float] | None = None) -> Tensor:
    """core/bbox/util.denormalize_bbox: (..., 10) -> (..., 9); rot = atan2(sin row, cos row)."""
    rot_sine = normalized_bboxes[..., 6:7]
    rot_cosine = normalized_bboxes[..., 7:8]
    rot = torch.atan2(rot_sine, rot_cosine)
    cx = normalized_bboxes[..., 0:1]
    cy = normalized_bboxes[..., 1:2]
    cz = normalized_bboxes[..., 4:5]
    w = normalized_bboxes[..., 2:3].exp()
    l = normalized_bboxes[..., 3:4].exp()  # noqa: E741 (the original's name)
    h = normalized_bboxes[..., 5:6].exp()
    if normalized_bboxes.size(-1) > 8:
        vx = normalized_bboxes[:, 8:9]
        vy = normalized_bboxes[:, 9:10]
        return torch.cat([cx, cy, cz, w, l, h, rot, vx, vy], dim=-1)
    return torch.cat([cx, cy, cz, w, l, h, rot], dim=-1)


@torch.no_grad()
def original_decode(
    cls_scores: Tensor,
    bbox_preds: Tensor,
    max_num: int = 300,
    post_center_range: Sequence[float] | None = POST_CENTER_RANGE,
    score_threshold: float | None = None,
    pc_range: Sequence[float] = PC_RANGE,
) -> list[Decoded]:
    """NMSFreeCoder.decode of the last layer: cls_scores (B, Q, C) logits, bbox_preds (B, Q, 10) as
    `original_forward` returns them -> one `Decoded` per sample.

    Per sample: sigmoid, top ``max_num`` over the flattened (Q * C) scores, labels = index % C, query =
    index // C, denormalize_bbox, then keep centres inside ``post_center_range`` (inclusive) and, when
    ``score_threshold`` is truthy, scores above it (the original raises without a post_center_range).
    """
    if post_center_range is None:
        raise NotImplementedError("the original NMSFreeCoder needs a post_center_range")
    num_classes = cls_scores.shape[-1]
    results = []
    for scores_i, preds_i in zip(cls_scores, bbox_preds, strict=True):
        scores, indexs = scores_i.sigmoid().view(-1).topk(max_num)
        labels = indexs % num_classes
        bbox_index = indexs // num_classes
        final_box_preds = denormalize_bbox(preds_i[bbox_index], pc_range)
        pcr = torch.tensor(post_center_range, dtype=final_box_preds.dtype)
        mask = (final_box_preds[..., :3] >= pcr[:3]).all(1)
        mask &= (final_box_preds[..., :3] <= pcr[3:]).all(1)
        if score_threshold:
            mask &= scores > score_threshold
        results.append(Decoded(bbox_index[mask], labels[mask], scores[mask], final_box_preds[mask]))
    return results


# ------------------------------------------------------------------------------------- random weights


class _Init:
    """Seeded generators of realistic-scale tensors (float32, as checkpoints store them)."""

    def __init__(self, seed: int) -> None:
        self.gen = torch.Generator().manual_seed(seed)

    def normal(self, *shape: int, std: float = 1.0, mean: float = 0.0) -> Tensor:
        return torch.randn(*shape, generator=self.gen) * std + mean

    def uniform(self, *shape: int, low: float, high: float) -> Tensor:
        return torch.rand(*shape, generator=self.gen) * (high - low) + low

    def conv(self, out: int, inp: int, k: int) -> Tensor:
        """Kaiming-normal (fan_in, ReLU gain)."""
        return self.normal(out, inp, k, k, std=math.sqrt(2.0 / (inp * k * k)))

    def xavier(self, out: int, inp: int) -> Tensor:
        bound = math.sqrt(6.0 / (inp + out))
        return self.uniform(out, inp, low=-bound, high=bound)


def _put_bn(sd: dict, p: str, n: int, init: _Init, gamma: tuple[float, float] = (0.5, 1.5)) -> None:
    sd[p + ".weight"] = init.uniform(n, low=gamma[0], high=gamma[1])
    sd[p + ".bias"] = init.normal(n, std=0.2)
    sd[p + ".running_mean"] = init.normal(n, std=0.3)
    sd[p + ".running_var"] = init.uniform(n, low=0.5, high=2.0)
    sd[p + ".num_batches_tracked"] = torch.tensor(int(init.uniform(1, low=1e4, high=1e5)), dtype=torch.long)


def _put_linear(sd: dict, p: str, out: int, inp: int, init: _Init, bias_std: float = 0.1) -> None:
    sd[p + ".weight"] = init.xavier(out, inp)
    sd[p + ".bias"] = init.normal(out, std=bias_std)


def _put_ln(sd: dict, p: str, n: int, init: _Init) -> None:
    sd[p + ".weight"] = init.normal(n, std=0.1, mean=1.0)
    sd[p + ".bias"] = init.normal(n, std=0.1)


def _put_resnet(sd: dict, config: OriginalConfig, init: _Init) -> None:
    """img_backbone of the mmdet ResNet (see `random_original_state_dict`)."""
    sd["img_backbone.conv1.weight"] = init.conv(64, 3, 7)
    _put_bn(sd, "img_backbone.bn1", 64, init)
    inplanes = 64
    for s, num_blocks in enumerate(_BLOCKS[config.depth]):
        planes = 64 * 2**s
        for b in range(num_blocks):
            p = f"img_backbone.layer{s + 1}.{b}"
            sd[p + ".conv1.weight"] = init.conv(planes, inplanes, 1)
            _put_bn(sd, p + ".bn1", planes, init)
            sd[p + ".conv2.weight"] = init.conv(planes, planes, 3)
            if config.stage_with_dcn[s]:
                fan_in = planes * 9
                offset_w = init.normal(27, planes, 3, 3, std=0.02 / math.sqrt(fan_in))
                offset_b = torch.cat((init.normal(18, std=0.4), init.normal(9, std=1.0)))
                sd[p + ".conv2.conv_offset.weight"] = offset_w
                sd[p + ".conv2.conv_offset.bias"] = offset_b
            _put_bn(sd, p + ".bn2", planes, init)
            sd[p + ".conv3.weight"] = init.conv(planes * 4, planes, 1)
            _put_bn(sd, p + ".bn3", planes * 4, init, gamma=(0.1, 0.5))
            if b == 0:
                sd[p + ".downsample.0.weight"] = init.conv(planes * 4, inplanes, 1)
                _put_bn(sd, p + ".downsample.1", planes * 4, init, gamma=(0.1, 0.5))
            inplanes = planes * 4


def _put_vov_unit(sd: dict, p: str, out: int, inp: int, k: int, init: _Init) -> None:
    sd[p + "/conv.weight"] = init.conv(out, inp, k)
    _put_bn(sd, p + "/norm", out, init)


def _put_vovnet(sd: dict, init: _Init, spec: _VoVSpec = _V99) -> None:
    """img_backbone of the original VoVNet in module order: stem, then per stage and OSA module its
    ``layers``, ``concat`` and ``ese.fc``; then one forward pass over six random VoVNet-normalised 96 x 160 images
    sets every BN's running statistics near the activations' (`_calibrate_bn`) and scales the eSE weights
    (`_calibrate_ese`)."""
    stem = spec.stem
    _put_vov_unit(sd, "img_backbone.stem.stem_1", stem[0], 3, 3, init)
    _put_vov_unit(sd, "img_backbone.stem.stem_2", stem[1], stem[0], 3, init)
    _put_vov_unit(sd, "img_backbone.stem.stem_3", stem[2], stem[1], 3, init)
    in_ch = stem[2]
    for i, blocks in enumerate(spec.block_per_stage):
        stage_num, stage_ch, concat_ch = i + 2, spec.stage_conv_ch[i], spec.stage_out_ch[i]
        for b in range(blocks):
            name = f"OSA{stage_num}_{b + 1}"
            p = f"img_backbone.stage{stage_num}.{name}"
            c = in_ch
            for j in range(spec.layer_per_block):
                _put_vov_unit(sd, f"{p}.layers.{j}.{name}_{j}", stage_ch, c, 3, init)
                c = stage_ch
            cat = in_ch + spec.layer_per_block * stage_ch
            _put_vov_unit(sd, f"{p}.concat.{name}_concat", concat_ch, cat, 1, init)
            sd[p + ".ese.fc.weight"] = init.normal(concat_ch, concat_ch, 1, 1, std=1.0 / math.sqrt(concat_ch))
            sd[p + ".ese.fc.bias"] = init.normal(concat_ch, std=1.0)
            in_ch = concat_ch
    # calibration: a trained net's running statistics are those of its activations, else they drift with
    # depth (stage 4 adds 8 identity blocks) and the late eSE gates saturate at 0 or 1
    # (in float64, which this CPU build runs faster here; stored as float32)
    mean = torch.tensor(IMG_NORM_VOVNET["mean"]).view(1, 3, 1, 1)
    std = torch.tensor(IMG_NORM_VOVNET["std"]).view(1, 3, 1, 1)
    images = (init.uniform(6, 3, 96, 160, low=0.0, high=255.0) - mean) / std
    work = {k: (v.double() if v.is_floating_point() else v) for k, v in sd.items()}
    with torch.no_grad():
        _vovnet(images.double(), work, {"calibrate": init}, spec)
    sd.update({k: (v.float() if v.is_floating_point() else v) for k, v in work.items()})


def _calibrate_bn(x: Tensor, sd: dict, p: str, init: _Init) -> None:
    """Running statistics near the batch's own: mean + N(0, (0.1 sd)^2), var x U(0.8, 1.25) per channel."""
    n = x.shape[1]
    mean = x.mean(dim=(0, 2, 3))
    var = x.var(dim=(0, 2, 3))
    sd[p + ".running_mean"] = mean + init.normal(n, std=0.1).to(x.dtype) * var.sqrt()
    sd[p + ".running_var"] = var * init.uniform(n, low=0.8, high=1.25).to(x.dtype)


def _calibrate_ese(pooled: Tensor, sd: dict, p: str) -> None:
    """Scale the eSE fc weight so that its weight term has std 1.5 over the batch's pooled features (plus the
    N(0, 1) bias: most gates inside hsigmoid's linear range (-3, 3), spread over (0, 1))."""
    weight = sd[p + ".weight"]
    spread = F.conv2d(pooled, weight).std()
    sd[p + ".weight"] = weight * (1.5 / spread)


def random_original_state_dict(config: OriginalConfig = R101_DCN, seed: int = 0) -> dict[str, Tensor]:
    """Every parameter and buffer of the original network for ``config``, seeded, float32, original keys
    in the original module order (see the module docstring).

    Scales: convs kaiming-normal; BN gamma in [0.5, 1.5] ([0.1, 0.5] on the residual branch's bn3 and the
    projection shortcut, as trained ResNets), beta N(0, 0.2), running_mean N(0, 0.3), running_var in
    [0.5, 2]; DCN ``conv_offset`` weights N(0, (0.02 / sqrt(fan_in))^2) and biases N(0, 0.4^2) on the 18
    offset channels, N(0, 1) on the 9 mask logits (on caffe-normalised images: offsets of std ~0.5-1.5 px per
    layer, masks away from 1/2);
    linears xavier-uniform with N(0, 0.1) biases (attention_weights included: not the zero init);
    LayerNorms 1 + N(0, 0.1) / N(0, 0.1); query embedding N(0, 1); last class bias near the 0.01 prior.
    VoVNet (``config.backbone == "vovnet"``): convs kaiming-normal, BN gamma in [0.5, 1.5] and beta N(0, 0.2)
    with running statistics calibrated on six random 96 x 160 images (batch mean + N(0, (0.1 sd)^2), batch var x
    U(0.8, 1.25)), eSE fc biases N(0, 1) and weights scaled to a pre-activation spread of 1.5 there.
    """
    init = _Init(seed)
    sd: dict[str, Tensor] = {}
    if config.backbone == "vovnet":
        _put_vovnet(sd, init)
    else:
        _put_resnet(sd, config, init)
    # img_neck (mmdet FPN, ConvModule keys)
    C = config.embed_dims
    in_channels, start_level = _fpn_layout(config)
    for i, cin in enumerate(in_channels[start_level:]):
        sd[f"img_neck.lateral_convs.{i}.conv.weight"] = init.normal(
            C, cin, 1, 1, std=math.sqrt(3.0 / (cin + C))
        )
        sd[f"img_neck.lateral_convs.{i}.conv.bias"] = init.normal(C, std=0.1)
    for i in range(config.num_levels):
        sd[f"img_neck.fpn_convs.{i}.conv.weight"] = init.normal(C, C, 3, 3, std=math.sqrt(1.0 / (9 * C)))
        sd[f"img_neck.fpn_convs.{i}.conv.bias"] = init.normal(C, std=0.1)
    # pts_bbox_head
    head = "pts_bbox_head"
    sd[f"{head}.code_weights"] = torch.tensor([1.0] * 8 + [0.2] * (config.code_size - 8))
    sd[f"{head}.query_embedding.weight"] = init.normal(config.num_query, 2 * C)
    _put_linear(sd, f"{head}.transformer.reference_points", 3, C, init)
    for n in range(config.num_layers):
        p = f"{head}.transformer.decoder.layers.{n}"
        sd[p + ".attentions.0.attn.in_proj_weight"] = init.xavier(3 * C, C)
        sd[p + ".attentions.0.attn.in_proj_bias"] = init.normal(3 * C, std=0.1)
        _put_linear(sd, p + ".attentions.0.attn.out_proj", C, C, init)
        rows = config.num_cams * config.num_points * config.num_levels
        _put_linear(sd, p + ".attentions.1.attention_weights", rows, C, init, bias_std=0.5)
        _put_linear(sd, p + ".attentions.1.output_proj", C, C, init)
        _put_linear(sd, p + ".attentions.1.position_encoder.0", C, 3, init)
        _put_ln(sd, p + ".attentions.1.position_encoder.1", C, init)
        _put_linear(sd, p + ".attentions.1.position_encoder.3", C, C, init)
        _put_ln(sd, p + ".attentions.1.position_encoder.4", C, init)
        _put_linear(sd, p + ".ffns.0.layers.0.0", config.feedforward_channels, C, init)
        _put_linear(sd, p + ".ffns.0.layers.1", C, config.feedforward_channels, init)
        for k in range(3):
            _put_ln(sd, p + f".norms.{k}", C, init)
    for n in range(config.num_layers):
        p = f"{head}.cls_branches.{n}"
        for i in range(config.num_reg_fcs):
            _put_linear(sd, f"{p}.{3 * i}", C, C, init)
            _put_ln(sd, f"{p}.{3 * i + 1}", C, init)
        _put_linear(sd, f"{p}.{3 * config.num_reg_fcs}", config.num_classes, C, init)
        sd[f"{p}.{3 * config.num_reg_fcs}.bias"] = init.normal(
            config.num_classes, std=0.5, mean=-math.log(99.0)
        )
    for n in range(config.num_layers):
        p = f"{head}.reg_branches.{n}"
        for i in range(config.num_reg_fcs):
            _put_linear(sd, f"{p}.{2 * i}", C, C, init)
        _put_linear(sd, f"{p}.{2 * config.num_reg_fcs}", config.code_size, C, init)
    return sd
