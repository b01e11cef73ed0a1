"""Tests of detr3d_ops.deformable_aggregation (Sparse4D's op) against references written from Sparse4D's sources.

`tests/sparse4d_reference.py` holds the two oracles: Sparse4D's CUDA kernel (the op must match it in the
forward and in every gradient) and Sparse4D's pure-PyTorch path (the op must match it everywhere except the
documented half-pixel border band and NaN locations). Locations cover the inside, outside [0, 1], exactly 0
and 1, the half-pixel band and NaN; plus gradcheck, opcheck, torch.compile, bitwise determinism across runs and
thread counts, overlapping and sparse map layouts, feature_maps_format, Sparse4D's two calling styles, the
pure-PyTorch path used off the CPU, and bad input.

Run with ``-s`` to see the largest forward/gradient errors against both references.
"""

from __future__ import annotations

import importlib

import pytest
import sparse4d_reference as s4d  # tests/ is on sys.path
import torch

import detr3d_ops
from detr3d_ops import (
    DeformableAggregationFunction,
    aggregation_torch,
    deformable_aggregation,
    feature_maps_format,
)

# the module (the package's attribute of that name is the function)
aggregation_module = importlib.import_module("detr3d_ops.deformable_aggregation")
F32, F64 = torch.float32, torch.float64
RAW = torch.ops.detr3d_ops.deformable_aggregation
RAW_BACKWARD = torch.ops.detr3d_ops.deformable_aggregation_backward
LEVELS = ((8, 20), (4, 10), (2, 5))  # a small pyramid, strides 1:2:4

_ERRORS: dict[tuple[str, str, str], float] = {}


@pytest.fixture(scope="module", autouse=True)
def _error_summary():
    yield
    if _ERRORS:
        print("\nmax |op - reference| / max |reference|:")
        for (reference, kind, dtype), err in sorted(_ERRORS.items()):
            print(f"  {reference:12s} {dtype:8s} {kind:18s} {err:.3e}")


def _record(reference: str, kind: str, actual: torch.Tensor, expected: torch.Tensor) -> None:
    scale = max(expected.abs().max().item(), 1e-30) if expected.numel() else 1.0
    err = (actual.double() - expected.double()).abs().max().item() / scale if expected.numel() else 0.0
    key = (reference, kind, str(expected.dtype).removeprefix("torch."))
    _ERRORS[key] = max(_ERRORS.get(key, 0.0), err)


def tol(dtype: torch.dtype) -> float:
    return 2e-5 if dtype == F32 else 1e-12


def assert_close(reference: str, kind: str, actual: torch.Tensor, expected: torch.Tensor) -> None:
    """Equal to a tolerance relative to the largest reference value (sums of many products)."""
    assert actual.shape == expected.shape and actual.dtype == expected.dtype, kind
    assert torch.isfinite(actual).all(), f"{kind}: non-finite values"
    _record(reference, kind, actual, expected)
    scale = max(expected.abs().max().item(), 1e-3)
    t = tol(expected.dtype)
    torch.testing.assert_close(actual, expected, atol=t * scale, rtol=t, msg=lambda m: f"{kind}: {m}")


# ---------------------------------------------------------------------------------------------------------
# Problems
# ---------------------------------------------------------------------------------------------------------
def special_coordinates(dtype: torch.dtype) -> torch.Tensor:
    """Coordinates at every edge case of every level: exactly 0 and 1, the half-pixel band just outside
    (-0.5 / W < x <= 0, 1 <= x < 1 + 0.5 / W), the half pixel just inside, far outside, and NaN."""
    values = [0.0, 1.0, -1e-7, 1 + 1e-7, 1e-7, 1 - 1e-7, -0.3, 1.3, -2.0, 5.0]
    for h, w in LEVELS:
        for size in (h, w):
            half = 0.5 / size
            values += [-0.25 * half, -0.75 * half, -half, 1 + 0.25 * half, 1 + 0.75 * half, 1 + half]
            values += [0.5 * half, 1 - 0.5 * half, half, 1 - half]
    return torch.tensor(values + [float("nan")], dtype=dtype)


def make_levels(bs=2, cams=3, C=8, levels=LEVELS, dtype=F64, seed=0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(bs, cams, C, h, w, generator=gen, dtype=dtype) for h, w in levels]


