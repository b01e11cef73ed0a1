"""DCNv2 (`detr3d.models.dcn`) against references written here from mmcv 1.x's source.

The naive reference follows ``modulated_deformable_im2col_cpu_kernel`` and ``dmcn_im2col_bilinear_cpu``
(``mmcv/ops/csrc/pytorch/cpu/modulated_deform_conv.cpp``) loop by loop in float64 numpy; the module's offset
and mask split follows ``ModulatedDeformConv2dPack.forward`` (``mmcv/ops/modulated_deform_conv.py``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.func import functional_call

from detr3d.models.dcn import ModulatedDeformConv2dPack, modulated_deform_conv2d


def mmcv_bilinear(img: np.ndarray, h: float, w: float) -> float:
    """``dmcn_im2col_bilinear_cpu``: corners outside the image read 0 (called only for -1 < h < H, -1 < w < W)."""
    height, width = img.shape
    h_low, w_low = math.floor(h), math.floor(w)
    h_high, w_high = h_low + 1, w_low + 1
    lh, lw = h - h_low, w - w_low
    hh, hw = 1 - lh, 1 - lw
    v1 = img[h_low, w_low] if h_low >= 0 and w_low >= 0 else 0.0
    v2 = img[h_low, w_high] if h_low >= 0 and w_high <= width - 1 else 0.0
    v3 = img[h_high, w_low] if h_high <= height - 1 and w_low >= 0 else 0.0
    v4 = img[h_high, w_high] if h_high <= height - 1 and w_high <= width - 1 else 0.0
    return hh * hw * v1 + hh * lw * v2 + lh * hw * v3 + lh * lw * v4


def naive_dcn(x, offset, mask, weight, bias, stride, pad, dil, groups):
    """mmcv's im2col (one column row per (c, i, j), ``c_col = c * K + k``) then the GEMM, in plain loops."""
    x, offset, mask, weight = (np.asarray(t, dtype=np.float64) for t in (x, offset, mask, weight))
    B, C, H, W = x.shape
    Cout, _, kh, kw = weight.shape
    Ho = (H + 2 * pad - (dil * (kh - 1) + 1)) // stride + 1
    Wo = (W + 2 * pad - (dil * (kw - 1) + 1)) // stride + 1
    per_group = C // groups
    cols = np.zeros((B, C * kh * kw, Ho, Wo))
    for b in range(B):
        for c in range(C):
            g = c // per_group
            off = offset[b, g * 2 * kh * kw : (g + 1) * 2 * kh * kw]
            msk = mask[b, g * kh * kw : (g + 1) * kh * kw]
            for ho in range(Ho):
                for wo in range(Wo):
                    h_in, w_in = ho * stride - pad, wo * stride - pad
                    for i in range(kh):
                        for j in range(kw):
                            k = i * kw + j
                            h_im = h_in + i * dil + off[2 * k, ho, wo]
                            w_im = w_in + j * dil + off[2 * k + 1, ho, wo]
                            val = 0.0
                            if h_im > -1 and w_im > -1 and h_im < H and w_im < W:
                                val = mmcv_bilinear(x[b, c], h_im, w_im)
                            cols[b, c * kh * kw + k, ho, wo] = val * msk[k, ho, wo]
    out = np.einsum("ok,bkhw->bohw", weight.reshape(Cout, -1), cols)
    if bias is not None:
        out = out + np.asarray(bias, dtype=np.float64)[None, :, None, None]
    return out


def tricky_offsets(B, G, kh, kw, H, W, Ho, Wo, stride, pad, dil, rng) -> np.ndarray:
    """Offsets whose sample points mix: anywhere in [-2.5, size + 1.5], exactly on integers, in the border
    bands (-1, 0) and (size - 1, size), exactly on -1, 0, size - 1 and size, and far outside."""
    base_y = np.arange(Ho)[:, None] * stride - pad + np.arange(kh)[None, :] * dil  # (Ho, kh)
    base_x = np.arange(Wo)[:, None] * stride - pad + np.arange(kw)[None, :] * dil  # (Wo, kw)
    by = np.broadcast_to(base_y.T[:, None, :, None], (kh, kw, Ho, Wo)).reshape(kh * kw, Ho, Wo)
    bx = np.broadcast_to(base_x.T[None, :, None, :], (kh, kw, Ho, Wo)).reshape(kh * kw, Ho, Wo)

    def targets(size, shape):
        kinds = rng.integers(0, 6, size=shape)
        t = rng.uniform(-2.5, size + 1.5, size=shape)
        t = np.where(kinds == 1, rng.integers(-2, size + 2, size=shape).astype(np.float64), t)
        band = np.where(
            rng.random(shape) < 0.5, rng.uniform(-1, 0, shape), rng.uniform(size - 1, size, shape)
        )
        t = np.where(kinds == 2, band, t)
        edges = np.array([-1.0, 0.0, size - 1.0, float(size)])
        t = np.where(kinds == 3, edges[rng.integers(0, 4, size=shape)], t)
        t = np.where(kinds == 4, rng.uniform(-9, size + 9, size=shape), t)
        return t

    shape = (B, G, kh * kw, Ho, Wo)
    off = np.empty((B, G, kh * kw, 2, Ho, Wo))
    off[:, :, :, 0] = targets(H, shape) - by
    off[:, :, :, 1] = targets(W, shape) - bx
    return off.reshape(B, G * 2 * kh * kw, Ho, Wo)


