"""Reliability of detr3d_ops.feature_sampling beyond correctness on small inputs (issue #7).

- Thread safety: the op called concurrently from several Python threads (forward and backward) gives
  bit-identical results to serial calls.
- 64-bit index arithmetic: feature levels with more than 2^31 elements. The op copies non-dense levels to
  contiguous memory, so a cheap expanded view (stride 0) does not help: the kernel would see a dense copy of
  numel elements. What the kernel indexes is (b, n, c, y, x) times the strides of a dense level, so its
  offsets exceed 2^31 only if the level itself has more than 2^31 elements. Two cheap ways to get there:
    * size-1 dimensions may carry any stride and still count as dense (the op passes them through), so
      strides >= 2^32 on them reach the kernel with a storage of a few elements;
    * a level of 2^31+ float32 elements (8 GiB) backed by a private anonymous mmap: untouched pages are the
      kernel's shared zero page, so only the few pages written (the taps) use memory, and forward plus the
      point / matrix gradients read nothing else. The feature gradient is dense (8 GiB) and is only tested
      with DETR3D_TEST_HUGE=1 (needs ~10 GiB of RAM).
"""

from __future__ import annotations

import mmap
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch
from test_ops import assert_forward_close, evaluate
from torch._prims_common import is_non_overlapping_and_dense_or_false

from detr3d_ops import feature_sampling, reference

F32, F64 = torch.float32, torch.float64


# ---------------------------------------------------------------------------------------------------------
# Thread safety
# ---------------------------------------------------------------------------------------------------------
def _thread_problems():
    return [
        # large enough that the kernels run their parallel paths (work >= 2^15 multiply-adds)
        (op.rig_problem(scale=0.125, B=2, Q=120, P=2, C=32, weights="6d", G=4, dtype=F32), "nchw"),
        (op.rig_problem(scale=0.125, B=1, Q=200, P=1, C=24, dtype=F32), "channels_last"),
        (op.random_rig_problem(seed=3, B=2, Q=30, P=3, C=8, weights="5d", visible=0.7, dtype=F64), "mixed"),
        (op.random_rig_problem(seed=4, B=1, Q=10, P=2, C=3, visible=0.7, dtype=F64), "sliced"),
    ]


def test_concurrent_calls_from_python_threads_equal_serial_calls():
    problems = _thread_problems()
    serial = [evaluate(feature_sampling, p, layout) for p, layout in problems]
    jobs = [i % len(problems) for i in range(6 * len(problems))]
    start = threading.Barrier(4)

    def run(i):
        if i < 4:
            start.wait(timeout=60)  # the first call of every worker starts at the same time
        p, layout = problems[jobs[i]]
        return evaluate(feature_sampling, p, layout)

    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(run, range(len(jobs))))
    for i, (out, mask, grads) in enumerate(results):
        s_out, s_mask, s_grads = serial[jobs[i]]
        assert torch.equal(out, s_out) and torch.equal(mask, s_mask), f"job {i}"
        for g, sg in zip(grads, s_grads, strict=True):
            assert torch.equal(g, sg), f"job {i}"


# ---------------------------------------------------------------------------------------------------------
# Offsets beyond 2^31
# ---------------------------------------------------------------------------------------------------------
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
    """Offsets b * sB, n * sN, y0 * sY with strides >= 2^32 reach the kernel (size-1 dims keep any stride):
    same results as the contiguous level, gradients with the input's strides."""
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


def _lazy_zeros(numel: int, dtype: torch.dtype) -> tuple[mmap.mmap, torch.Tensor]:
    """A zero tensor of ``numel`` elements whose pages are only allocated when written."""
    itemsize = torch.empty((), dtype=dtype).element_size()
    try:
        buffer = mmap.mmap(-1, numel * itemsize, flags=mmap.MAP_PRIVATE)
    except (OSError, OverflowError, ValueError) as err:  # e.g. vm.overcommit_memory=2
        pytest.skip(f"cannot map {numel * itemsize / 2**30:.1f} GiB lazily: {err}")
    return buffer, torch.frombuffer(buffer, dtype=dtype, count=numel)


