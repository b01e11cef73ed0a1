"""ResNet image backbone with torchvision parameter names, and a frozen BatchNorm.

The module tree mirrors ``torchvision.models.resnet`` exactly (``conv1``, ``bn1``, ``layer1``..``layer4``; blocks
with ``conv1/bn1/conv2/bn2[/conv3/bn3]`` and ``downsample.0/.1``) minus the classifier, so a torchvision
``resnet*.pth`` file (including its ``fc.*`` and ``num_batches_tracked`` entries) loads with ``strict=True``.
mmdet's ResNet uses the same names, so DETR3D's ``img_backbone.*`` keys map on by stripping the prefix.
Freezing follows mmdet: ``frozen_stages`` stops gradients and keeps those modules in eval mode.
``stage_with_dcn`` makes every Bottleneck ``conv2`` of a stage a DCNv2 layer (`ModulatedDeformConv2dPack`,
mmdet 2.x ``dcn=dict(type="DCNv2", deform_groups=1, fallback_on_stride=False)``), adding the checkpoint's
``layerX.Y.conv2.conv_offset.{weight,bias}`` keys next to ``layerX.Y.conv2.weight``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from detr3d.models.dcn import ModulatedDeformConv2dPack

__all__ = ["FrozenBatchNorm2d", "ResNet", "StagedBackbone"]

#: depth -> (block kind, blocks per stage), as in the ResNet paper / torchvision.
_ARCH: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}
_STYLES = ("pytorch", "caffe")
_NORMS = ("frozen", "batch")


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine terms, all stored as buffers (never trained).

    ``y = (x - running_mean) / sqrt(running_var + eps) * weight + bias`` per channel; x: (B, C, H, W).
    Loading ignores a ``num_batches_tracked`` entry, so BatchNorm2d state dicts (torchvision, mmdet) load.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, C, H, W) -> (B, C, H, W)."""
        scale = self.weight * torch.rsqrt(self.running_var + self.eps)
        shift = self.bias - self.running_mean * scale
        return x * scale.view(1, -1, 1, 1) + shift.view(1, -1, 1, 1)

    def extra_repr(self) -> str:
        return f"{self.num_features}, eps={self.eps}"


def _norm(kind: str, channels: int) -> nn.Module:
    return FrozenBatchNorm2d(channels) if kind == "frozen" else nn.BatchNorm2d(channels)


def _downsample(inplanes: int, outplanes: int, stride: int, norm: str) -> nn.Sequential | None:
    """Projection shortcut (``downsample.0`` 1x1 conv, ``downsample.1`` norm) when the shape changes."""
    if stride == 1 and inplanes == outplanes:
        return None
    return nn.Sequential(nn.Conv2d(inplanes, outplanes, 1, stride=stride, bias=False), _norm(norm, outplanes))


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual (ResNet-18/34); the stride sits in ``conv1`` whatever the style."""

    expansion = 1

    def __init__(
        self, inplanes: int, planes: int, stride: int, norm: str, style: str, dcn: bool = False
    ) -> None:
        super().__init__()
        if dcn:
            raise ValueError("stage_with_dcn: DCN is implemented for Bottleneck blocks (depth 50, 101) only")
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = _norm(norm, planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = _norm(norm, planes)
        self.downsample = _downsample(inplanes, planes, stride, norm)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, inplanes, H, W) -> (B, planes, H / stride, W / stride)."""
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 -> 1x1 (x4 channels) with a residual (ResNet-50/101).

    style "pytorch" puts the stride in the 3x3 ``conv2`` (torchvision, "ResNet v1.5"); "caffe" puts it in
    the first 1x1 ``conv1`` (original MSRA/Detectron weights, used by the DETR3D R101 config).
    With ``dcn``, ``conv2`` is a DCNv2 layer with conv2's stride (mmdet's ``fallback_on_stride=False``: also the
    stage's strided first block in pytorch style).
    """

    expansion = 4

    def __init__(
        self, inplanes: int, planes: int, stride: int, norm: str, style: str, dcn: bool = False
    ) -> None:
        super().__init__()
        stride_1x1, stride_3x3 = (stride, 1) if style == "caffe" else (1, stride)
        outplanes = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, stride=stride_1x1, bias=False)
        self.bn1 = _norm(norm, planes)
        self.conv2: nn.Module
        if dcn:
            self.conv2 = ModulatedDeformConv2dPack(
                planes, planes, 3, stride=stride_3x3, padding=1, dilation=1, deform_groups=1, bias=False
            )
        else:
            self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride_3x3, padding=1, bias=False)
        self.bn2 = _norm(norm, planes)
        self.conv3 = nn.Conv2d(planes, outplanes, 1, bias=False)
        self.bn3 = _norm(norm, outplanes)
        self.downsample = _downsample(inplanes, outplanes, stride, norm)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, inplanes, H, W) -> (B, 4 * planes, H / stride, W / stride)."""
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


