"""64-bit index arithmetic of detr3d_ops.feature_sampling: taps, plane bases and gradient scatters beyond
element 2^31, in every kind of dense layout the kernels index directly (issues #7, #16).

The kernels address a tap as a plane / map base (b sB + n sN + c sC) plus an offset in the map (y sY + x sX),
each computed in one piece. A kernel keeping either piece in 32 bits goes wrong as soon as that piece passes
2^31: below 2^32 it turns negative (a crash or garbage), beyond 2^32 it lands 2^32 elements early, on a valid
element holding other data. So every layout here has pieces in (2^31, 2^32) at non-zero indices of
dimensions whose strides are not multiples of 2^32, the plane / map layouts also pieces beyond 2^32, and no
wrapped address is an element the test wrote: a 32-bit kernel cannot read a right value by accident.

Why this is cheap: the op indexes non-overlapping, dense levels (any permutation of the dimensions) as they
are and copies only other layouts (SECURITY.md), so offsets pass 2^31 only in a level of that many elements.
The levels here hold just over 2^32 float32 elements (16 GiB) in private anonymous mappings: untouched pages
are the kernel's zero page and cost no memory, the test writes 2x2 ramps at the taps and the op touches only
the taps' pages (about 0.1 MiB). The feature-gradient scatter is checked through
`feature_sampling_accumulate_grad` (what `SharedFeatures` calls) into a second lazily mapped buffer: only the
pages it writes become resident (mincore), and every resident page is compared with the expected gradient.
The op's own feature gradient is dense and zeroed in full (resident memory = the level's size, ~60 s of page
faults here): that path runs with DETR3D_TEST_HUGE=1 (about 9.5 GiB of RAM).

Expected values come from the ramps, not from the op: bilinear interpolation reproduces a linear function
exactly, so a sample is the ramp at the point whatever the float32 rounding of the tap weights, its point
gradient follows from the ramp's slopes, and its feature gradient is grad_out times the bilinear weights.
"""

from __future__ import annotations

import ctypes
import math
import mmap
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch
from test_ops import assert_forward_close, evaluate
from torch._prims_common import is_non_overlapping_and_dense_or_false

from detr3d_ops import feature_sampling, reference

F32, F64 = torch.float32, torch.float64
DIMS = "BNCHW"  # the op's logical dimension order
FRACTIONS = ((0.25, 0.5), (0.5, 0.75), (0.75, 0.25), (0.5, 0.5))  # (fx, fy) of the targets in turn
SLOPES = ((2.0, -3.0), (-1.5, 1.0), (1.0, 2.5), (-2.0, -1.0))  # (d/dx, d/dy) of the ramps in turn
CHANNEL_STEP = 1000.0  # the ramps of channel c are offset by c * CHANNEL_STEP
CAMERA_SHIFT = 2.0**17  # camera n sees x - n * CAMERA_SHIFT: a point projects into its own camera only
# float32 rounds the projection (u / W_img, then ((gx + 1) W - 1) / 2) by up to ~W 2^-22 ~ 0.016 px at
# W = 65540: ramp values move by up to 3 * 0.016 (one pixel off moves them by >= 1), tap weights by 0.016
VALUE_ATOL = 0.1
WEIGHT_ATOL = 0.02  # times grad_out (in [1, 2)); the smallest expected tap weight is 1/8