def make_locations(bs=2, anchors=6, pts=4, cams=3, dtype=F64, seed=0, margin=0.15, special=False):
    """Uniform in [-margin, 1 + margin]^2; with `special`, one coordinate of many locations is replaced by
    a special coordinate (the other one stays random, inside or outside)."""
    gen = torch.Generator().manual_seed(seed + 1)
    loc = (
        torch.rand(bs, anchors, pts, cams, 2, generator=gen, dtype=torch.float64) * (1 + 2 * margin) - margin
    )
    loc = loc.to(dtype)
    if special:
        values = special_coordinates(dtype)
        flat = loc.view(-1, 2)
        picks = torch.randint(0, len(values), (flat.shape[0],), generator=gen)
        axis = torch.randint(0, 2, (flat.shape[0],), generator=gen)
        use = torch.rand(flat.shape[0], generator=gen) < 0.6
        rows = torch.nonzero(use).flatten()
        flat[rows, axis[rows]] = values[picks[rows]]
        flat[0] = torch.tensor([0.0, 1.0], dtype=dtype)  # both coordinates special at once
        flat[1] = torch.tensor([float("nan"), 0.5], dtype=dtype)
    return loc


def make_weights(bs=2, anchors=6, pts=4, cams=3, levels=3, G=2, dtype=F64, seed=0):
    gen = torch.Generator().manual_seed(seed + 2)
    return torch.randn(bs, anchors, pts, cams, levels, G, generator=gen, dtype=torch.float64).to(dtype)


def make_problem(dtype=F64, seed=0, special=False, bs=2, cams=3, anchors=6, pts=4, C=8, G=2, levels=LEVELS):
    maps = make_levels(bs, cams, C, levels, dtype, seed)
    loc = make_locations(bs, anchors, pts, cams, dtype, seed, special=special)
    w = make_weights(bs, anchors, pts, cams, len(levels), G, dtype, seed)
    return maps, loc, w


def leaf(t: torch.Tensor) -> torch.Tensor:
    return t.detach().clone().requires_grad_(True)


def op_run(fn, maps, loc, w, grad_out):
    """fn(*format(maps), loc, w) with its gradients (mc_ms_feat, sampling_location, weights)."""
    feat, shapes, starts = s4d.sparse4d_feature_maps_format(maps)
    feat, loc, w = leaf(feat), leaf(loc), leaf(w)
    out = fn(feat, shapes, starts, loc, w)
    return [out.detach(), *torch.autograd.grad(out, (feat, loc, w), grad_out)]


def chain_run(maps, loc, w, grad_out):
    """Sparse4D's pure-PyTorch path and its gradients, the feature gradient in mc_ms_feat's layout."""
    maps, loc, w = [leaf(m) for m in maps], leaf(loc), leaf(w)
    out = s4d.pytorch_path_aggregation(maps, loc, w)
    grads = torch.autograd.grad(out, (*maps, loc, w), grad_out)
    grad_feat = s4d.sparse4d_feature_maps_format(list(grads[: len(maps)]))[0]
    return out.detach(), grad_feat, grads[-2], grads[-1]


def grad_out_like(maps, loc, seed=0):
    gen = torch.Generator().manual_seed(seed + 3)
    bs, anchors, C = loc.shape[0], loc.shape[1], maps[0].shape[2]
    return torch.randn(bs, anchors, C, generator=gen, dtype=torch.float64).to(loc.dtype)


def counts(loc: torch.Tensor) -> torch.Tensor:
    """(bs, A, P, N): the locations that count (strictly inside the unit square, not NaN)."""
    x, y = loc[..., 0], loc[..., 1]
    return (x > 0) & (x < 1) & (y > 0) & (y < 1)


def in_border_band(loc: torch.Tensor, levels=LEVELS) -> torch.Tensor:
    """(bs, A, P, N): locations that do not count but whose bilinear footprint reaches a border pixel on some
    level (-0.5 / W < x < 1 + 0.5 / W and the same for y with H), the band where Sparse4D's paths differ."""
    x, y = loc[..., 0], loc[..., 1]
    reach = torch.zeros_like(x, dtype=torch.bool)
    for h, w in levels:
        reach |= (x > -0.5 / w) & (x < 1 + 0.5 / w) & (y > -0.5 / h) & (y < 1 + 0.5 / h)
    return reach & ~counts(loc)


# ---------------------------------------------------------------------------------------------------------
# 1. The CUDA kernel's semantics: forward and every gradient
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.parametrize("seed, special, G", [(0, False, 2), (1, True, 2), (2, True, 1), (3, True, 8)])
def test_matches_cuda_kernel(dtype, seed, special, G):
    maps, loc, w = make_problem(dtype, seed, special, G=G)
    if special:
        assert torch.isnan(loc).any() and (loc == 0).any() and (loc == 1).any()
        assert in_border_band(loc).any() and counts(loc).any()
    grad_out = grad_out_like(maps, loc, seed)
    actual = op_run(deformable_aggregation, maps, loc, w, grad_out)
    expected = op_run(s4d.cuda_kernel_aggregation, maps, loc, w, grad_out)
    for kind, a, e in zip(
        ["forward", "grad mc_ms_feat", "grad location", "grad weights"], actual, expected, strict=True
    ):
        assert_close("cuda kernel", kind, a, e)