CASES = [  # (groups, stride, dilation, padding, H, W, kernel)
    (1, 1, 1, 1, 5, 6, 3),
    (2, 1, 1, 1, 5, 6, 3),
    (1, 2, 1, 1, 7, 6, 3),
    (2, 2, 2, 2, 7, 8, 3),
    (1, 1, 2, 0, 6, 7, 3),
    (2, 1, 1, 0, 4, 5, 2),
]


@pytest.mark.parametrize(("groups", "stride", "dil", "pad", "H", "W", "k"), CASES)
@pytest.mark.parametrize("with_bias", [False, True])
def test_forward_matches_naive_mmcv_loops(groups, stride, dil, pad, H, W, k, with_bias):
    rng = np.random.default_rng(hash((groups, stride, dil, pad, H, W, k)) % 2**32)
    B, C, Cout = 2, 4, 3
    Ho = (H + 2 * pad - (dil * (k - 1) + 1)) // stride + 1
    Wo = (W + 2 * pad - (dil * (k - 1) + 1)) // stride + 1
    x = rng.standard_normal((B, C, H, W))
    offset = tricky_offsets(B, groups, k, k, H, W, Ho, Wo, stride, pad, dil, rng)
    mask = rng.uniform(0, 1, (B, groups * k * k, Ho, Wo))
    weight = rng.standard_normal((Cout, C, k, k))
    bias = rng.standard_normal(Cout) if with_bias else None
    expected = naive_dcn(x, offset, mask, weight, bias, stride, pad, dil, groups)
    t = lambda a: None if a is None else torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    got = modulated_deform_conv2d(t(x), t(offset), t(mask), t(weight), t(bias), stride, pad, dil, groups)
    assert got.dtype == torch.float64 and got.shape == expected.shape
    np.testing.assert_allclose(got.numpy(), expected, rtol=0, atol=1e-10)
    # float32 agrees to float32 rounding
    got32 = modulated_deform_conv2d(
        *(t(a).float() for a in (x, offset, mask, weight)),
        None if bias is None else t(bias).float(),
        stride,
        pad,
        dil,
        groups,
    )
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.double().numpy(), expected, rtol=0, atol=1e-4)


def test_naive_reference_rule_spot_checks():
    """The reference's border rule on hand-worked points (so the reference itself is pinned down)."""
    img = np.arange(12, dtype=np.float64).reshape(3, 4)
    assert mmcv_bilinear(img, 1.0, 2.0) == img[1, 2]
    assert mmcv_bilinear(img, 0.5, 0.25) == pytest.approx(
        0.5 * (0.75 * 0 + 0.25 * 1) + 0.5 * (0.75 * 4 + 0.25 * 5)
    )
    assert mmcv_bilinear(img, -0.5, 0.0) == pytest.approx(0.5 * img[0, 0])  # row -1 reads 0
    assert mmcv_bilinear(img, 2.5, 3.0) == pytest.approx(0.5 * img[2, 3])  # row 3 reads 0
    one = np.ones((1, 1, 3, 4))
    for h, w, expected in [
        (-1.0, 1.0, 0.0),
        (3.0, 1.0, 0.0),
        (1.0, -1.0, 0.0),
        (1.0, 4.0, 0.0),
        (-0.25, 1.0, 0.75),
    ]:
        off = np.zeros((1, 2, 3, 4))
        off[0, 0], off[0, 1] = h - 1, w - 1  # output (1, 1) samples (h, w)
        out = naive_dcn(one, off, np.ones((1, 1, 3, 4)), np.ones((1, 1, 1, 1)), None, 1, 0, 1, 1)
        assert out[0, 0, 1, 1] == pytest.approx(expected)