@dataclass(frozen=True)
class Layout:
    """A feature level (B, N, C, H, W) stored with its dimensions in ``order`` (outermost first), sampled at
    the 2x2 pixel blocks ``targets`` (b, n, y0, x0), each by one query of batch b. ``past_2_32``: some base
    or in-map offset passes 2^32."""

    name: str
    order: str
    sizes: tuple[int, int, int, int, int]
    targets: tuple[tuple[int, int, int, int], ...]
    past_2_32: bool

    @property
    def numel(self) -> int:
        return math.prod(self.sizes)

    def size(self, dim: str) -> int:
        return self.sizes[DIMS.index(dim)]

    def strides(self) -> tuple[int, ...]:
        """Element strides of the (B, N, C, H, W) view, computed here in Python integers."""
        stride, strides = 1, {}
        for dim in reversed(self.order):
            strides[dim] = stride
            stride *= self.size(dim)
        return tuple(strides[dim] for dim in DIMS)

    def pieces(self, b: int, n: int, c: int, y: int, x: int) -> tuple[int, int]:
        """(plane / map base, offset in the map) of an element: its offset is their sum."""
        sB, sN, sC, sY, sX = self.strides()
        return b * sB + n * sN + c * sC, y * sY + x * sX

    def offset(self, b: int, n: int, c: int, y: int, x: int) -> int:
        return sum(self.pieces(b, n, c, y, x))

    def corners(self) -> Iterator[tuple[int, int, int, int, int]]:
        """(b, n, c, y, x) of every tap the queries read: the 2x2 blocks of all channels."""
        for b, n, y0, x0 in self.targets:
            for c in range(self.size("C")):
                for i in (0, 1):
                    for j in (0, 1):
                        yield b, n, c, y0 + i, x0 + j


def _layout(name, order, sizes, targets, past_2_32=False) -> Layout:
    return Layout(name, order, tuple(sizes), tuple(targets), past_2_32)


# Just over 2^32 elements (16 GiB) each; the comment says which pieces pass 2^31 (and 2^32).
LAYOUTS = [
    # NCHW, one plane of 65540^2 elements (planes kernel, C = 1): the in-map offset y sY up to 2^32 + 458755
    _layout(
        "plane_rows",
        "BNCHW",
        (1, 1, 1, 65540, 65540),
        [(0, 0, 5, 9), (0, 0, 40000, 123), (0, 0, 65537, 65530)],
        past_2_32=True,
    ),
    # the same plane stored column-major (sX = H, sY = 1): the in-map offset x sX
    _layout(
        "plane_columns",
        "BNCWH",
        (1, 1, 1, 65540, 65540),
        [(0, 0, 9, 5), (0, 0, 123, 40000), (0, 0, 65530, 65537)],
        past_2_32=True,
    ),
    # NCHW, B = 2 with sB = 2^31 + 393234, sC = 2^30 + 196617: the plane base b sB + c sC up to 3 * 2^30 + ...
    _layout(
        "nchw_batch",
        "BNCHW",
        (2, 1, 2, 32771, 32771),
        [(0, 0, 5, 9), (0, 0, 32767, 32760), (1, 0, 7, 11), (1, 0, 32768, 32765)],
    ),
    # channel-major planes (C outermost: sC = 2^30 + 48658, sN = 2^29 + 24329): the base c sC + n sN; C = 4 for
    # the planes kernel's four-channel walk (plane + k sC)
    _layout(
        "channel_major",
        "CBNHW",
        (1, 2, 4, 23171, 23171),
        [(0, 0, 5, 9), (0, 1, 23167, 23160), (0, 0, 11000, 7), (0, 1, 300, 22000)],
    ),
    # channels-last (channels-last kernels), one map of 46345^2 pixels x 2 channels: the in-map offset
    _layout(
        "channels_last_map",
        "BNHWC",
        (1, 1, 2, 46345, 46345),
        [(0, 0, 5, 9), (0, 0, 30000, 17), (0, 0, 46342, 46340)],
        past_2_32=True,
    ),
    # channels-last, cameras outermost: the map base n sN = 2^31 + 393234
    _layout(
        "channels_last_cameras",
        "NBHWC",
        (1, 2, 2, 32771, 32771),
        [(0, 0, 5, 9), (0, 0, 32766, 32761), (0, 1, 7, 11), (0, 1, 16000, 100), (0, 1, 32768, 32765)],
    ),
]
# For the op's own (dense, fully zeroed) feature gradient: ~2.4e9 elements (9 GiB), in-map offsets past 2^31
AUTOGRAD_LAYOUTS = [
    _layout(
        "nchw", "BNCHW", (1, 1, 1, 49000, 49000), [(0, 0, 5, 9), (0, 0, 45000, 100), (0, 0, 48997, 48990)]
    ),
    _layout(
        "channels_last",
        "BNHWC",
        (1, 1, 2, 34800, 34800),
        [(0, 0, 5, 9), (0, 0, 32000, 7), (0, 0, 34797, 34790)],
    ),
]