def test_locations_that_do_not_count_contribute_nothing():
    """Every location outside the open unit square (0, 1, the band, far outside, NaN) gives exactly the
    output of the same problem with its weights zeroed, and exactly zero location and weight gradients."""
    maps, loc, w = make_problem(F64, seed=4, special=True)
    grad_out = grad_out_like(maps, loc)
    out, g_feat, g_loc, g_w = op_run(deformable_aggregation, maps, loc, w, grad_out)
    keep = counts(loc)
    zeroed = torch.where(keep[..., None, None], w, torch.zeros_like(w))
    out_z, g_feat_z, _, _ = op_run(deformable_aggregation, maps, loc, zeroed, grad_out)
    assert torch.equal(out, out_z) and torch.equal(g_feat, g_feat_z)
    assert (g_loc[~keep] == 0).all() and (g_w[~keep] == 0).all()
    assert (g_loc[keep] != 0).any() and (g_w[keep] != 0).any()
    assert torch.isfinite(out).all() and torch.isfinite(g_feat).all()


# ---------------------------------------------------------------------------------------------------------
# 2. Sparse4D's pure-PyTorch path: equal except in the border band and at NaN
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F32, F64])
def test_matches_pytorch_path_away_from_the_border_band(dtype):
    """Locations inside, and outside beyond the band: the op equals the grid_sample chain, gradients too."""
    maps, loc, w = make_problem(dtype, seed=5, anchors=10)
    loc = torch.where(in_border_band(loc)[..., None], torch.full_like(loc, 0.5), loc)
    assert (~counts(loc)).any()
    grad_out = grad_out_like(maps, loc)
    actual = op_run(deformable_aggregation, maps, loc, w, grad_out)
    expected = chain_run(maps, loc, w, grad_out)
    for kind, a, e in zip(
        ["forward", "grad mc_ms_feat", "grad location", "grad weights"], actual, expected, strict=True
    ):
        assert_close("pytorch path", kind, a, e)


@pytest.mark.parametrize("dtype", [F32, F64])
def test_pytorch_path_differs_exactly_by_the_band(dtype):
    """With every special coordinate but NaN: the op equals the chain once the weights of the locations that
    do not count are zeroed (only band locations change anything), and differs from the plain chain."""
    maps, loc, w = make_problem(dtype, seed=6, special=True, anchors=10)
    loc = torch.where(torch.isnan(loc), torch.full_like(loc, 0.5), loc)
    band = in_border_band(loc)
    assert band.any()
    grad_out = grad_out_like(maps, loc)
    out = op_run(deformable_aggregation, maps, loc, w, grad_out)[0]
    zeroed = torch.where(counts(loc)[..., None, None], w, torch.zeros_like(w))
    assert_close("pytorch path", "forward, band", out, chain_run(maps, loc, zeroed, grad_out)[0])
    # Zeroing only the far-outside locations changes nothing in the chain: the band is the whole difference.
    band_kept = torch.where((counts(loc) | band)[..., None, None], w, torch.zeros_like(w))
    torch.testing.assert_close(
        chain_run(maps, loc, band_kept, grad_out)[0], chain_run(maps, loc, w, grad_out)[0]
    )
    difference = (chain_run(maps, loc, w, grad_out)[0] - out).abs().max().item()
    assert difference > 100 * tol(dtype)


def test_nan_location_is_nan_in_the_pytorch_path_and_nothing_here():
    maps, loc, w = make_problem(F64, seed=7, anchors=2, pts=1)
    loc[0, 0, 0, 1, 0] = float("nan")
    grad_out = grad_out_like(maps, loc)
    chain = chain_run(maps, loc, w, grad_out)[0]
    assert torch.isnan(chain[0, 0]).all() and torch.isfinite(chain[1]).all()
    out = op_run(deformable_aggregation, maps, loc, w, grad_out)[0]
    w_without = w.clone()
    w_without[0, 0, 0, 1] = 0
    assert torch.isfinite(out).all()
    assert torch.equal(out, op_run(deformable_aggregation, maps, loc, w_without, grad_out)[0])


