"""VoVNetV2 image backbone (DD3D's, as shipped in DETR3D's plugin), with the original parameter names.

The module tree reproduces DETR3D's ``projects/mmdet3d_plugin/models/backbones/vovnet.py`` where names depend
on it, so the ``img_backbone.*`` keys of ``detr3d_vovnet_trainval.pth`` load with ``strict=True`` after the
prefix is stripped: ``stem`` (``stem_1``..``stem_3`` conv units), ``stage2``..``stage5`` (``nn.Sequential`` of
an optional ``Pooling`` max-pool and ``OSA{s}_{b}`` modules), each OSA module with ``layers.{i}`` conv units,
``concat`` and ``ese.fc``. A conv unit is an ``nn.Sequential`` with children ``"{name}_{postfix}/conv"``,
``"/norm"``, ``"/relu"`` (depthwise: ``/dw_conv3x3``, ``/pw_conv1x1``, ``/pw_norm``, ``/pw_relu``).
The facts, with their source paths, are in ``docs/vovnet_facts.md``.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from detr3d.models.backbone import FrozenBatchNorm2d, StagedBackbone

__all__ = ["STAGE_SPECS", "VoVNet", "VoVNetSpec"]


class VoVNetSpec(NamedTuple):
    """Channels and depths of a VoVNet variant (the original's ``_STAGE_SPECS`` entries)."""

    stem: tuple[int, int, int]
    stage_conv_ch: tuple[int, int, int, int]
    stage_out_ch: tuple[int, int, int, int]
    layer_per_block: int
    block_per_stage: tuple[int, int, int, int]
    ese: bool  # recorded as in the original; the original builds an eSE in every OSA module regardless
    dw: bool


_WIDE = ((128, 160, 192, 224), (256, 512, 768, 1024))
_SLIM = ((64, 80, 96, 112), (112, 256, 384, 512))

#: The original's stage specs by name; DETR3D's published test-set model uses "V-99-eSE".
STAGE_SPECS: dict[str, VoVNetSpec] = {
    "V-19-slim-dw-eSE": VoVNetSpec((64, 64, 64), *_SLIM, 3, (1, 1, 1, 1), True, True),
    "V-19-dw-eSE": VoVNetSpec((64, 64, 64), *_WIDE, 3, (1, 1, 1, 1), True, True),
    "V-19-slim-eSE": VoVNetSpec((64, 64, 128), *_SLIM, 3, (1, 1, 1, 1), True, False),
    "V-19-eSE": VoVNetSpec((64, 64, 128), *_WIDE, 3, (1, 1, 1, 1), True, False),
    "V-39-eSE": VoVNetSpec((64, 64, 128), *_WIDE, 5, (1, 1, 2, 2), True, False),
    "V-57-eSE": VoVNetSpec((64, 64, 128), *_WIDE, 5, (1, 1, 4, 3), True, False),
    "V-99-eSE": VoVNetSpec((64, 64, 128), *_WIDE, 5, (1, 3, 9, 3), True, False),
}
_NORMS = ("batch", "frozen")
_FEATURES = ("stem", "stage2", "stage3", "stage4", "stage5")
_STRIDES = (4, 4, 8, 16, 32)


def _norm(kind: str, channels: int) -> nn.Module:
    return FrozenBatchNorm2d(channels) if kind == "frozen" else nn.BatchNorm2d(channels)


def _conv_unit(
    cin: int, cout: int, name: str, postfix: str | int, norm: str, kernel: int = 3, stride: int = 1
) -> nn.Sequential:
    """conv (no bias, 'same' padding) -> BN -> ReLU, children ``{name}_{postfix}/conv|norm|relu``."""
    unit = f"{name}_{postfix}"
    conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False)
    return nn.Sequential(
        OrderedDict(
            [
                (f"{unit}/conv", conv),
                (f"{unit}/norm", _norm(norm, cout)),
                (f"{unit}/relu", nn.ReLU(inplace=True)),
            ]
        )
    )


def _dw_unit(cin: int, cout: int, name: str, postfix: str | int, norm: str, stride: int = 1) -> nn.Sequential:
    """Depthwise 3x3 (groups = cout) -> pointwise 1x1 -> BN -> ReLU, children ``{name}_{postfix}/dw_conv3x3``,
    ``/pw_conv1x1``, ``/pw_norm``, ``/pw_relu``."""
    unit = f"{name}_{postfix}"
    return nn.Sequential(
        OrderedDict(
            [
                (
                    f"{unit}/dw_conv3x3",
                    nn.Conv2d(cin, cout, 3, stride=stride, padding=1, groups=cout, bias=False),
                ),
                (f"{unit}/pw_conv1x1", nn.Conv2d(cin, cout, 1, bias=False)),
                (f"{unit}/pw_norm", _norm(norm, cout)),
                (f"{unit}/pw_relu", nn.ReLU(inplace=True)),
            ]
        )
    )


