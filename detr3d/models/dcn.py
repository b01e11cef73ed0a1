"""Modulated deformable convolution (DCNv2) in plain PyTorch, with mmcv 1.x semantics and parameter names.

`ModulatedDeformConv2dPack` stores what mmcv's ``ModulatedDeformConv2dPack`` stores (``weight``
(Cout, C, kh, kw), ``bias`` if any, and ``conv_offset``, an ``nn.Conv2d(C, 3 * deform_groups * kh * kw, ...)``
with bias), so the DETR3D R101 checkpoint's ``layer{3,4}.*.conv2.*`` tensors load unchanged. Semantics (mmcv
``mmcv/ops/modulated_deform_conv.py`` and ``modulated_deformable_im2col_cpu_kernel`` /
``dmcn_im2col_bilinear_cpu`` in ``mmcv/ops/csrc/pytorch/cpu/modulated_deform_conv.cpp``):

- ``o1, o2, m = conv_offset(x).chunk(3, 1)``; ``offset = cat(o1, o2)``; ``mask = sigmoid(m)``.
- offset (B, 2 * G * K, Ho, Wo), K = kh * kw, viewed (B, G, K, 2, Ho, Wo): channel ``g * 2K + 2k`` is the row
  (y) and ``g * 2K + 2k + 1`` the column (x) shift of tap ``k = i * kw + j`` for deform group g; mask
  (B, G * K, Ho, Wo) viewed (B, G, K, Ho, Wo). Deform group g covers input channels ``[g C/G, (g+1) C/G)``.
- tap (i, j) of output (ho, wo) reads ``(ho * sh - ph + i * dh + dy, wo * sw - pw + j * dw + dx)``
  bilinearly: 0 unless ``-1 < y < H`` and ``-1 < x < W``; inside that band, corners outside the image
  contribute 0. The value is multiplied by the tap's mask; the columns then meet ``weight`` as in a plain
  convolution (groups = 1).

The implementation is one gather for all taps: the bilinear corner weights (times the mask) are computed once
per (pixel, tap, deform group) and shared by every channel; ``F.embedding_bag(mode="sum",
per_sample_weights=...)`` then gathers the four corner rows of a channels-last view of the input and sums them
in one pass (no 4x intermediate), giving im2col columns (B * Ho * Wo, K * C) for a single matmul. Everything is
differentiable by autograd (w.r.t. input, offset, mask, weight, bias) and runs on any device and float dtype.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ModulatedDeformConv2dPack", "aten_decompositions", "modulated_deform_conv2d", "onnx_translations"]


def _pair(value: int | tuple[int, int], name: str) -> tuple[int, int]:
    pair = (value, value) if isinstance(value, int) else tuple(value)
    if len(pair) != 2 or not all(isinstance(v, int) for v in pair):
        raise ValueError(f"{name}: expected an int or a pair of ints, got {value!r}")
    return pair  # type: ignore[return-value]


def _output_size(size: int, kernel: int, stride: int, padding: int, dilation: int) -> int:
    return (size + 2 * padding - dilation * (kernel - 1) - 1) // stride + 1


def modulated_deform_conv2d(
    input: Tensor,
    offset: Tensor,
    mask: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    dilation: int | tuple[int, int] = 1,
    deform_groups: int = 1,
) -> Tensor:
    """mmcv's ``modulated_deform_conv2d`` with groups = 1.

    Args:
        input: (B, C, H, W).
        offset: (B, 2 * deform_groups * kh * kw, Ho, Wo), (dy, dx) pairs per tap (layout in the module doc).
        mask: (B, deform_groups * kh * kw, Ho, Wo), multiplies each tap's sample (mmcv passes sigmoid logits).
        weight: (Cout, C, kh, kw). bias: (Cout,) or None.
        stride, padding, dilation: as ``F.conv2d`` (int or pair).
        deform_groups: G, dividing C into G contiguous groups with their own offsets and masks.

    Returns:
        (B, Cout, Ho, Wo), Ho = (H + 2 ph - dh (kh - 1) - 1) // sh + 1 (likewise Wo); channels-last memory if
        ``input`` is channels-last, else contiguous.
    """
    if torch.compiler.is_exporting():  # one node for the exporters (ONNX: DeformConv); eager never comes here
        return torch.ops.detr3d.modulated_deform_conv2d(
            input,
            offset,
            mask,
            weight,
            bias,
            list(_pair(stride, "stride")),
            list(_pair(padding, "padding")),
            list(_pair(dilation, "dilation")),
            deform_groups,
        )
    return _modulated_deform_conv2d(
        input, offset, mask, weight, bias, stride, padding, dilation, deform_groups
    )


def _modulated_deform_conv2d(
    input: Tensor,
    offset: Tensor,
    mask: Tensor,
    weight: Tensor,
    bias: Tensor | None,
    stride: int | tuple[int, int],
    padding: int | tuple[int, int],
    dilation: int | tuple[int, int],
    deform_groups: int,
) -> Tensor:
    sh, sw = _pair(stride, "stride")
    ph, pw = _pair(padding, "padding")
    dh, dw = _pair(dilation, "dilation")
    if input.dim() != 4:
        raise ValueError(f"input: expected a 4-D (B, C, H, W) tensor, got shape {tuple(input.shape)}")
    if weight.dim() != 4:
        raise ValueError(f"weight: expected a 4-D (Cout, C, kh, kw) tensor, got shape {tuple(weight.shape)}")
    B, C, H, W = input.shape
    Cout, Cw, kh, kw = weight.shape
    if Cw != C:
        raise ValueError(
            f"weight: expected {C} input channels (input has {C}), got shape {tuple(weight.shape)}"
        )
    if deform_groups < 1 or C % deform_groups:
        raise ValueError(
            f"deform_groups: expected a positive divisor of the {C} input channels, got {deform_groups}"
        )
    if min(sh, sw, dh, dw) < 1 or min(ph, pw) < 0:
        raise ValueError(
            f"stride/dilation must be >= 1 and padding >= 0, got {stride}, {dilation}, {padding}"
        )
    Ho, Wo = _output_size(H, kh, sh, ph, dh), _output_size(W, kw, sw, pw, dw)
    if Ho < 1 or Wo < 1:
        raise ValueError(f"input: {H}x{W} is too small for the kernel (output would be {Ho}x{Wo})")
    G, K = deform_groups, kh * kw
    if tuple(offset.shape) != (B, 2 * G * K, Ho, Wo):
        raise ValueError(f"offset: expected shape {(B, 2 * G * K, Ho, Wo)}, got {tuple(offset.shape)}")
    if tuple(mask.shape) != (B, G * K, Ho, Wo):
        raise ValueError(f"mask: expected shape {(B, G * K, Ho, Wo)}, got {tuple(mask.shape)}")
    if bias is not None and tuple(bias.shape) != (Cout,):
        raise ValueError(f"bias: expected shape {(Cout,)}, got {tuple(bias.shape)}")

    device = input.device
    # Coordinates in at least float32 (half precision cannot hold pixel positions to sub-pixel accuracy).
    cdtype = torch.promote_types(offset.dtype, torch.float32)
    off = offset.to(cdtype).view(B, G, K, 2, Ho, Wo).permute(0, 4, 5, 2, 1, 3)  # (B, Ho, Wo, K, G, 2)
    mod = mask.to(cdtype).view(B, G, K, Ho, Wo).permute(0, 3, 4, 2, 1)  # (B, Ho, Wo, K, G)
    tap_y = (torch.arange(kh, device=device, dtype=cdtype) * dh).repeat_interleave(kw)  # (K,) i * dh
    tap_x = (torch.arange(kw, device=device, dtype=cdtype) * dw).repeat(kh)  # (K,) j * dw
    out_y = torch.arange(Ho, device=device, dtype=cdtype) * sh - ph
    out_x = torch.arange(Wo, device=device, dtype=cdtype) * sw - pw
    y = off[..., 0] + (out_y.view(Ho, 1) + tap_y).view(Ho, 1, K, 1)  # (B, Ho, Wo, K, G)
    x = off[..., 1] + (out_x.view(Wo, 1) + tap_x).view(1, Wo, K, 1)

    # Bilinear corners. floor() carries no gradient; ly, lx carry d/dy, d/dx. A corner outside the image has
    # weight 0; a sample outside -1 < y < H, -1 < x < W (or NaN) is 0 as a whole, gradients included (mmcv).
    y0, x0 = y.detach().floor(), x.detach().floor()
    ly, lx = y - y0, x - x0
    wy = ((1 - ly) * ((y0 >= 0) & (y0 <= H - 1)), ly * ((y0 >= -1) & (y0 <= H - 2)))
    wx = ((1 - lx) * ((x0 >= 0) & (x0 <= W - 1)), lx * ((x0 >= -1) & (x0 <= W - 2)))
    corner_w = torch.stack([wy[0] * wx[0], wy[0] * wx[1], wy[1] * wx[0], wy[1] * wx[1]], -1) * mod.unsqueeze(
        -1
    )
    inside = (y > -1) & (y < H) & (x > -1) & (x < W)
    corner_w = torch.where(inside.unsqueeze(-1), corner_w, torch.zeros((), dtype=cdtype, device=device))

    # Row of the channels-last table (B * H * W * G, C / G) holding pixel (b, yy, xx), group g.
    yi = torch.nan_to_num(y0, nan=-1.0).clamp(-1, H).long()
    xi = torch.nan_to_num(x0, nan=-1.0).clamp(-1, W).long()
    base = torch.arange(B, device=device).view(B, 1, 1, 1, 1) * H
    row0 = (base + yi.clamp(0, H - 1)) * W
    row1 = (base + (yi + 1).clamp(0, H - 1)) * W
    col0, col1 = xi.clamp(0, W - 1), (xi + 1).clamp(0, W - 1)
    group = torch.arange(G, device=device)
    index = torch.stack([row0 + col0, row0 + col1, row1 + col0, row1 + col1], -1) * G + group.view(G, 1)

    table = input.permute(0, 2, 3, 1).reshape(B * H * W * G, C // G)
    cols = F.embedding_bag(
        index.reshape(-1, 4), table, mode="sum", per_sample_weights=corner_w.reshape(-1, 4).to(table.dtype)
    )  # (B * Ho * Wo * K * G, C / G): row order (b, ho, wo, k, g), so a pixel's row is (k, g, c) = (k, c)
    cols = cols.view(B * Ho * Wo, K * C)
    w2 = weight.to(cols.dtype).permute(0, 2, 3, 1).reshape(Cout, K * C)  # (o, i, j, c) -> (o, k * C + c)
    out = cols @ w2.t() if bias is None else torch.addmm(bias.to(cols.dtype), cols, w2.t())
    out = out.view(B, Ho, Wo, Cout).permute(0, 3, 1, 2)  # channels-last memory
    channels_last = input.is_contiguous(memory_format=torch.channels_last) and not input.is_contiguous()
    return out if channels_last else out.contiguous()


@torch.library.custom_op("detr3d::modulated_deform_conv2d", mutates_args=())
def _export_op(
    input: Tensor,
    offset: Tensor,
    mask: Tensor,
    weight: Tensor,
    bias: Tensor | None,
    stride: list[int],
    padding: list[int],
    dilation: list[int],
    deform_groups: int,
) -> Tensor:
    """`modulated_deform_conv2d` as one op: what an exported program holds (torch.export, ONNX)."""
    out = _modulated_deform_conv2d(
        input, offset, mask, weight, bias, tuple(stride), tuple(padding), tuple(dilation), deform_groups
    )
    return out.clone()


@_export_op.register_fake
def _export_op_fake(input, offset, mask, weight, bias, stride, padding, dilation, deform_groups):
    (sh, sw), (ph, pw), (dh, dw) = stride, padding, dilation
    B, _, H, W = input.shape
    Cout, _, kh, kw = weight.shape
    shape = (B, Cout, _output_size(H, kh, sh, ph, dh), _output_size(W, kw, sw, pw, dw))
    channels_last = input.is_contiguous(memory_format=torch.channels_last) and not input.is_contiguous()
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    return input.new_empty(shape).contiguous(memory_format=fmt)


def onnx_translations() -> dict[object, object]:
    """{the export op: its ONNX translation} for ``torch.onnx.export(custom_translation_table=...)``: one
    ``DeformConv`` (opset 19) with the mask. The offset layouts agree: mmcv's channel ``g 2K + 2k`` (row, dy)
    and ``+ 1`` (column, dx) is ONNX's (offset_group, kH, kW, 2 = (h, w)) order, so the offsets pass as they
    are (tests/export/test_dcn_onnx.py fails if they are swapped). Needs onnxscript (the ``export`` extra)."""
    from onnxscript import opset19 as op

    def deform_conv(input, offset, mask, weight, bias, stride, padding, dilation, deform_groups):
        return op.DeformConv(
            input,
            weight,
            offset,
            bias,
            mask,
            dilations=list(dilation),
            group=1,
            offset_group=deform_groups,
            pads=[padding[0], padding[1], padding[0], padding[1]],
            strides=list(stride),
        )

    return {torch.ops.detr3d.modulated_deform_conv2d.default: deform_conv}


def aten_decompositions() -> dict[object, object]:
    """{the export op: its eager PyTorch code} for ``ExportedProgram.run_decompositions``: the op traced
    through as ATen ops, for targets that cannot call a Python custom op at run time (AOTInductor: its
    package runs without this module, `detr3d.export.aoti`)."""

    def decompose(input, offset, mask, weight, bias, stride, padding, dilation, deform_groups):
        return _modulated_deform_conv2d(
            input, offset, mask, weight, bias, tuple(stride), tuple(padding), tuple(dilation), deform_groups
        )

    return {torch.ops.detr3d.modulated_deform_conv2d.default: decompose}


class ModulatedDeformConv2dPack(nn.Module):
    """DCNv2 as a drop-in conv layer: mmcv 1.x ``ModulatedDeformConv2dPack`` (groups = 1).

    Args:
        in_channels, out_channels, kernel_size, stride, padding, dilation: as ``nn.Conv2d`` (int or pair).
        deform_groups: input-channel groups with their own offsets and masks (keyword only: mmcv's 7th
            positional argument is ``groups``, which is not supported here).
        bias: add a learnt ``bias`` (Cout,) (mmdet's ResNet uses False).

    Parameters: ``weight`` (out, in, kh, kw); ``bias`` (out,) or None; ``conv_offset.weight``
    (3 * deform_groups * kh * kw, in, kh, kw) and ``conv_offset.bias``: output channels ``[0, 2GK)`` are the
    offsets, ``[2GK, 3GK)`` the mask logits. Initialised as mmcv's ``init_weights``: ``weight`` uniform in
    +-1/sqrt(in * kh * kw), ``bias`` 0, ``conv_offset`` all 0 (so a fresh layer samples the regular grid with
    mask 0.5: half a plain convolution).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int] = 3,
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] = 1,
        dilation: int | tuple[int, int] = 1,
        *,
        deform_groups: int = 1,
        bias: bool = False,
    ) -> None:
        super().__init__()
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"in_channels/out_channels: expected >= 1, got {in_channels}, {out_channels}")
        if deform_groups < 1 or in_channels % deform_groups:
            raise ValueError(
                f"deform_groups: expected a positive divisor of in_channels={in_channels}, got {deform_groups}"
            )
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = _pair(kernel_size, "kernel_size")
        self.stride = _pair(stride, "stride")
        self.padding = _pair(padding, "padding")
        self.dilation = _pair(dilation, "dilation")
        self.deform_groups = deform_groups
        kh, kw = self.kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kh, kw))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.conv_offset = nn.Conv2d(
            in_channels,
            3 * deform_groups * kh * kw,
            self.kernel_size,
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            bias=True,
        )
        self.init_weights()

    def init_weights(self) -> None:
        """mmcv's init: weight U(-1/sqrt(n), 1/sqrt(n)) with n = in * kh * kw, bias 0, conv_offset 0."""
        stdv = 1.0 / math.sqrt(self.in_channels * self.kernel_size[0] * self.kernel_size[1])
        with torch.no_grad():
            self.weight.uniform_(-stdv, stdv)
            if self.bias is not None:
                self.bias.zero_()
        self.zero_offsets()

    def zero_offsets(self) -> None:
        """Zero ``conv_offset`` (regular sampling grid, mask sigmoid(0) = 0.5)."""
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def offsets_and_mask(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x (B, C, H, W) -> offset (B, 2GK, Ho, Wo), mask (B, GK, Ho, Wo) in (0, 1), as mmcv's forward."""
        o1, o2, logits = torch.chunk(self.conv_offset(x), 3, dim=1)
        return torch.cat((o1, o2), dim=1), torch.sigmoid(logits)

    def forward(self, x: Tensor) -> Tensor:
        """x (B, in_channels, H, W) -> (B, out_channels, Ho, Wo), Ho, Wo as ``nn.Conv2d``."""
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"input: expected a (B, {self.in_channels}, H, W) tensor, got shape {tuple(x.shape)}"
            )
        offset, mask = self.offsets_and_mask(x)
        return modulated_deform_conv2d(
            x,
            offset,
            mask,
            self.weight,
            self.bias,
            self.stride,
            self.padding,
            self.dilation,
            self.deform_groups,
        )

    def extra_repr(self) -> str:
        s = (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"padding={self.padding}, dilation={self.dilation}, deform_groups={self.deform_groups}"
        )
        return s + ("" if self.bias is not None else ", bias=False")
