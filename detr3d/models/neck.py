"""Feature pyramid neck, as mmdet's FPN with ``add_extra_convs="on_output"`` (the DETR3D config).

Parameter names (plain ``nn.Conv2d`` with bias, so a converter maps mmdet's ``ConvModule`` keys by dropping
``.conv``): ``lateral_convs.{i}.weight/bias`` <- ``img_neck.lateral_convs.{i}.conv.weight/bias`` and
``fpn_convs.{j}.weight/bias`` <- ``img_neck.fpn_convs.{j}.conv.weight/bias``. ``lateral_convs.{i}`` is the 1x1
conv on ``inputs[start_level + i]``; ``fpn_convs.{i}`` its 3x3 output conv; ``fpn_convs.{k}`` for k >= the
number of laterals are the extra stride-2 convs (``fpn_convs.3`` in the DETR3D setting).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["FPN"]


class FPN(nn.Module):
    """Top-down feature pyramid with extra stride-2 levels on the last output.

    Args:
        in_channels: channels of each backbone map, finest first (e.g. ``ResNet.out_channels``).
        out_channels: channels of every output level.
        start_level: first input used; DETR3D uses 1 (drops the stride-4 map), so outputs are strides
            8, 16, 32 from the backbone plus 64 from the extra conv.
        num_outs: number of outputs; ``num_outs - (len(in_channels) - start_level)`` extra levels are added.
        relu_before_extra_convs: as mmdet, ReLU the previous level before the 2nd, 3rd, ... extra conv. The
            first extra conv reads the raw last output, so with a single extra level (the DETR3D setting,
            num_outs=4) the flag has no effect; it matters only for num_outs=5+.
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        out_channels: int = 256,
        start_level: int = 1,
        num_outs: int = 4,
        relu_before_extra_convs: bool = True,
    ) -> None:
        super().__init__()
        in_channels = list(in_channels)
        if not in_channels or any(not isinstance(c, int) or c <= 0 for c in in_channels):
            raise ValueError(f"in_channels: expected a non-empty list of positive ints, got {in_channels!r}")
        if out_channels <= 0:
            raise ValueError(f"out_channels: expected a positive int, got {out_channels!r}")
        if start_level not in range(len(in_channels)):
            raise ValueError(f"start_level: expected 0..{len(in_channels) - 1}, got {start_level!r}")
        num_laterals = len(in_channels) - start_level
        if num_outs < num_laterals:
            raise ValueError(f"num_outs: expected >= {num_laterals} (inputs used), got {num_outs!r}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.start_level = start_level
        self.num_outs = num_outs
        self.relu_before_extra_convs = relu_before_extra_convs

        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels[start_level:])
        self.fpn_convs = nn.ModuleList(
            nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in range(num_laterals)
        )
        for _ in range(num_outs - num_laterals):
            self.fpn_convs.append(nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, inputs: Sequence[Tensor]) -> list[Tensor]:
        """inputs: ``len(in_channels)`` maps (B, in_channels[i], H_i, W_i), finest first ->
        ``num_outs`` maps (B, out_channels, H_k, W_k): H_k = H_{start_level + k} for backbone levels, then
        each extra level halves rounding up (29x50 -> 15x25).
        """
        if len(inputs) != len(self.in_channels):
            raise ValueError(f"inputs: expected {len(self.in_channels)} feature maps, got {len(inputs)}")
        feats = inputs[self.start_level :]
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, feats, strict=True)]
        for i in range(len(laterals) - 1, 0, -1):
            up = F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
            laterals[i - 1] = laterals[i - 1] + up
        outs = [self.fpn_convs[i](lat) for i, lat in enumerate(laterals)]
        for k in range(len(laterals), self.num_outs):
            x = outs[-1]
            if self.relu_before_extra_convs and k > len(laterals):
                x = F.relu(x)
            outs.append(self.fpn_convs[k](x))
        return outs