def test_sample_exactly_on_the_border_lines_is_zero():
    x = torch.ones(1, 1, 3, 4, dtype=torch.float64)
    w = torch.ones(1, 1, 1, 1, dtype=torch.float64)
    m = torch.ones(1, 1, 3, 4, dtype=torch.float64)
    for dy, dx in [(-1.0 - 0.0, 0.0), (0.0, -1.0)]:
        off = torch.zeros(1, 2, 3, 4, dtype=torch.float64)
        off[0, 0], off[0, 1] = dy, dx
        out = modulated_deform_conv2d(x, off, m, w)
        edge = out[0, 0, 0] if dy else out[0, 0, :, 0]
        assert (edge == 0).all()  # row/column 0 shifted onto -1: outside, 0 (not 0 * ...)
    off = torch.full((1, 2, 3, 4), 1e6, dtype=torch.float64)  # far outside
    assert (modulated_deform_conv2d(x, off, m, w) == 0).all()
    off = torch.full((1, 2, 3, 4), float("nan"), dtype=torch.float64)  # mmcv: comparisons fail -> 0
    assert (modulated_deform_conv2d(x, off, m, w) == 0).all()


def test_offset_gradient_at_the_border_lines_follows_mmcv_backward():
    """``dmcn_get_coordinate_weight_cpu`` returns 0 for h <= -1 or h >= H: no offset gradient on the line
    y = -1 (where the forward is 0 but the bilinear weight of row 0 has slope 1); inside the band
    -1 < y < 0 the gradient is row 0's value (d/dy of (y + 1) * x[0])."""
    x = torch.full((1, 1, 3, 4), 2.0, dtype=torch.float64)
    w = torch.ones(1, 1, 1, 1, dtype=torch.float64)
    m = torch.ones(1, 1, 3, 4, dtype=torch.float64)
    # output (0, 1) samples y = dy: on the line -1, in the band, on the last row (one-sided, as mmcv), on H
    for dy, expected in [(-1.0, 0.0), (-0.5, 2.0), (2.0, -2.0), (3.0, 0.0)]:
        off = torch.zeros(1, 2, 3, 4, dtype=torch.float64)
        off[0, 0] = dy
        off.requires_grad_()
        out = modulated_deform_conv2d(x, off, m, w)
        (grad,) = torch.autograd.grad(out[0, 0, 0, 1], off)
        assert grad[0, 0, 0, 1].item() == expected, dy


@pytest.mark.parametrize(("stride", "padding", "dilation"), [(1, 1, 1), (2, 1, 1), (1, 2, 2), (2, 0, 1)])
@pytest.mark.parametrize("deform_groups", [1, 2])
def test_zero_offsets_half_mask_is_half_a_plain_conv(stride, padding, dilation, deform_groups):
    torch.manual_seed(0)
    m = ModulatedDeformConv2dPack(4, 6, 3, stride, padding, dilation, deform_groups=deform_groups, bias=True)
    m = m.double()
    with torch.no_grad():
        m.bias.normal_()
    x = torch.randn(2, 4, 9, 10, dtype=torch.float64)
    # fresh layer (mmcv init): conv_offset all zero -> offsets 0, mask sigmoid(0) = 0.5
    assert (m.conv_offset.weight == 0).all() and (m.conv_offset.bias == 0).all()
    plain = F.conv2d(x, m.weight, None, stride, padding, dilation)
    torch.testing.assert_close(m(x), 0.5 * plain + m.bias.view(1, -1, 1, 1), rtol=0, atol=1e-12)
    with torch.no_grad():  # mask logits large -> mask 1: the plain convolution
        m.conv_offset.bias[2 * deform_groups * 9 :] = 60.0
    torch.testing.assert_close(
        m(x), F.conv2d(x, m.weight, m.bias, stride, padding, dilation), rtol=0, atol=1e-12
    )