def _drop_fc(module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
    """Load pre-hook: discard the ImageNet classifier (``fc.*``) that torchvision checkpoints carry."""
    for key in [k for k in state_dict if k.startswith(prefix + "fc.")]:
        del state_dict[key]


class StagedBackbone(nn.Module):
    """What mmdet's backbones share: ``frozen_stages`` (the modules of `_frozen_modules` get no gradients
    and stay in eval mode) and ``norm_eval`` (every BatchNorm in eval mode during training)."""

    norm_eval: bool

    def _frozen_modules(self) -> list[nn.Module]:
        raise NotImplementedError

    def _freeze_stages(self) -> None:
        for module in self._frozen_modules():
            for p in module.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> StagedBackbone:
        """Set train/eval mode, then force frozen stages (and, with norm_eval, all BatchNorms) to eval."""
        super().train(mode)
        if mode:
            for module in self._frozen_modules():
                module.eval()
            if self.norm_eval:
                for m in self.modules():
                    if isinstance(m, nn.modules.batchnorm._BatchNorm):  # also SyncBatchNorm
                        m.eval()
        return self


class ResNet(StagedBackbone):
    """ResNet-18/34/50/101 feature extractor (no pooling head, no ``fc``).

    Args:
        depth: 18, 34 (BasicBlock) or 50, 101 (Bottleneck).
        out_indices: which of layer1..layer4 (0..3) to return; strides 4, 8, 16, 32. Layers after the last
            requested one are still built (so checkpoints load strictly) but not run.
        frozen_stages: -1 freezes nothing, 0 the stem (conv1, bn1), k in 1..4 the stem and layer1..layerk:
            requires_grad False and kept in eval mode even under ``.train()`` (as mmdet).
        norm: "frozen" (FrozenBatchNorm2d, statistics and affine fixed, as DETR3D's ``requires_grad=False``
            BN) or "batch" (nn.BatchNorm2d).
        norm_eval: with norm="batch", keep every BatchNorm in eval mode during training (running stats and
            batch statistics untouched); its affine parameters still train unless frozen by ``frozen_stages``.
        style: "pytorch" or "caffe" stride placement in Bottleneck (no effect on BasicBlock); pair it with
            the input convention of `detr3d.datasets.sample.NORMALIZATIONS`.
        stage_with_dcn: per stage (layer1..layer4), make every Bottleneck ``conv2`` a DCNv2
            `ModulatedDeformConv2dPack` (deform_groups 1, no bias; mmdet's ``fallback_on_stride=False``).
            The published DETR3D R101 uses (False, False, True, True). Not available for depth 18/34.
    """

    def __init__(
        self,
        depth: int,
        out_indices: Sequence[int] = (0, 1, 2, 3),
        frozen_stages: int = 1,
        norm: str = "frozen",
        norm_eval: bool = True,
        style: str = "pytorch",
        stage_with_dcn: Sequence[bool] = (False, False, False, False),
    ) -> None:
        super().__init__()
        if depth not in _ARCH:
            raise ValueError(f"depth: expected one of {sorted(_ARCH)}, got {depth!r}")
        if style not in _STYLES:
            raise ValueError(f"style: expected one of {_STYLES}, got {style!r}")
        if norm not in _NORMS:
            raise ValueError(f"norm: expected one of {_NORMS}, got {norm!r}")
        indices = tuple(out_indices)
        if not indices or len(set(indices)) != len(indices) or any(i not in range(4) for i in indices):
            raise ValueError(f"out_indices: expected distinct values in 0..3, got {out_indices!r}")
        if frozen_stages not in range(-1, 5):
            raise ValueError(f"frozen_stages: expected -1..4, got {frozen_stages!r}")
        dcn_stages = tuple(stage_with_dcn)
        if len(dcn_stages) != 4 or not all(isinstance(v, bool) for v in dcn_stages):
            raise ValueError(f"stage_with_dcn: expected 4 booleans (layer1..layer4), got {stage_with_dcn!r}")
        if any(dcn_stages) and _ARCH[depth][0] != "bottleneck":
            raise ValueError(
                f"stage_with_dcn: DCN needs Bottleneck blocks (depth 50, 101), got depth {depth}"
            )
        self.depth = depth
        self.out_indices = tuple(sorted(indices))
        self.frozen_stages = frozen_stages
        self.norm = norm
        self.norm_eval = norm_eval
        self.style = style
        self.stage_with_dcn = dcn_stages

        kind, blocks = _ARCH[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = _norm(norm, 64)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = 64
        self._stage_channels: list[int] = []
        for i, n in enumerate(blocks):
            planes = 64 * 2**i
            stride = 1 if i == 0 else 2
            layers = []
            for j in range(n):
                layers.append(block(inplanes, planes, stride if j == 0 else 1, norm, style, dcn_stages[i]))
                inplanes = planes * block.expansion
            self.add_module(f"layer{i + 1}", nn.Sequential(*layers))
            self._stage_channels.append(inplanes)

        self._init_weights()
        self._freeze_stages()
        self.register_load_state_dict_pre_hook(_drop_fc)
        self.train()

    @property
    def out_channels(self) -> list[int]:
        """Channels of each returned map, in ``out_indices`` order (all four: 64..512 or 256..2048)."""
        return [self._stage_channels[i] for i in self.out_indices]

    def _init_weights(self) -> None:
        """torchvision's init: kaiming-normal (fan_out, relu) convs; BatchNorm weight 1, bias 0.

        A DCN ``conv2`` gets the same kaiming weight as the plain one and a zero ``conv_offset`` (mmdet).
        """
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, ModulatedDeformConv2dPack)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.modules():
            if isinstance(m, ModulatedDeformConv2dPack):
                m.zero_offsets()

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages < 0:
            return []
        return [self.conv1, self.bn1] + [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]

    def forward(self, x: Tensor) -> list[Tensor]:
        """x: (B, 3, H, W) normalised images -> maps (B, out_channels[k], ~H / s, ~W / s), s = 4 * 2**idx.

        Each stride-2 step rounds up (conv padding), e.g. H = 900 gives 225, 113, 57, 29.
        """
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        outs = []
        for i in range(self.out_indices[-1] + 1):
            x = getattr(self, f"layer{i + 1}")(x)
            if i in self.out_indices:
                outs.append(x)
        return outs