def _assert_reaches_32_bit_wraps(layout: Layout) -> None:
    """The tests' premise: control taps below 2^31; a base or in-map offset in (2^31, 2^32) (as an int32 it
    turns negative: up to 8 GiB before the level) and, when ``layout.past_2_32``, one beyond 2^32 (int32 and
    uint32 wrap it onto a valid element); no wrapped address that is an element the test wrote."""
    corners = list(layout.corners())
    written = {layout.offset(*t) for t in corners}
    pieces = [layout.pieces(*t) for t in corners]
    assert min(map(sum, pieces)) < 2**31
    singles = [p for both in pieces for p in both]
    assert any(2**31 < p < 2**32 for p in singles)
    assert (max(singles) >= 2**32) == layout.past_2_32
    for both in pieces:
        for piece, other in (both, both[::-1]):
            wraps = [(piece + 2**31) % 2**32 - 2**31] if piece >= 2**31 else []  # int32
            wraps += [piece % 2**32] if piece >= 2**32 else []  # uint32
            for w in wraps:
                assert other + w not in written, f"{piece} wraps to {w}: onto an element the test wrote"


# ---------------------------------------------------------------------------------------------------------
# Lazily mapped levels
# ---------------------------------------------------------------------------------------------------------
def _lazy_zeros(numel: int) -> torch.Tensor:
    """A flat float32 zero tensor in a private anonymous mapping: pages are allocated only when written."""
    try:
        buffer = mmap.mmap(-1, numel * 4, flags=mmap.MAP_PRIVATE)
    except (OSError, OverflowError, ValueError) as err:  # e.g. vm.overcommit_memory=2
        pytest.skip(f"cannot map {numel * 4 / 2**30:.1f} GiB lazily: {err}")
    return torch.frombuffer(buffer, dtype=F32, count=numel)  # keeps the mapping alive


def _as_layout(flat: torch.Tensor, layout: Layout) -> torch.Tensor:
    """The (B, N, C, H, W) view of ``flat`` stored in the layout's dimension order."""
    stored = flat.view([layout.size(dim) for dim in layout.order])
    level = stored.permute([layout.order.index(dim) for dim in DIMS])
    # the strides of a permuted contiguous tensor (dense): the op hands them to the kernels as they are (the
    # contiguous copy it makes of other layouts would write 16 GiB)
    assert level.stride() == layout.strides()
    return level