def test_nan_weights_reach_only_the_groups_of_counting_locations():
    """As in the CUDA kernel: a NaN weight of a location that counts makes its group's channels NaN; one of a
    location that does not count is never read (the pure-PyTorch path multiplies it in: NaN)."""
    maps, loc, w = make_problem(F64, seed=29, anchors=3, pts=1, G=2)
    loc[:, :, :, :] = 0.5
    loc[1, 0, 0, 2] = torch.tensor([1.5, 0.5], dtype=F64)  # anchor 0 of batch 1, camera 2: does not count
    w[0, 0, 0, 1, 2, 1] = float("nan")  # counts: group 1 of batch 0, anchor 0
    w[1, 0, 0, 2, 0, 0] = float("nan")  # does not count
    out = deformable_aggregation(*s4d.sparse4d_feature_maps_format(maps), loc, w)
    nan = torch.isnan(out)
    assert nan[0, 0, 4:].all() and not nan[0, 0, :4].any()
    assert nan.sum() == 4
    assert torch.isnan(s4d.pytorch_path_aggregation(maps, loc, w)[1, 0, :4]).all()


# ---------------------------------------------------------------------------------------------------------
# 3. gradcheck, opcheck, torch.compile
# ---------------------------------------------------------------------------------------------------------
def _raw_args(dtype=F64, requires_grad=False, **kw):
    maps, loc, w = make_problem(dtype, **kw)
    feat, shapes, starts = s4d.sparse4d_feature_maps_format(maps)
    if requires_grad:
        feat, loc, w = leaf(feat), leaf(loc), leaf(w)
    return feat, shapes, starts, loc, w


def test_gradcheck():
    feat, shapes, starts, loc, w = _raw_args(
        seed=8, bs=1, cams=2, anchors=3, pts=2, C=4, G=2, levels=((4, 6), (2, 3)), requires_grad=True
    )
    assert counts(loc).any() and (~counts(loc)).any()
    assert torch.autograd.gradcheck(
        lambda f, xy, ww: deformable_aggregation(f, shapes, starts, xy, ww),
        (feat, loc, w),
        eps=1e-6,
        atol=1e-8,
    )


@pytest.mark.parametrize("case", ["f64_int64", "f32_int32"])
def test_opcheck(case):
    """Schema, fake kernel, autograd registration and AOT dispatch (dynamic shapes), with Sparse4D's int64
    indices and with the int32 ones its Function casts to."""
    if case == "f64_int64":
        args = _raw_args(F64, True, seed=10, bs=1, cams=2, anchors=3, pts=2, C=4, special=True)
    else:
        feat, shapes, starts, loc, w = _raw_args(F32, True, seed=11, bs=1, cams=2, anchors=3, pts=2, C=4, G=4)
        args = (feat, shapes.int(), starts.int(), loc, w)
    torch.library.opcheck(RAW.default, args)


@pytest.mark.slow
@pytest.mark.parametrize("dynamic", [False, True])
def test_torch_compile(dynamic):
    def fn(feat, shapes, starts, loc, w):
        return deformable_aggregation(feat, shapes, starts, loc, w) * 2.0

    torch._dynamo.reset()
    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True, dynamic=dynamic)
    for anchors in (3, 5):
        args = _raw_args(F32, seed=13 + anchors, anchors=anchors, special=True)
        results = []
        for f in (fn, compiled):
            feat, shapes, starts, loc, w = (leaf(a) if a.is_floating_point() else a for a in args)
            out = f(feat, shapes, starts, loc, w)
            results.append((out.detach(), *torch.autograd.grad(out.sum(), (feat, loc, w))))
        for a, b in zip(*results, strict=True):
            assert torch.equal(a, b)


# ---------------------------------------------------------------------------------------------------------
# 4. Determinism and the owner-writes feature gradient
# ---------------------------------------------------------------------------------------------------------
def _all_outputs(args, grad_out):
    feat, shapes, starts, loc, w = (leaf(a) if a.is_floating_point() else a for a in args)
    out = deformable_aggregation(feat, shapes, starts, loc, w)
    return [out.detach(), *torch.autograd.grad(out, (feat, loc, w), grad_out)]


def test_bit_identical_across_runs_and_thread_counts():
    """A problem split into many tasks (work far above the single-thread threshold): every output and
    gradient has the same bits on every run and with 1, 2, 3 and 5 threads."""
    maps, loc, w = make_problem(
        F32, seed=14, bs=2, cams=3, anchors=120, pts=4, C=32, G=4, levels=((16, 40), (8, 20), (4, 10))
    )
    args = (*s4d.sparse4d_feature_maps_format(maps), loc, w)
    grad_out = grad_out_like(maps, loc)
    old = torch.get_num_threads()
    runs = []
    try:
        for threads in (2, 1, 3, 5, 2):
            torch.set_num_threads(threads)
            runs.append(_all_outputs(args, grad_out))
    finally:
        torch.set_num_threads(old)
    for other in runs[1:]:
        for a, b in zip(runs[0], other, strict=True):
            assert torch.equal(a.view(torch.int32), b.view(torch.int32))