class Hsigmoid(nn.Module):
    """Hard sigmoid ``relu6(x + 3) / 6``."""

    def forward(self, x: Tensor) -> Tensor:
        return F.relu6(x + 3.0) / 6.0


class ESE(nn.Module):
    """Effective squeeze-excitation: ``x * hsigmoid(fc(mean_hw(x)))``, ``fc`` a biased 1x1 conv C -> C."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.avg_pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Conv2d(channels, channels, 1)
        self.hsigmoid = Hsigmoid()

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, C, H, W) -> (B, C, H, W)."""
        return x * self.hsigmoid(self.fc(self.avg_pool(x)))


class OSAModule(nn.Module):
    """One-shot aggregation: a chain of ``layer_per_block`` conv units, the block input and every
    intermediate map concatenated, a 1x1 conv unit to ``concat_ch``, eSE, then ``+ input`` if ``identity``.

    With ``depthwise`` and ``in_ch != stage_ch`` a 1x1 ``conv_reduction`` precedes the chain (the concat
    still takes the unreduced input).
    """

    def __init__(
        self,
        in_ch: int,
        stage_ch: int,
        concat_ch: int,
        layer_per_block: int,
        name: str,
        norm: str,
        identity: bool = False,
        depthwise: bool = False,
    ) -> None:
        super().__init__()
        if identity and in_ch != concat_ch:
            raise ValueError(f"identity needs in_ch == concat_ch, got {in_ch} and {concat_ch}")
        self.identity = identity
        self.depthwise = depthwise
        self.is_reduced = depthwise and in_ch != stage_ch
        self.layers = nn.ModuleList()  # registered first, as the original (state-dict order)
        if self.is_reduced:
            self.conv_reduction = _conv_unit(in_ch, stage_ch, f"{name}_reduction", "0", norm, kernel=1)
        cin = in_ch
        for i in range(layer_per_block):
            if depthwise:
                self.layers.append(_dw_unit(stage_ch, stage_ch, name, i, norm))
            else:
                self.layers.append(_conv_unit(cin, stage_ch, name, i, norm))
            cin = stage_ch
        self.concat = _conv_unit(
            in_ch + layer_per_block * stage_ch, concat_ch, name, "concat", norm, kernel=1
        )
        self.ese = ESE(concat_ch)

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, in_ch, H, W) -> (B, concat_ch, H, W)."""
        outputs = [x]
        y = self.conv_reduction(x) if self.is_reduced else x
        for layer in self.layers:
            y = layer(y)
            outputs.append(y)
        out = self.ese(self.concat(torch.cat(outputs, dim=1)))
        return out + x if self.identity else out


def _stage(
    stage_num: int, in_ch: int, stage_ch: int, concat_ch: int, blocks: int, layers: int, norm: str, dw: bool
) -> nn.Sequential:
    """``Pooling`` (max 3x3, stride 2, ceil mode; not in stage 2), ``OSA{s}_1``, then identity ``OSA{s}_{b}``."""
    stage = nn.Sequential()
    if stage_num != 2:
        stage.add_module("Pooling", nn.MaxPool2d(kernel_size=3, stride=2, ceil_mode=True))
    for b in range(1, blocks + 1):
        name = f"OSA{stage_num}_{b}"
        cin = in_ch if b == 1 else concat_ch
        stage.add_module(name, OSAModule(cin, stage_ch, concat_ch, layers, name, norm, b > 1, dw))
    return stage


class VoVNet(StagedBackbone):
    """VoVNetV2 feature extractor (DD3D / DETR3D), e.g. "V-99-eSE": maps of stages 2-5, 256..1024 channels.

    Args:
        spec_name: a key of `STAGE_SPECS`.
        out_features: which of "stem", "stage2".."stage5" to return (strides 4, 4, 8, 16, 32), always in that
            order. Stages after the last requested one are built (checkpoints load strictly) but not run.
        frozen_stages: -1 freezes nothing, 0 the stem, k in 1..4 the stem and stage2..stage{k+1}:
            requires_grad False and kept in eval mode even under ``.train()`` (DETR3D's config: 1).
        norm: "batch" (nn.BatchNorm2d, the original; state dict identical, ``num_batches_tracked`` included) or
            "frozen" (FrozenBatchNorm2d everywhere: same forward in eval mode, nothing trains in the norms;
            original state dicts still load strictly).
        norm_eval: with norm="batch", keep every BatchNorm in eval mode during training; its affine
            parameters still train outside the frozen stages (DETR3D's config: True).
        input_ch: input image channels.

    Weights keep PyTorch's default init, as the original (whose kaiming init call is commented out); the
    published model loads everything from a checkpoint. Input convention of the published model: BGR,
    mean (103.530, 116.280, 123.675), std (57.375, 57.120, 58.395).
    """

    def __init__(
        self,
        spec_name: str = "V-99-eSE",
        out_features: Sequence[str] = ("stage2", "stage3", "stage4", "stage5"),
        frozen_stages: int = 1,
        norm: str = "batch",
        norm_eval: bool = True,
        input_ch: int = 3,
    ) -> None:
        super().__init__()
        if spec_name not in STAGE_SPECS:
            raise ValueError(f"spec_name: expected one of {tuple(STAGE_SPECS)}, got {spec_name!r}")
        if norm not in _NORMS:
            raise ValueError(f"norm: expected one of {_NORMS}, got {norm!r}")
        features = tuple(out_features)
        if not features or len(set(features)) != len(features) or any(f not in _FEATURES for f in features):
            raise ValueError(f"out_features: expected distinct names of {_FEATURES}, got {out_features!r}")
        if frozen_stages not in range(-1, 5):
            raise ValueError(f"frozen_stages: expected -1..4, got {frozen_stages!r}")
        spec = STAGE_SPECS[spec_name]
        self.spec_name = spec_name
        self.spec = spec
        self.out_features = tuple(f for f in _FEATURES if f in features)
        self.frozen_stages = frozen_stages
        self.norm = norm
        self.norm_eval = norm_eval

        s0, s1, s2 = spec.stem
        if spec.dw:
            stem_2 = _dw_unit(s0, s1, "stem", "2", norm)
            stem_3 = _dw_unit(s1, s2, "stem", "3", norm, stride=2)
        else:
            stem_2 = _conv_unit(s0, s1, "stem", "2", norm)
            stem_3 = _conv_unit(s1, s2, "stem", "3", norm, stride=2)
        # One flat Sequential, as the original: keys are stem.stem_1/conv.weight, ...
        self.stem = nn.Sequential(
            OrderedDict(
                [*_conv_unit(input_ch, s0, "stem", "1", norm, stride=2).named_children()]
                + [*stem_2.named_children()]
                + [*stem_3.named_children()]
            )
        )
        in_chs = (s2, *spec.stage_out_ch[:-1])
        for i in range(4):
            stage = _stage(
                i + 2,
                in_chs[i],
                spec.stage_conv_ch[i],
                spec.stage_out_ch[i],
                spec.block_per_stage[i],
                spec.layer_per_block,
                norm,
                spec.dw,
            )
            self.add_module(f"stage{i + 2}", stage)
        self._channels = dict(zip(_FEATURES, (s2, *spec.stage_out_ch), strict=True))

        self._freeze_stages()
        self.train()

    @property
    def out_channels(self) -> list[int]:
        """Channels of each returned map, in ``out_features`` order (V-99-eSE stages 2-5: 256, 512, 768, 1024)."""
        return [self._channels[f] for f in self.out_features]

    @property
    def out_strides(self) -> list[int]:
        """Stride of each returned map relative to the input (stages 2-5: 4, 8, 16, 32)."""
        return [_STRIDES[_FEATURES.index(f)] for f in self.out_features]

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages < 0:
            return []
        return [self.stem] + [getattr(self, f"stage{i + 1}") for i in range(1, self.frozen_stages + 1)]

    def forward(self, x: Tensor) -> list[Tensor]:
        """x: (B, input_ch, H, W) normalised images -> maps (B, out_channels[k], h_k, w_k).

        The stem halves twice with padded stride-2 convs (``ceil(n / 2)``); stages 3-5 each start with a
        ceil-mode 3x3 max-pool (``ceil((n - 3) / 2) + 1``): 928 x 1600 gives 232 x 400, 116 x 200, 58 x 100,
        29 x 50.
        """
        x = self.stem(x)
        outs = [x] if "stem" in self.out_features else []
        for name in _FEATURES[1 : _FEATURES.index(self.out_features[-1]) + 1]:
            x = getattr(self, name)(x)
            if name in self.out_features:
                outs.append(x)
        return outs