@pytest.mark.parametrize(
    ("channel", "shift"), [("dy", (1, 0)), ("dx", (0, 1)), ("dy", (-2, 0)), ("dx", (0, -1))]
)
def test_conv_offset_channel_layout_is_mmcv(channel, shift):
    """Channel 2k of cat(o1, o2) is tap k's row shift, 2k + 1 its column shift; the last 9 are mask logits.

    A whole-pixel shift (dy, dx) on every tap with mask 1 reads the zero-padded input (dy, dx) further on: a
    plain conv with a wider zero padding, cropped (dy, dx) off centre."""
    torch.manual_seed(1)
    m = ModulatedDeformConv2dPack(3, 2).double()
    x = torch.randn(1, 3, 6, 7, dtype=torch.float64)
    dy, dx = shift
    with torch.no_grad():
        first = 0 if channel == "dy" else 1
        m.conv_offset.bias[first:18:2] = dy if channel == "dy" else dx  # channels 2k (+1) of the 27
        m.conv_offset.bias[18:] = 60.0
    s = 2
    wide = F.conv2d(x, m.weight, padding=1 + s)  # wide[h + s] reads rows h - 1 + i
    H, W = x.shape[-2:]
    expected = wide[..., s + dy : s + dy + H, s + dx : s + dx + W]
    torch.testing.assert_close(m(x), expected, rtol=0, atol=1e-12)


def test_module_forward_is_mmcv_split_of_conv_offset():
    torch.manual_seed(2)
    m = ModulatedDeformConv2dPack(4, 3, 3, stride=2, padding=1, deform_groups=2).double()
    with torch.no_grad():
        m.conv_offset.weight.normal_(0, 0.5)
        m.conv_offset.bias.normal_(0, 1)
    x = torch.randn(2, 4, 7, 9, dtype=torch.float64)
    with torch.no_grad():
        out = F.conv2d(x, m.conv_offset.weight, m.conv_offset.bias, 2, 1)
    assert out.shape[1] == 3 * 2 * 9
    o1, o2, logits = torch.chunk(out, 3, dim=1)
    offset, mask = torch.cat((o1, o2), 1), torch.sigmoid(logits)
    expected = naive_dcn(x, offset, mask, m.weight.detach(), None, 2, 1, 1, 2)
    np.testing.assert_allclose(m(x).detach().numpy(), expected, rtol=0, atol=1e-10)


def test_state_dict_names_and_shapes():
    m = ModulatedDeformConv2dPack(256, 256, 3, stride=1, padding=1, dilation=1, deform_groups=1, bias=False)
    assert {k: tuple(v.shape) for k, v in m.state_dict().items()} == {
        "weight": (256, 256, 3, 3),
        "conv_offset.weight": (27, 256, 3, 3),
        "conv_offset.bias": (27,),
    }
    m2 = ModulatedDeformConv2dPack(8, 4, 3, deform_groups=2, bias=True)
    assert {k: tuple(v.shape) for k, v in m2.state_dict().items()} == {
        "weight": (4, 8, 3, 3),
        "bias": (4,),
        "conv_offset.weight": (54, 8, 3, 3),
        "conv_offset.bias": (54,),
    }
    assert m.conv_offset.stride == (1, 1) and m.stride == (1, 1)
    strided = ModulatedDeformConv2dPack(4, 4, 3, stride=2, padding=1)
    assert strided.conv_offset.stride == (2, 2) and strided.conv_offset.padding == (1, 1)
    # mmcv init_weights: uniform +-1/sqrt(in * k * k), offsets zero
    bound = 1 / math.sqrt(256 * 9)
    assert m.weight.abs().max() <= bound and m.weight.abs().max() > 0.9 * bound


@pytest.mark.slow
def test_gradcheck_functional():
    torch.manual_seed(3)
    B, C, H, W, Cout, G = 1, 4, 5, 6, 2, 2
    x = torch.randn(B, C, H, W, dtype=torch.float64, requires_grad=True)
    Ho, Wo = 3, 3  # stride 2, pad 1
    # offsets away from integer coordinates (bilinear has kinks there) but crossing the border bands
    offset = (torch.rand(B, 2 * G * 9, Ho, Wo, dtype=torch.float64) * 4 - 2 + 0.37).requires_grad_()
    mask = torch.rand(B, G * 9, Ho, Wo, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(Cout, C, 3, 3, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(Cout, dtype=torch.float64, requires_grad=True)
    fn = lambda *a: modulated_deform_conv2d(*a, stride=2, padding=1, dilation=1, deform_groups=G)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x, offset, mask, weight, bias))