def _custom_layout(dtype, overlap: bool):
    """Maps placed by hand in a larger dim 1: rows left unused before, between and after them, and (with
    `overlap`) camera 1 reading camera 0's maps and camera 2's level 0 starting half a row into camera 0's."""
    gen = torch.Generator().manual_seed(15)
    shapes = torch.tensor([[[6, 10], [3, 5]], [[6, 10], [3, 5]], [[4, 8], [2, 4]]], dtype=torch.int64)
    if overlap:
        starts = torch.tensor([[7, 70], [7, 70], [12, 90]])
    else:
        starts = torch.tensor([[7, 70], [90, 151], [170, 210]])
    F_rows = 230
    feat = torch.randn(2, F_rows, 8, generator=gen, dtype=torch.float64).to(dtype)
    loc = make_locations(2, 9, 3, 3, dtype, seed=15, margin=0.05)
    w = make_weights(2, 9, 3, 3, 2, 2, dtype, seed=15)
    return feat, shapes, starts, loc, w


@pytest.mark.parametrize("overlap", [False, True])
@pytest.mark.parametrize("dtype", [F32, F64])
def test_sparse_and_overlapping_map_layouts(overlap, dtype):
    """Unused rows of dim 1 get zero gradient; maps that share rows get the sum of their contributions (the
    rows are scattered by one task, in order): equal to the CUDA kernel, and bit-identical across threads."""
    args = _custom_layout(dtype, overlap)
    feat = args[0]
    gen = torch.Generator().manual_seed(16)
    grad_out = torch.randn(2, 9, 8, generator=gen, dtype=torch.float64).to(dtype)
    expected = [None, None, None, None]
    f, shapes, starts, loc, w = (leaf(a) if a.is_floating_point() else a for a in args)
    ref = s4d.cuda_kernel_aggregation(f, shapes, starts, loc, w)
    expected = [ref.detach(), *torch.autograd.grad(ref, (f, loc, w), grad_out)]
    old = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            runs.append(_all_outputs(args, grad_out))
    finally:
        torch.set_num_threads(old)
    for kind, a, e in zip(
        ["forward", "grad mc_ms_feat", "grad location", "grad weights"], runs[0], expected, strict=True
    ):
        assert_close("cuda kernel", kind, a, e)
    used = torch.zeros(feat.shape[1], dtype=torch.bool)
    for (H, W), s in zip(shapes.view(-1, 2).tolist(), starts.flatten().tolist(), strict=True):
        used[s : s + H * W] = True
    assert (runs[0][1][:, ~used] == 0).all() and (runs[0][1][:, used] != 0).any()
    for other in runs[1:]:
        for a, b in zip(runs[0], other, strict=True):
            assert torch.equal(a, b)


# ---------------------------------------------------------------------------------------------------------
# 5. Sparse4D's interface: feature_maps_format, both calling styles, dtypes, the off-CPU path
# ---------------------------------------------------------------------------------------------------------
def test_feature_maps_format_matches_sparse4d():
    maps = make_levels(bs=2, cams=3, C=5, dtype=F32, seed=17)
    ours = feature_maps_format(maps)
    theirs = s4d.sparse4d_feature_maps_format(maps)
    for a, b in zip(ours, theirs, strict=True):
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert ours[0].is_contiguous()
    # channels-last levels flatten to the same values
    cl = [m.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3) for m in maps]
    assert torch.equal(feature_maps_format(cl)[0], theirs[0])