def _resident_element_ranges(flat: torch.Tensor) -> list[tuple[int, int]]:
    """[start, end) element ranges of ``flat``'s resident pages (mincore), merged."""
    try:
        mincore = ctypes.CDLL(None, use_errno=True).mincore
    except AttributeError:
        pytest.skip("no mincore() on this platform")
    length = flat.numel() * flat.element_size()
    vector = (ctypes.c_ubyte * -(-length // mmap.PAGESIZE))()
    if mincore(ctypes.c_void_p(flat.data_ptr()), ctypes.c_size_t(length), vector) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    per_page = mmap.PAGESIZE // flat.element_size()
    ranges: list[tuple[int, int]] = []
    for page in (torch.frombuffer(vector, dtype=torch.uint8) & 1).nonzero().flatten().tolist():
        start = page * per_page
        if ranges and ranges[-1][1] == start:
            ranges[-1] = (ranges[-1][0], start + per_page)
        else:
            ranges.append((start, start + per_page))
    return ranges


def _chunks(numel: int, step: int = 1 << 26) -> list[tuple[int, int]]:
    return [(start, min(numel, start + step)) for start in range(0, numel, step)]


def _assert_sparse(
    flat: torch.Tensor, expected: dict[int, float], atol: float, ranges: Iterable[tuple[int, int]]
) -> None:
    """``flat`` holds ``expected`` (element offset -> value) and zeros everywhere else in ``ranges``.
    Zeroes the expected elements (so that the zero check reads each range once)."""
    offsets = torch.tensor(sorted(expected))
    want = torch.tensor([expected[o] for o in sorted(expected)], dtype=F64)
    torch.testing.assert_close(flat[offsets].double(), want, rtol=0, atol=atol)
    flat[offsets] = 0
    for start, end in ranges:
        chunk = flat[start:end]
        if chunk.count_nonzero() > 0:  # (count_nonzero: a few times faster than nonzero on 9 GiB)
            where = (chunk.nonzero().flatten()[:8] + start).tolist()
            raise AssertionError(f"written outside the taps at element offsets {where}")


# ---------------------------------------------------------------------------------------------------------
# Problems: one query per target, ramps at the targets, expected values from the ramps
# ---------------------------------------------------------------------------------------------------------
@dataclass(repr=False)  # (no 16 GiB tensors in failure messages)
class RampProblem:
    problem: op.Problem
    points: torch.Tensor  # (B, Q, 1, 3)
    expected_out: torch.Tensor  # (B, Q, C) float64
    expected_mask: torch.Tensor  # (B, Q, N, 1)
    expected_d_points: torch.Tensor  # d sum(out) / d points, (B, Q, 1, 3) float64
    taps: dict[tuple[int, int, int], list[tuple[int, float]]]  # (b, q, c) -> 4 x (offset, bilinear weight)


def _ramp_problem(layout: Layout) -> RampProblem:
    """A lazily mapped level in ``layout`` holding one 2x2 ramp a (x - x0) + s (y - y0) + 100 (k + 1) +
    CHANNEL_STEP c per target k, and the queries sampling them at (x0 + fx, y0 + fy): each in its own camera
    only (one valid sample: a masked average of one)."""
    _assert_reaches_32_bit_wraps(layout)
    level = _as_layout(_lazy_zeros(layout.numel), layout)
    B, N, C, H, W = layout.sizes
    per_batch = [[t for t in layout.targets if t[0] == b] for b in range(B)]
    Q = len(per_batch[0])
    assert all(len(t) == Q for t in per_batch), "every batch element needs the same number of targets"
    points = torch.zeros(B, Q, 1, 3, dtype=F32)
    expected_out = torch.zeros(B, Q, C, dtype=F64)
    expected_mask = torch.zeros(B, Q, N, 1, dtype=torch.bool)
    d_points = torch.zeros(B, Q, 1, 3, dtype=F64)
    taps = {}
    channels = torch.arange(C, dtype=F64).view(C, 1, 1)
    dy, dx = torch.arange(2, dtype=F64).view(1, 2, 1), torch.arange(2, dtype=F64).view(1, 1, 2)
    k = 0
    for b in range(B):
        for q, (_, n, y0, x0) in enumerate(per_batch[b]):
            (fx, fy), (a, s) = FRACTIONS[k % len(FRACTIONS)], SLOPES[k % len(SLOPES)]
            base = 100.0 * (k + 1)
            level[b, n, :, y0 : y0 + 2, x0 : x0 + 2] = (
                a * dx + s * dy + base + CHANNEL_STEP * channels
            ).float()
            u, v = x0 + fx + 0.5, y0 + fy + 0.5  # ix = u - 0.5 when the image has the map's size
            points[b, q, 0] = torch.tensor([u + n * CAMERA_SHIFT, v, 1.0])
            expected_mask[b, q, n] = True
            expected_out[b, q] = a * fx + s * fy + base + CHANNEL_STEP * channels.flatten()
            d_points[b, q, 0] = torch.tensor([C * a, C * s, -C * (a * u + s * v)])  # at depth 1
            weights = ((1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy)
            for c in range(C):
                corners = [layout.offset(b, n, c, y0 + i, x0 + j) for i in (0, 1) for j in (0, 1)]
                taps[b, q, c] = list(zip(corners, weights, strict=True))
            k += 1
    lidar2img = torch.eye(4, dtype=F32).repeat(B, N, 1, 1)
    lidar2img[:, :, 0, 3] = -CAMERA_SHIFT * torch.arange(N, dtype=F32)
    problem = op.Problem(
        feats=[level], reference_points=points, lidar2img=lidar2img, image_size=(float(H), float(W))
    )
    return RampProblem(problem, points, expected_out, expected_mask, d_points, taps)


def _grad_out(ramp: RampProblem) -> torch.Tensor:
    """Distinct values in [1, 2) for every (b, q, c)."""
    shape = ramp.expected_out.shape
    return 1.0 + torch.arange(math.prod(shape), dtype=F32).view(shape) / math.prod(shape)


def _expected_gradient(ramp: RampProblem, grad_out: torch.Tensor) -> dict[int, float]:
    """Element offset -> grad_out times the bilinear weight, summed over the taps reading it."""
    expected: dict[int, float] = {}
    for (b, q, c), corners in ramp.taps.items():
        for offset, weight in corners:
            expected[offset] = expected.get(offset, 0.0) + grad_out[b, q, c].item() * weight
    return expected


def _assert_forward(ramp: RampProblem, out: torch.Tensor, mask: torch.Tensor) -> None:
    assert torch.equal(mask, ramp.expected_mask)
    torch.testing.assert_close(out.double(), ramp.expected_out, rtol=0, atol=VALUE_ATOL)


# ---------------------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", LAYOUTS, ids=[la.name for la in LAYOUTS])
def test_forward_and_point_gradients_beyond_2_31(layout):
    """Forward samples and the point gradients (which read the same taps) at offsets past 2^31 and 2^32."""
    ramp = _ramp_problem(layout)
    p = ramp.problem
    points = ramp.points.clone().requires_grad_(True)
    out, mask = feature_sampling(p.feats, points, p.lidar2img, p.image_size)
    _assert_forward(ramp, out, mask)
    (g_points,) = torch.autograd.grad(out.sum(), [points])
    torch.testing.assert_close(g_points.double(), ramp.expected_d_points, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("layout", LAYOUTS, ids=[la.name for la in LAYOUTS])
def test_feature_gradient_scatter_beyond_2_31(layout):
    """The feature-gradient scatter (accumulated in place, as SharedFeatures does) at offsets past 2^31 and
    2^32: grad_out times the bilinear weights at the taps, nothing written anywhere else."""
    ramp = _ramp_problem(layout)
    flat_grad = _lazy_zeros(layout.numel)
    grad_out = _grad_out(ramp)
    raw_args = ramp.problem.raw_args()
    torch.ops.detr3d_ops.feature_sampling_accumulate_grad(
        [_as_layout(flat_grad, layout)], grad_out, *raw_args
    )
    expected = _expected_gradient(ramp, grad_out)
    resident = _resident_element_ranges(flat_grad)
    # what lets the check read only the resident pages (the others are zero): the scatter wrote a few pages
    resident_bytes = sum(end - start for start, end in resident) * flat_grad.element_size()
    assert resident_bytes <= len(expected) * (2 << 20), f"{resident_bytes} bytes of the gradient touched"
    _assert_sparse(flat_grad, expected, WEIGHT_ATOL, resident)


@pytest.mark.skipif(
    os.environ.get("DETR3D_TEST_HUGE") != "1",
    reason="needs ~9.5 GiB of RAM (a dense 9 GiB feature gradient) and ~1 min; set DETR3D_TEST_HUGE=1",
)
@pytest.mark.parametrize("layout", AUTOGRAD_LAYOUTS, ids=[la.name for la in AUTOGRAD_LAYOUTS])
def test_autograd_feature_gradient_beyond_2_31(layout):
    """The op's own feature gradient (allocated, zeroed and scattered by its backward) of a level of more
    than 2^31 elements: grad_out times the bilinear weights at the taps (some past 2^31), zero elsewhere."""
    ramp = _ramp_problem(layout)
    p = ramp.problem
    feats = p.feats[0].requires_grad_(True)
    out, mask = feature_sampling([feats], p.reference_points, p.lidar2img, p.image_size)
    _assert_forward(ramp, out, mask)
    grad_out = _grad_out(ramp)
    (g,) = torch.autograd.grad(out, [feats], grad_out)
    assert g.shape == feats.shape and g.stride() == feats.stride()
    flat = g.as_strided((g.numel(),), (1,))  # dense: its memory, in storage order
    _assert_sparse(flat, _expected_gradient(ramp, grad_out), WEIGHT_ATOL, _chunks(g.numel()))


HUGE_STRIDES = (2**40, 2**33, 2**36)  # strides given to size-1 B, N and H (or W) dimensions


def _with_huge_strides(f: torch.Tensor, channels_last: bool, flat_axis: int) -> torch.Tensor:
    """``f`` (1, 1, C, H, W) with H == 1 (flat_axis 3) or W == 1 (flat_axis 4) as a view of the same values
    whose size-1 dimensions have strides > 2^32 (still non-overlapping and dense for PyTorch)."""
    _, _, C, H, W = f.shape
    if channels_last:
        inner = f.permute(0, 1, 3, 4, 2).contiguous()
        strides = [0, 0, 1, W * C, C]
    else:
        inner = f.contiguous()
        strides = [0, 0, H * W, W, 1]
    strides[0], strides[1], strides[flat_axis] = HUGE_STRIDES
    return inner.as_strided(f.shape, strides)


@pytest.mark.parametrize("channels_last", [False, True], ids=["nchw", "channels_last"])
@pytest.mark.parametrize("flat_axis", [3, 4], ids=["H1", "W1"])
def test_size_one_dims_with_strides_beyond_2_32(channels_last, flat_axis):
    """Size-1 dimensions keep any stride and still count as dense: the op passes such levels to the kernels
    as they are (same results as the contiguous level) and returns gradients with the input's strides. Only
    index 0 exists on these dimensions, so their strides never reach an offset (the layouts above test the
    arithmetic)."""
    shape = (1, 7) if flat_axis == 3 else (6, 1)
    problem = op.random_rig_problem(
        seed=5,
        n_cams=1,
        B=1,
        Q=40,
        P=2,
        C=4,
        shapes=(shape, (3, 5)),
        weights="6d",
        G=2,
        visible=0.9,
        dtype=F64,
    )
    base = evaluate(feature_sampling, problem)
    leaves = problem.leaves()
    strided = _with_huge_strides(leaves.feats[0], channels_last, flat_axis)
    assert strided.stride()[:2] == HUGE_STRIDES[:2] and max(strided.stride()) >= 2**32
    # dense for PyTorch, so the op hands these strides to the kernel (no contiguous copy)
    assert is_non_overlapping_and_dense_or_false(strided)
    kwargs = leaves.replace(feats=[strided, leaves.feats[1]]).kwargs()
    out, mask = feature_sampling(**kwargs)
    assert mask.any()
    assert torch.equal(mask, base[1])
    torch.testing.assert_close(out, base[0], rtol=1e-12, atol=1e-12)
    g = torch.autograd.grad(out, [strided, *leaves.tensors()[1:]], torch.ones_like(out))
    assert g[0].shape == strided.shape
    assert_forward_close((out, mask), reference.feature_sampling(**kwargs), F64)
    dense = problem.leaves()
    d_out, _ = feature_sampling(**dense.kwargs())
    d_g = torch.autograd.grad(d_out, dense.tensors(), torch.ones_like(d_out))
    for a, e in zip(g, d_g, strict=True):
        torch.testing.assert_close(a, e, rtol=1e-12, atol=1e-12)