@pytest.mark.slow
def test_gradcheck_module_parameters():
    torch.manual_seed(4)
    m = ModulatedDeformConv2dPack(3, 2, 3, stride=1, padding=1, deform_groups=1).double()
    with torch.no_grad():
        m.conv_offset.weight.normal_(0, 0.3)
        m.conv_offset.bias.normal_(0, 0.7)
    x = torch.randn(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    names = ["weight", "conv_offset.weight", "conv_offset.bias"]
    params = tuple(dict(m.named_parameters())[n].detach().clone().requires_grad_() for n in names)

    def fn(x, *p):
        return functional_call(m, dict(zip(names, p, strict=True)), (x,))

    assert torch.autograd.gradcheck(fn, (x, *params))


def test_gradients_reach_zero_initialised_offsets():
    torch.manual_seed(5)
    m = ModulatedDeformConv2dPack(3, 4)
    m(torch.randn(2, 3, 6, 6)).square().sum().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_float32_channels_last_and_batch_independence():
    torch.manual_seed(6)
    m = ModulatedDeformConv2dPack(8, 5, 3, stride=2, deform_groups=2)
    with torch.no_grad():
        m.conv_offset.weight.normal_(0, 0.2)
        m.conv_offset.bias.normal_(0, 1)
    x = torch.randn(3, 8, 11, 13)
    out = m(x)
    assert out.dtype == torch.float32 and out.shape == (3, 5, 6, 7) and out.is_contiguous()
    ref = m.double()(x.double())
    torch.testing.assert_close(out.double(), ref, rtol=0, atol=1e-4)
    m.float()
    xcl = x.contiguous(memory_format=torch.channels_last)
    out_cl = m(xcl)
    assert out_cl.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(out_cl, out, rtol=0, atol=1e-5)
    torch.testing.assert_close(m(x[1:2]), out[1:2], rtol=0, atol=1e-5)


def test_meta_device_shapes():
    with torch.device("meta"):
        m = ModulatedDeformConv2dPack(16, 8, 3, stride=2, padding=1)
        out = m(torch.empty(2, 16, 29, 50))
    assert out.shape == (2, 8, 15, 25) and out.device.type == "meta"


def test_bad_input_errors_name_the_argument():
    m = ModulatedDeformConv2dPack(4, 2)
    with pytest.raises(ValueError, match="input"):
        m(torch.randn(4, 5, 5))
    with pytest.raises(ValueError, match="input"):
        m(torch.randn(1, 3, 5, 5))
    with pytest.raises(ValueError, match="deform_groups"):
        ModulatedDeformConv2dPack(4, 2, deform_groups=3)
    with pytest.raises(ValueError, match="kernel_size"):
        ModulatedDeformConv2dPack(4, 2, kernel_size=(3, 3, 3))
    x, w = torch.randn(1, 4, 5, 5), torch.randn(2, 4, 3, 3)
    off, mask = torch.zeros(1, 18, 5, 5), torch.ones(1, 9, 5, 5)
    with pytest.raises(ValueError, match="weight"):
        modulated_deform_conv2d(x, off, mask, torch.randn(2, 3, 3, 3), padding=1)
    with pytest.raises(ValueError, match="offset"):
        modulated_deform_conv2d(x, off[:, :9], mask, w, padding=1)
    with pytest.raises(ValueError, match="mask"):
        modulated_deform_conv2d(x, off, mask[:, :1], w, padding=1)
    with pytest.raises(ValueError, match="offset"):  # output size 3x3 without padding
        modulated_deform_conv2d(x, off, mask, w)
    with pytest.raises(ValueError, match="deform_groups"):
        modulated_deform_conv2d(x, off, mask, w, padding=1, deform_groups=3)
    with pytest.raises(ValueError, match="bias"):
        modulated_deform_conv2d(x, off, mask, w, torch.zeros(3), padding=1)
    with pytest.raises(ValueError, match="input"):
        modulated_deform_conv2d(torch.randn(1, 4, 1, 1), off, mask, w)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu():
    torch.manual_seed(7)
    m = ModulatedDeformConv2dPack(8, 6, 3, stride=2, deform_groups=2, bias=True)
    with torch.no_grad():
        m.conv_offset.weight.normal_(0, 0.2)
        m.conv_offset.bias.normal_(0, 1)
        m.bias.normal_()
    x = torch.randn(2, 8, 13, 17, requires_grad=True)
    out = m(x)
    out.square().sum().backward()
    grads = {n: p.grad.clone() for n, p in m.named_parameters()}
    m_cuda = ModulatedDeformConv2dPack(8, 6, 3, stride=2, deform_groups=2, bias=True).cuda()
    m_cuda.load_state_dict(m.state_dict())
    xc = x.detach().cuda().requires_grad_()
    out_c = m_cuda(xc)
    out_c.square().sum().backward()
    torch.testing.assert_close(out_c.cpu(), out, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(xc.grad.cpu(), x.grad, rtol=1e-4, atol=1e-3)
    for n, p in m_cuda.named_parameters():
        torch.testing.assert_close(p.grad.cpu(), grads[n], rtol=1e-3, atol=1e-3)