def test_feature_maps_format_camera_groups_and_inverse():
    """Two groups of cameras with their own sizes: each group's start indices index its own rows (Sparse4D
    restarts them at 0), so the op on the joint triple is the op on each group; inverse gives the levels back."""
    group_a = make_levels(bs=2, cams=2, C=4, levels=((6, 10), (3, 5)), seed=18)
    group_b = make_levels(bs=2, cams=1, C=4, levels=((4, 12), (2, 6)), seed=19)
    feat, shapes, starts = feature_maps_format([group_a, group_b])
    a, b = feature_maps_format(group_a), feature_maps_format(group_b)
    assert torch.equal(feat, torch.cat([a[0], b[0]], dim=1))
    assert torch.equal(shapes, torch.cat([a[1], b[1]]))
    assert torch.equal(starts, torch.cat([a[2], b[2] + a[0].shape[1]]))
    loc = make_locations(2, 5, 2, 3, F64, seed=18)
    w = make_weights(2, 5, 2, 3, 2, 2, F64, seed=18)
    joint = deformable_aggregation(feat, shapes, starts, loc, w)
    split = deformable_aggregation(*a, loc[:, :, :, :2], w[:, :, :, :2]) + deformable_aggregation(
        *b, loc[:, :, :, 2:], w[:, :, :, 2:]
    )
    torch.testing.assert_close(joint, split, rtol=1e-13, atol=1e-13)
    back = feature_maps_format([feat, shapes, starts], inverse=True)
    assert len(back) == 2
    for got, want in zip(back, [group_a, group_b], strict=True):
        assert len(got) == len(want) and all(torch.equal(g, x) for g, x in zip(got, want, strict=True))


def test_both_sparse4d_calling_styles():
    """v3's blocks.py: DAF(*feature_maps, points_2d, weights) with DAF = deformable_aggregation_function;
    v2's: DeformableAggregationFunction.apply(*feature_maps, points_2d, weights)."""
    maps, loc, w = make_problem(F32, seed=20, special=True)
    feature_maps = feature_maps_format(maps)
    direct = deformable_aggregation(*feature_maps, loc, w)
    assert torch.equal(detr3d_ops.deformable_aggregation_function(*feature_maps, loc, w), direct)
    assert torch.equal(DeformableAggregationFunction.apply(*feature_maps, loc, w), direct)
    # Sparse4D's Function casts the indices with .int(): int32 gives the same result
    assert torch.equal(
        deformable_aggregation(feature_maps[0], *[t.int() for t in feature_maps[1:]], loc, w), direct
    )


def test_low_precision_inputs_are_computed_in_float32():
    maps, loc, w = make_problem(F32, seed=21)
    feat, shapes, starts = s4d.sparse4d_feature_maps_format(maps)
    half = [t.half() for t in (feat, loc, w)]
    leaves = [leaf(t) for t in half]
    out = deformable_aggregation(leaves[0], shapes, starts, leaves[1], leaves[2])
    assert out.dtype == F32
    expected = deformable_aggregation(half[0].float(), shapes, starts, half[1].float(), half[2].float())
    assert torch.equal(out, expected)
    grads = torch.autograd.grad(out.sum(), leaves)
    assert [g.dtype for g in grads] == [torch.float16] * 3


def on_pixel_centre(loc: torch.Tensor, levels=LEVELS) -> torch.Tensor:
    """(bs, A, P, N): a coordinate lies exactly on a pixel centre of some level (x W - 0.5 an integer), where
    the sample's derivative jumps and a last-bit difference in the tap coordinate picks the other side."""
    x, y = loc[..., 0].double(), loc[..., 1].double()
    hit = torch.zeros_like(x, dtype=torch.bool)
    for h, w in levels:
        for c, size in ((x, w), (y, h)):
            t = c * size - 0.5
            hit |= (t - t.round()).abs() < 1e-5
    return hit


@pytest.mark.parametrize("dtype", [F32, F64])
def test_pure_pytorch_path_matches_cuda_kernel(dtype):
    """detr3d_ops.aggregation_torch, what runs off the CPU, on the CPU against the kernel's reference. Its
    grid_sample rounds the tap coordinate differently in the last bit, so the location gradient is compared
    away from pixel centres (the value and the other gradients are continuous there)."""
    maps, loc, w = make_problem(dtype, seed=22, special=True)
    grad_out = grad_out_like(maps, loc)
    actual = op_run(aggregation_torch.deformable_aggregation, maps, loc, w, grad_out)
    expected = op_run(s4d.cuda_kernel_aggregation, maps, loc, w, grad_out)
    smooth = ~on_pixel_centre(loc)
    assert smooth.any() and (~smooth & counts(loc)).any()
    actual[2], expected[2] = actual[2][smooth], expected[2][smooth]
    for kind, a, e in zip(
        ["forward", "grad mc_ms_feat", "grad location", "grad weights"], actual, expected, strict=True
    ):
        assert_close("cuda kernel", "torch path " + kind, a, e)


def test_non_cpu_device_runs_the_pure_pytorch_path(monkeypatch):
    """Tensors on a device without the op's kernels (CUDA, ...) go to aggregation_torch: CPU tensors routed as
    such a device's are."""
    calls = []

    def record(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights):
        calls.append(mc_ms_feat.device)
        return mc_ms_feat.new_zeros(
            sampling_location.shape[0], sampling_location.shape[1], mc_ms_feat.shape[2]
        )

    monkeypatch.setattr(aggregation_module, "_has_op_kernels", lambda device: False)
    monkeypatch.setattr(aggregation_torch, "deformable_aggregation", record)
    out = deformable_aggregation(*_raw_args(F32, seed=23))
    assert calls == [torch.device("cpu")] and out.shape == (2, 6, 8)