def _ramp_block(f: torch.Tensor, y0: int, x0: int, a: float, b: float, c: float) -> None:
    """Write the linear function a (x - x0) + b (y - y0) + c + channel into the 4x4 pixels at (y0-1, x0-1):
    bilinear interpolation reproduces it exactly, with d/dx = a and d/dy = b."""
    for y in range(y0 - 1, y0 + 3):
        for x in range(x0 - 1, x0 + 3):
            for ch in range(f.shape[2]):
                f[0, 0, ch, y, x] = a * (x - x0) + b * (y - y0) + c + ch


def _taps(H: int, W: int) -> list[tuple[int, int, float, float]]:
    """(y0, x0, fx, fy) of the sampled pixels: two at element offsets > 2^31, one near the origin."""
    return [(H - 3, W - 3, 0.25, 0.5), (H - 40, 17, 0.75, 0.25), (5, 9, 0.5, 0.5)]


def _big_level_problem(channels_last: bool, dtype=F32):
    """One camera (identity: u = x / z, v = y / z) over a level of > 2^31 elements, image = map size.

    Two queries sample ramps at element offsets > 2^31, one a ramp at a small offset (32-bit offsets would
    wrap to negative values: a crash or garbage).
    """
    C = 2 if channels_last else 1
    H = W = 32769 if channels_last else 46341
    numel = C * H * W
    assert numel > 2**31
    buffer, flat = _lazy_zeros(numel, dtype)
    feats = flat.view(1, 1, H, W, C).permute(0, 1, 4, 2, 3) if channels_last else flat.view(1, 1, C, H, W)
    taps = _taps(H, W)
    ramps = [(2.0, -3.0, 100.0), (-1.5, 0.5, 200.0), (0.25, 1.0, 300.0)]
    for (y0, x0, _, _), (a, b, c) in zip(taps, ramps, strict=True):
        _ramp_block(feats, y0, x0, a, b, c)
    # ix = u - 0.5 when the image has the map's size: u = x0 + fx + 0.5
    pixels = [(x0 + fx + 0.5, y0 + fy + 0.5) for y0, x0, fx, fy in taps]
    points = torch.tensor([[[u, v, 1.0] for u, v in pixels]], dtype=dtype)
    expected = torch.tensor(
        [
            [a * fx + b * fy + c + ch for ch in range(C)]
            for (_, _, fx, fy), (a, b, c) in zip(taps, ramps, strict=True)
        ],
        dtype=F64,
    )[None]
    # d sum(out) / d (x, y, z) at z = 1: C (a, b, -(a u + b v))
    d_point = torch.tensor(
        [[C * a, C * b, -C * (a * u + b * v)] for (a, b, _), (u, v) in zip(ramps, pixels, strict=True)],
        dtype=F64,
    )[None]
    problem = op.Problem(
        feats=[feats],
        reference_points=points,
        lidar2img=torch.eye(4, dtype=dtype)[None, None],
        image_size=(float(H), float(W)),
    )
    return buffer, problem, expected, d_point


@pytest.mark.parametrize("channels_last", [False, True], ids=["nchw", "channels_last"])
def test_level_beyond_2_31_elements_forward_and_geometry_gradients(channels_last):
    buffer, problem, expected, d_point = _big_level_problem(channels_last)
    try:
        points = problem.reference_points.clone().requires_grad_(True)
        mats = problem.lidar2img.clone().requires_grad_(True)
        out, mask = feature_sampling(problem.feats, points, mats, problem.image_size)
        assert mask.all()
        # float32 rounding of u / W_img moves the taps by up to ~W * 2^-24 px: the ramps keep that at 1e-2
        torch.testing.assert_close(out.double(), expected, rtol=0, atol=2e-2)
        g_points, g_mats = torch.autograd.grad(out.sum(), [points, mats])
        torch.testing.assert_close(g_points.double(), d_point, rtol=1e-4, atol=1e-3)
        # (no comparison with the reference here: grid_sample touches the whole level, 8 GiB of RSS)
        assert torch.isfinite(g_mats).all() and g_mats[0, 0, :3].abs().sum() > 0
    finally:
        del problem
        buffer.close()