def test_meta_tensors_give_shapes_and_gradient_shapes():
    """On meta tensors (shape inference, e.g. building a model on the meta device) the op's fake kernel answers:
    the output's and every gradient's shape, dtype and device, with and without autograd. (The pure-PyTorch
    path cannot run there: it reads the integer tensors' values.)"""
    args = [t.to("meta") for t in _raw_args(F32, seed=29)]
    with torch.no_grad():
        out = deformable_aggregation(*args)
    assert out.device.type == "meta" and out.shape == (2, 6, 8) and out.dtype == F32
    feat, shapes, starts, loc, w = (a.requires_grad_() if a.is_floating_point() else a for a in args)
    out = deformable_aggregation(feat, shapes, starts, loc, w)
    assert out.device.type == "meta" and out.shape == (2, 6, 8)
    grads = torch.autograd.grad(out.sum(), (feat, loc, w))
    assert [(g.shape, g.device.type, g.dtype) for g in grads] == [
        (t.shape, "meta", F32) for t in (feat, loc, w)
    ]
    with pytest.raises(ValueError, match="weights"):  # the shape checks still run
        deformable_aggregation(feat, shapes, starts, loc, w[..., :1, :])


@pytest.mark.parametrize("empty", ["bs", "C"])
def test_feature_maps_format_with_empty_batch_or_channels(empty):
    """bs = 0 or C = 0: the flattened features keep their full shape (bs, rows, C) and the indices are those of
    the non-empty problem; the op and the inverse accept them."""
    bs, C = (0, 4) if empty == "bs" else (2, 0)
    maps = make_levels(bs=bs, cams=3, C=C, seed=30)
    feat, shapes, starts = feature_maps_format(maps)
    rows = 3 * sum(h * w for h, w in LEVELS)
    assert feat.shape == (bs, rows, C)
    reference = feature_maps_format(make_levels(bs=1, cams=3, C=1, seed=30))
    assert torch.equal(shapes, reference[1]) and torch.equal(starts, reference[2])
    G = 2 if C else 1
    out = deformable_aggregation(
        feat, shapes, starts, make_locations(bs, 4, 2, 3), make_weights(bs, 4, 2, 3, G=G)
    )
    assert out.shape == (bs, 4, C)
    back = feature_maps_format([feat, shapes, starts], inverse=True)
    assert [tuple(t.shape) for t in back[0]] == [tuple(m.shape) for m in maps]


@pytest.mark.parametrize("groups", [False, True])
def test_feature_maps_format_refuses_empty_levels_by_name(groups):
    maps = make_levels(bs=2, cams=3, C=4, seed=31)
    maps[1] = maps[1][:, :, :, :0]  # H = 0
    if groups:
        with pytest.raises(ValueError, match=r"^feature_maps\[1\]\[1\]: expected H and W >= 1, got shape"):
            feature_maps_format([make_levels(bs=2, cams=1, C=4, seed=32), maps])
    else:
        with pytest.raises(
            ValueError, match=r"^feature_maps\[1\]: expected H and W >= 1, got shape \(2, 3, 4, 0, 10\)$"
        ):
            feature_maps_format(maps)


# ---------------------------------------------------------------------------------------------------------
# 6. Bad input: a clear error naming the argument (the public function, and the raw op's own checks)
# ---------------------------------------------------------------------------------------------------------
def _bad(index, value):
    def change(args):
        args = list(args)
        args[index] = value(args) if callable(value) else value
        return args

    return change


BAD_INPUTS = {
    "feat_not_3d": (_bad(0, lambda a: a[0][None]), ValueError, "mc_ms_feat"),
    "feat_int": (_bad(0, lambda a: a[0].long()), TypeError, "mc_ms_feat"),
    "feat_not_tensor": (_bad(0, "features"), TypeError, "mc_ms_feat"),
    "shape_float": (_bad(1, lambda a: a[1].float()), TypeError, "spatial_shape"),
    "shape_wrong_last_dim": (_bad(1, lambda a: a[1][..., :1]), ValueError, "spatial_shape"),
    "shape_2d": (_bad(1, lambda a: a[1][0]), ValueError, "spatial_shape"),
    "start_float": (_bad(2, lambda a: a[2].double()), TypeError, "scale_start_index"),
    "start_wrong_shape": (_bad(2, lambda a: a[2][:, :1]), ValueError, "scale_start_index"),
    "location_wrong_cams": (_bad(3, lambda a: a[3][:, :, :, :1]), ValueError, "sampling_location"),
    "location_wrong_batch": (_bad(3, lambda a: a[3][:1]), ValueError, "sampling_location"),
    "location_3_coords": (
        _bad(3, lambda a: torch.cat([a[3], a[3][..., :1]], -1)),
        ValueError,
        "sampling_location",
    ),
    "location_dtype": (_bad(3, lambda a: a[3].float()), TypeError, "sampling_location"),
    "weights_5d": (_bad(4, lambda a: a[4][..., 0]), ValueError, "weights"),
    "weights_wrong_levels": (_bad(4, lambda a: a[4][:, :, :, :, :1]), ValueError, "weights"),
    "weights_groups_not_dividing": (
        _bad(4, lambda a: torch.cat([a[4], a[4][..., :1]], -1)),
        ValueError,
        "weights",
    ),
    "weights_dtype": (_bad(4, lambda a: a[4].float()), TypeError, "weights"),
    "indices_device": (_bad(2, lambda a: a[2].to("meta")), ValueError, "scale_start_index"),
}

# Values of the integer tensors: checked where they are read (the C++ entry point, and the pure-PyTorch path).
BAD_VALUES = {
    "start_overruns": (lambda s, t, F: (s, t + torch.tensor([[0, 0, 0], [0, 0, 0], [0, 0, 1]]))),
    "start_far_beyond": (lambda s, t, F: (s, t + 10 * F)),
    "start_negative": (lambda s, t, F: (s, t - 1)),
    "shape_too_large": (lambda s, t, F: (s * torch.tensor([1, 2]), t)),
    "shape_zero": (lambda s, t, F: (s * torch.tensor([1, 0]), t)),
    "shape_negative": (lambda s, t, F: (-s, t)),
    "shape_overflowing_int64": (lambda s, t, F: (torch.full_like(s, 2**40), t)),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_names_the_argument(case):
    change, error, name = BAD_INPUTS[case]
    args = change(_raw_args(F64, seed=24))
    with pytest.raises(error, match=name):
        deformable_aggregation(*args)


@pytest.mark.parametrize("case", sorted(BAD_VALUES))
@pytest.mark.parametrize(
    "entry",
    ["public", "raw_forward", "raw_backward", "torch_path"],
)
def test_bad_index_values_name_the_argument(case, entry):
    feat, shapes, starts, loc, w = _raw_args(F64, seed=25)
    shapes, starts = BAD_VALUES[case](shapes, starts, feat.shape[1])
    name = "scale_start_index" if case.startswith("start") else "spatial_shape|scale_start_index"
    with pytest.raises(ValueError, match=name):
        if entry == "public":
            deformable_aggregation(feat, shapes, starts, loc, w)
        elif entry == "raw_forward":
            RAW(feat, shapes, starts, loc, w)
        elif entry == "raw_backward":
            RAW_BACKWARD(feat.new_zeros(2, 6, 8), feat, shapes, starts, loc, w, [True, True, True])
        else:
            aggregation_torch.deformable_aggregation(feat, shapes, starts, loc, w)


@pytest.mark.parametrize("case", ["shape_float", "location_wrong_cams", "weights_groups_not_dividing"])
def test_raw_op_checks_shapes_itself(case):
    change, error, name = BAD_INPUTS[case]
    with pytest.raises(error, match=name):
        RAW(*change(_raw_args(F64, seed=26)))


def test_raw_backward_checks_grad_out():
    args = _raw_args(F64, seed=27)
    with pytest.raises(ValueError, match="grad_out"):
        RAW_BACKWARD(torch.zeros(2, 6, 7, dtype=F64), *args, [True, True, True])
    with pytest.raises(TypeError, match="grad_out"):
        RAW_BACKWARD(torch.zeros(2, 6, 8, dtype=F32), *args, [True, True, True])


def test_feature_maps_format_bad_input():
    maps = make_levels(bs=2, cams=3, C=4, seed=28)
    with pytest.raises(ValueError, match=r"feature_maps\[1\]"):
        feature_maps_format([maps[0], maps[1][:, :2]])
    with pytest.raises(ValueError, match=r"feature_maps\[0\]"):
        feature_maps_format([maps[0][0]])
    with pytest.raises(ValueError, match=r"feature_maps\[1\]"):
        feature_maps_format([maps, [m[:, :, :2] for m in maps]])
    with pytest.raises(TypeError, match="feature_maps"):
        feature_maps_format(maps[0])