def _chunked(t: torch.Tensor, reduce) -> float:
    """sum(reduce(rows)) over chunks of the H axis: reductions of an 8 GiB tensor without a full-size copy."""
    step = max(1, (1 << 24) // (t.shape[2] * t.shape[4]))
    return sum(reduce(t[:, :, :, y : y + step]) for y in range(0, t.shape[3], step))


@pytest.mark.skipif(
    os.environ.get("DETR3D_TEST_HUGE") != "1",
    reason="needs ~10 GiB of RAM (a dense 8 GiB feature gradient); set DETR3D_TEST_HUGE=1",
)
@pytest.mark.parametrize("channels_last", [False, True], ids=["nchw", "channels_last"])
def test_level_beyond_2_31_elements_feature_gradient(channels_last):
    buffer, problem, expected, _ = _big_level_problem(channels_last)
    try:
        feats = problem.feats[0].requires_grad_(True)
        out, mask = feature_sampling([feats], problem.reference_points, problem.lidar2img, problem.image_size)
        torch.testing.assert_close(out.double(), expected, rtol=0, atol=2e-2)
        grad_out = torch.arange(1.0, 1.0 + out.numel(), dtype=F32).view(out.shape)
        (g,) = torch.autograd.grad(out, [feats], grad_out)
        assert g.shape == feats.shape and g.stride() == feats.stride()
        # every query's four tap weights sum to 1 (masked average over one valid sample): the gradient's sum
        # is the sum of grad_out, and it lies entirely in the three 4x4 blocks (reductions without copies:
        # the gradient alone is 8 GiB)
        total = _chunked(g, lambda t: t.sum(dtype=F64).item())
        torch.testing.assert_close(total, grad_out.double().sum().item(), rtol=1e-5, atol=1e-5)
        H, W = feats.shape[3], feats.shape[4]
        blocks = 0.0
        for y0, x0, _, _ in _taps(H, W):
            block = g[0, 0, :, y0 - 1 : y0 + 3, x0 - 1 : x0 + 3]
            blocks += block.sum(dtype=F64).item()
            block.zero_()
        torch.testing.assert_close(blocks, total, rtol=1e-6, atol=1e-6)
        assert _chunked(g, lambda t: t.count_nonzero().item()) == 0
    finally:
        del problem
        buffer.close()


@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_large_feature_gradients_in_huge_page_mappings_equal_the_reference(layout):
    """Gradients of 4 MiB and more are mapped by the op itself (2 MiB aligned, huge pages advised); they
    must be ordinary tensors: equal to the reference, in the input's layout, usable by autograd's sums."""
    p = op.rig_problem(
        scale=0.5, levels=2, Q=200, C=32, weights="5d", dtype=torch.float32, seed=5, visible=0.7
    )
    if layout == "channels_last":
        p = op.relayout(p, "channels_last")
    big = p.feats[0]
    assert big.numel() * big.element_size() >= 4 << 20
    grads = {}
    for name, fn in (("op", feature_sampling), ("reference", reference.feature_sampling)):
        q = p.leaves()
        out, _ = fn(**q.kwargs())
        (out.square().sum() + out.sum()).backward()  # two uses of out: autograd adds into the same buffer
        grads[name] = [f.grad for f in q.feats]
    g = grads["op"][0]
    if os.environ.get("DETR3D_HUGE_PAGES", "1") != "0":
        assert g.data_ptr() % (2 << 20) == 0  # the huge-page path was taken
    assert g.stride() == big.stride()
    for a, b in zip(grads["op"], grads["reference"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    g.add_(1.0)  # writable, and freeing it later unmaps it (exercised when the test ends)
    del grads, g
