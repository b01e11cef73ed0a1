"""Tests of detr3d_ops.multi_scale_deformable_attention against references written from the sources.

Two oracles: `tests/msda_reference.py`, the CUDA kernel of Deformable DETR / mmcv written from its source (the op
must match it in the forward and in every gradient, NaN and edge locations included), and
`detr3d_ops.msda.reference.pytorch_path`, mmcv's `multi_scale_deformable_attn_pytorch` (equal for finite
locations; the documented differences at NaN / inf are tested both ways). Plus gradcheck, opcheck,
torch.compile, bitwise determinism across thread counts, overlapping and sparse level layouts, dtypes, the
pure-PyTorch path used off the CPU, and bad input (the public function and the raw op's own checks).
"""

from __future__ import annotations

import msda_reference as ref  # tests/ is on sys.path
import pytest
import torch

import detr3d_ops
from detr3d_ops.msda import multi_scale_deformable_attention as msda
from detr3d_ops.msda import reference

F32, F64 = torch.float32, torch.float64
RAW = torch.ops.detr3d_ops.multi_scale_deformable_attention
RAW_BACKWARD = torch.ops.detr3d_ops.multi_scale_deformable_attention_backward
LEVELS = ((6, 9), (3, 5), (2, 2), (1, 3))  # non-square, and levels of one row / two pixels


def tol(dtype: torch.dtype) -> float:
    return 1e-5 if dtype == F32 else 1e-12


def assert_close(kind: str, actual: torch.Tensor, expected: torch.Tensor) -> None:
    """Equal to a tolerance relative to the largest reference value (sums of many products)."""
    assert actual.shape == expected.shape and actual.dtype == expected.dtype, kind
    assert torch.isfinite(actual).all(), f"{kind}: non-finite values"
    scale = max(expected.abs().max().item(), 1e-3) if expected.numel() else 1.0
    t = tol(expected.dtype)
    torch.testing.assert_close(actual, expected, atol=t * scale, rtol=t, msg=lambda m: f"{kind}: {m}")


# ---------------------------------------------------------------------------------------------------------
# Problems
# ---------------------------------------------------------------------------------------------------------
def edge_coordinates(dtype: torch.dtype, levels=LEVELS) -> torch.Tensor:
    """Coordinates at the kernel's edges on every level: pixel -1 and H exactly (x = -0.5 / W, 1 + 0.5 / W), just
    inside and outside them, the half-pixel band, 0 and 1, far outside."""
    values = [0.0, 1.0, -2.0, 3.0, 0.5]
    for h, w in levels:
        for size in (h, w):
            half = 0.5 / size
            values += [-half, 1 + half, -half * 0.999, 1 + half * 0.999, -half * 1.001, 1 + half * 1.001]
            values += [-0.5 * half, 1 + 0.5 * half, half, 1 - half]
    return torch.tensor(values, dtype=dtype)


def make_problem(
    dtype=F64, seed=0, bs=2, Q=5, heads=3, head_dim=4, levels=LEVELS, P=3, margin=0.3, edges=False, nan=False
):
    """value (bs, K, heads, head_dim) with the levels consecutive; locations uniform in [-margin, 1 + margin]^2,
    with `edges` one coordinate of many replaced by an edge coordinate, with `nan` some NaN and inf."""
    gen = torch.Generator().manual_seed(seed)
    K = sum(h * w for h, w in levels)
    value = torch.randn(bs, K, heads, head_dim, generator=gen, dtype=F64).to(dtype)
    shapes = torch.tensor(levels, dtype=torch.int64)
    sizes = shapes[:, 0] * shapes[:, 1]
    starts = torch.cumsum(sizes, 0) - sizes
    L = len(levels)
    loc = torch.rand(bs, Q, heads, L, P, 2, generator=gen, dtype=F64) * (1 + 2 * margin) - margin
    if edges:
        values = edge_coordinates(F64, levels)
        flat = loc.view(-1, 2)
        picks = torch.randint(0, len(values), (flat.shape[0],), generator=gen)
        axis = torch.randint(0, 2, (flat.shape[0],), generator=gen)
        rows = torch.nonzero(torch.rand(flat.shape[0], generator=gen) < 0.6).flatten()
        flat[rows, axis[rows]] = values[picks[rows]]
    if nan:
        flat = loc.view(-1, 2)
        flat[1, 0] = float("nan")
        flat[4, 1] = float("nan")
        flat[7] = float("inf")
        flat[9, 1] = -float("inf")
    weights = torch.randn(bs, Q, heads, L, P, generator=gen, dtype=F64)
    return value, shapes, starts, loc.to(dtype), weights.to(dtype)


def leaf(t: torch.Tensor) -> torch.Tensor:
    return t.detach().clone().requires_grad_(True)


def run(fn, value, shapes, starts, loc, w, grad_out):
    """fn(value, shapes, starts, loc, w) and its gradients (value, sampling_locations, attention_weights)."""
    value, loc, w = leaf(value), leaf(loc), leaf(w)
    out = fn(value, shapes, starts, loc, w)
    return [out.detach(), *torch.autograd.grad(out, (value, loc, w), grad_out)]


def pytorch_path(value, shapes, starts, loc, w):
    return reference.pytorch_path(value, shapes, loc, w)


def grad_out_like(value, loc, seed=0):
    gen = torch.Generator().manual_seed(seed + 100)
    bs, Q, heads = loc.shape[:3]
    return torch.randn(bs, Q, heads * value.shape[3], generator=gen, dtype=F64).to(value.dtype)


def counts(loc: torch.Tensor, shapes: torch.Tensor) -> torch.Tensor:
    """(bs, Q, heads, L, P): the samples the kernel counts (-1 < h < H, -1 < w < W; False for NaN)."""
    hw = shapes.to(loc.dtype)  # (L, 2) as (H, W)
    w_im = loc[..., 0] * hw[:, 1, None] - 0.5
    h_im = loc[..., 1] * hw[:, 0, None] - 0.5
    return (h_im > -1) & (w_im > -1) & (h_im < hw[:, 0, None]) & (w_im < hw[:, 1, None])


KINDS = ["forward", "grad value", "grad sampling_locations", "grad attention_weights"]


# ---------------------------------------------------------------------------------------------------------
# 1. The CUDA kernel's semantics, and mmcv's pure-PyTorch path
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.parametrize("seed, edges, nan", [(0, False, False), (1, True, False), (2, True, True)])
def test_matches_cuda_kernel(dtype, seed, edges, nan):
    args = make_problem(dtype, seed, edges=edges, nan=nan)
    c = counts(args[3], args[1])
    assert c.any() and (~c).any()
    grad_out = grad_out_like(args[0], args[3], seed)
    actual = run(msda, *args, grad_out)
    expected = run(ref.cuda_kernel_msda, *args, grad_out)
    for kind, a, e in zip(KINDS, actual, expected, strict=True):
        assert_close(kind, a, e)


@pytest.mark.parametrize("dtype", [F32, F64])
def test_matches_mmcv_pytorch_path(dtype):
    """Finite locations inside, around and far outside every level: the op equals mmcv's grid_sample chain in
    the forward and every gradient."""
    args = make_problem(dtype, seed=3, Q=8, margin=0.5)
    assert (~counts(args[3], args[1])).any()
    grad_out = grad_out_like(args[0], args[3])
    actual = run(msda, *args, grad_out)
    expected = run(pytorch_path, *args, grad_out)
    for kind, a, e in zip(KINDS, actual, expected, strict=True):
        assert_close(kind, a, e)


def test_samples_that_do_not_count_contribute_nothing():
    """Every sample outside the kernel's test (edges, far outside, NaN, inf) gives exactly the output of the same
    problem with its weight zeroed, and exactly zero location and weight gradients."""
    value, shapes, starts, loc, w = make_problem(F64, seed=4, edges=True, nan=True)
    grad_out = grad_out_like(value, loc)
    out, g_value, g_loc, g_w = run(msda, value, shapes, starts, loc, w, grad_out)
    keep = counts(loc, shapes)
    zeroed = torch.where(keep, w, torch.zeros_like(w))
    out_z, g_value_z, _, _ = run(msda, value, shapes, starts, loc, zeroed, grad_out)
    assert torch.equal(out, out_z) and torch.equal(g_value, g_value_z)
    assert (g_loc[~keep] == 0).all() and (g_w[~keep] == 0).all()
    assert (g_loc[keep] != 0).any() and (g_w[keep] != 0).any()
    assert torch.isfinite(out).all() and torch.isfinite(g_value).all()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_location_is_nan_in_the_pytorch_path_and_nothing_here(bad):
    """The documented difference: grid_sample makes the query's output NaN (for inf too); the op skips it."""
    value, shapes, starts, loc, w = make_problem(F64, seed=5, Q=2, P=1)
    loc[0, 1, 2, 1, 0, 0] = bad  # batch 0, query 1, head 2, level 1
    chain = pytorch_path(value, shapes, starts, loc, w)
    head_dim = value.shape[3]
    assert torch.isnan(chain[0, 1, 2 * head_dim : 3 * head_dim]).all()
    assert torch.isfinite(chain[1]).all() and torch.isfinite(chain[0, 0]).all()
    out = msda(value, shapes, starts, loc, w)
    w_without = w.clone()
    w_without[0, 1, 2, 1, 0] = 0
    assert torch.isfinite(out).all()
    assert torch.equal(out, msda(value, shapes, starts, loc, w_without))


def test_nan_weight_reaches_only_samples_that_count():
    """As in the CUDA kernel: a NaN attention weight of a counting sample makes its head's channels NaN; one of a
    sample that does not count is never read (the pure-PyTorch path multiplies it in: NaN)."""
    value, shapes, starts, loc, w = make_problem(F64, seed=6, Q=2, P=1)
    loc[:] = 0.5
    loc[1, 0, 1, 0, 0] = torch.tensor([1.5, 0.5], dtype=F64)  # does not count
    w[0, 0, 0, 2, 0] = float("nan")  # counts: batch 0, query 0, head 0
    w[1, 0, 1, 0, 0] = float("nan")  # does not count
    out = msda(value, shapes, starts, loc, w)
    nan = torch.isnan(out)
    D = value.shape[3]
    assert nan[0, 0, :D].all() and nan.sum() == D
    assert torch.isnan(pytorch_path(value, shapes, starts, loc, w)[1, 0, D : 2 * D]).all()


# ---------------------------------------------------------------------------------------------------------
# 2. gradcheck, opcheck, torch.compile, double backward, inputs untouched
# ---------------------------------------------------------------------------------------------------------
def test_gradcheck():
    value, shapes, starts, loc, w = make_problem(
        F64, seed=7, bs=1, Q=3, heads=2, head_dim=3, levels=((4, 5), (2, 3)), P=2
    )
    assert counts(loc, shapes).any() and (~counts(loc, shapes)).any()
    assert torch.autograd.gradcheck(
        lambda v, xy, a: msda(v, shapes, starts, xy, a),
        (leaf(value), leaf(loc), leaf(w)),
        eps=1e-6,
        atol=1e-8,
    )


@pytest.mark.parametrize("case", ["f64_int64", "f32_int32"])
def test_opcheck(case):
    """Schema (no input mutated), fake kernel, autograd registration and AOT dispatch (dynamic shapes)."""
    dtype = F64 if case == "f64_int64" else F32
    value, shapes, starts, loc, w = make_problem(
        dtype, seed=8, bs=1, Q=3, heads=2, head_dim=4, P=2, edges=True
    )
    if case == "f32_int32":
        shapes, starts = shapes.int(), starts.int()
    torch.library.opcheck(RAW.default, (leaf(value), shapes, starts, leaf(loc), leaf(w)))


@pytest.mark.parametrize("dynamic", [False, True])
def test_torch_compile(dynamic):
    def fn(value, shapes, starts, loc, w):
        return msda(value, shapes, starts, loc, w) * 2.0

    torch._dynamo.reset()
    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True, dynamic=dynamic)
    for Q in (3, 5):
        args = make_problem(F32, seed=9 + Q, Q=Q, edges=True)
        results = []
        for f in (fn, compiled):
            value, loc, w = leaf(args[0]), leaf(args[3]), leaf(args[4])
            out = f(value, args[1], args[2], loc, w)
            results.append((out.detach(), *torch.autograd.grad(out.sum(), (value, loc, w))))
        for a, b in zip(*results, strict=True):
            assert torch.equal(a, b)


def test_double_backward_raises():
    value, shapes, starts, loc, w = make_problem(F64, seed=10)
    value, loc, w = leaf(value), leaf(loc), leaf(w)
    (g,) = torch.autograd.grad(msda(value, shapes, starts, loc, w).sum(), (loc,), create_graph=True)
    with pytest.raises(NotImplementedError, match="not differentiable"):
        g.sum().backward()


def test_inputs_are_not_modified():
    args = make_problem(F32, seed=11, edges=True)
    copies = [a.clone() for a in args]
    value, loc, w = leaf(args[0]), leaf(args[3]), leaf(args[4])
    out = msda(value, args[1], args[2], loc, w)
    out.backward(grad_out_like(args[0], args[3]))
    for before, after in zip(copies, (value, args[1], args[2], loc, w), strict=True):
        assert torch.equal(before, after.detach())


# ---------------------------------------------------------------------------------------------------------
# 3. Determinism, level layouts, dtypes, layouts of value, empty problems
# ---------------------------------------------------------------------------------------------------------
def _all_outputs(args, grad_out):
    return run(msda, *args, grad_out)


def test_bit_identical_across_thread_counts():
    """A problem split into many tasks: every output and gradient has the same bits with 1, 2, 3 and 5 threads."""
    args = make_problem(
        F32, seed=12, bs=2, Q=300, heads=4, head_dim=16, levels=((20, 30), (10, 15), (5, 8)), P=4
    )
    grad_out = grad_out_like(args[0], args[3])
    old = torch.get_num_threads()
    runs = []
    try:
        for threads in (2, 1, 3, 5):
            torch.set_num_threads(threads)
            runs.append(_all_outputs(args, grad_out))
    finally:
        torch.set_num_threads(old)
    for other in runs[1:]:
        for a, b in zip(runs[0], other, strict=True):
            assert torch.equal(a.view(torch.int32), b.view(torch.int32))


@pytest.mark.parametrize("overlap", [False, True])
def test_sparse_and_overlapping_level_layouts(overlap):
    """Levels placed by hand in a larger dim 1: keys no level covers get zero gradient, levels sharing keys get
    the sum of their contributions; equal to the CUDA kernel, and bit-identical across thread counts."""
    gen = torch.Generator().manual_seed(13)
    shapes = torch.tensor([[6, 10], [3, 5], [4, 4]])
    starts = torch.tensor([5, 30, 40]) if overlap else torch.tensor([5, 70, 90])
    value = torch.randn(2, 120, 2, 4, generator=gen, dtype=F64)
    loc = torch.rand(2, 7, 2, 3, 3, 2, generator=gen, dtype=F64) * 1.2 - 0.1
    w = torch.randn(2, 7, 2, 3, 3, generator=gen, dtype=F64)
    args = (value, shapes, starts, loc, w)
    grad_out = grad_out_like(value, loc)
    expected = run(ref.cuda_kernel_msda, *args, grad_out)
    old = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            runs.append(_all_outputs(args, grad_out))
    finally:
        torch.set_num_threads(old)
    for kind, a, e in zip(KINDS, runs[0], expected, strict=True):
        assert_close(kind, a, e)
    used = torch.zeros(120, dtype=torch.bool)
    for (H, W), s in zip(shapes.tolist(), starts.tolist(), strict=True):
        used[s : s + H * W] = True
    assert (runs[0][1][:, ~used] == 0).all() and (runs[0][1][:, used] != 0).any()
    for other in runs[1:]:
        for a, b in zip(runs[0], other, strict=True):
            assert torch.equal(a, b)


@pytest.mark.parametrize("low", [torch.float16, torch.bfloat16])
def test_low_precision_is_computed_in_float32(low):
    value, shapes, starts, loc, w = make_problem(F32, seed=14)
    value_l, loc_l, w_l = leaf(value.to(low)), leaf(loc.to(low)), leaf(w.to(low))
    out = msda(value_l, shapes, starts, loc_l, w_l)
    assert out.dtype == low
    expected = msda(value_l.detach().float(), shapes, starts, loc_l.detach().float(), w_l.detach().float())
    assert torch.equal(out, expected.to(low))
    grads = torch.autograd.grad(out.float().sum(), (value_l, loc_l, w_l))
    assert [g.dtype for g in grads] == [low] * 3
    # float32 locations and weights with a low-precision value (what amp gives): the same
    assert torch.equal(
        msda(value_l.detach(), shapes, starts, loc_l.detach().float(), w_l.detach().float()), out
    )


def test_non_contiguous_inputs_give_the_contiguous_results():
    value, shapes, starts, loc, w = make_problem(F64, seed=15)
    grad_out = grad_out_like(value, loc)
    expected = run(msda, value, shapes, starts, loc, w, grad_out)
    value_nc = value.transpose(2, 3).contiguous().transpose(2, 3)  # heads and channels swapped in memory
    loc_nc = loc.transpose(0, 1).contiguous().transpose(0, 1)
    w_nc = w.flip(-1).contiguous().flip(-1)
    shapes_nc = shapes.t().contiguous().t()
    assert not value_nc.is_contiguous() and not loc_nc.is_contiguous() and not shapes_nc.is_contiguous()
    value_l, loc_l, w_l = value_nc.requires_grad_(), loc_nc.requires_grad_(), w_nc.requires_grad_()
    out = msda(value_l, shapes_nc, starts, loc_l, w_l)
    actual = [out.detach(), *torch.autograd.grad(out, (value_l, loc_l, w_l), grad_out)]
    for a, e in zip(actual, expected, strict=True):
        assert torch.equal(a, e)


@pytest.mark.parametrize("empty", ["queries", "points", "batch", "head_dim"])
def test_empty_problems(empty):
    """No queries / points / batch elements / channels: empty or zero outputs and zero gradients, no error."""
    kw = {"queries": {"Q": 0}, "points": {"P": 0}, "batch": {"bs": 0}, "head_dim": {"head_dim": 0}}[empty]
    value, shapes, starts, loc, w = make_problem(F64, seed=16, **kw)
    grad_out = grad_out_like(value, loc)
    out, g_value, g_loc, g_w = run(msda, value, shapes, starts, loc, w, grad_out)
    bs, Q, heads = loc.shape[:3]
    assert out.shape == (bs, Q, heads * value.shape[3]) and (out == 0).all()
    assert g_value.shape == value.shape and (g_value == 0).all()
    assert g_loc.shape == loc.shape and g_w.shape == w.shape


# ---------------------------------------------------------------------------------------------------------
# 4. The pure-PyTorch path off the CPU
# ---------------------------------------------------------------------------------------------------------
def test_kernel_rule_path_matches_cuda_kernel():
    """What runs off the CPU, on the CPU against the kernel's reference (float64, NaN and edges included;
    locations on a pixel centre are avoided: grid_sample's coordinate may round to the other side there)."""
    args = make_problem(F64, seed=17, edges=False, nan=True, margin=0.5)
    grad_out = grad_out_like(args[0], args[3])
    actual = run(reference.kernel_rule_path, *args, grad_out)
    expected = run(ref.cuda_kernel_msda, *args, grad_out)
    for kind, a, e in zip(KINDS, actual, expected, strict=True):
        assert_close("kernel rule path " + kind, a, e)


def test_non_cpu_device_runs_the_pure_pytorch_path(monkeypatch):
    calls = []

    def record(value, spatial_shapes, level_start_index, sampling_locations, attention_weights):
        calls.append(value.device)
        bs, Q, heads = sampling_locations.shape[:3]
        return value.new_zeros(bs, Q, heads * value.shape[3])

    monkeypatch.setattr(reference, "kernel_rule_path", record)
    args = [t.to("meta") for t in make_problem(F32, seed=18)]
    out = msda(*args)
    assert calls == [torch.device("meta")] and out.device.type == "meta" and out.shape == (2, 5, 12)


def test_top_level_name_is_the_op():
    assert detr3d_ops.multi_scale_deformable_attention is msda


# ---------------------------------------------------------------------------------------------------------
# 5. Bad input: a clear error naming the argument (the public function and the raw op's own checks)
# ---------------------------------------------------------------------------------------------------------
def _bad(index, change):
    def apply(args):
        args = list(args)
        args[index] = change(args) if callable(change) else change
        return args

    return apply


BAD_INPUTS = {
    "value_3d": (_bad(0, lambda a: a[0].flatten(2)), ValueError, "value"),
    "value_int": (_bad(0, lambda a: a[0].long()), TypeError, "value"),
    "value_not_tensor": (_bad(0, "value"), TypeError, "value"),
    "shapes_float": (_bad(1, lambda a: a[1].float()), TypeError, "spatial_shapes"),
    "shapes_1d": (_bad(1, lambda a: a[1].flatten()), ValueError, "spatial_shapes"),
    "shapes_wrong_last_dim": (_bad(1, lambda a: a[1][:, :1]), ValueError, "spatial_shapes"),
    "no_levels": (_bad(1, lambda a: a[1][:0]), ValueError, "spatial_shapes"),
    "starts_float": (_bad(2, lambda a: a[2].double()), TypeError, "level_start_index"),
    "starts_wrong_length": (_bad(2, lambda a: a[2][:2]), ValueError, "level_start_index"),
    "starts_2d": (_bad(2, lambda a: a[2][None]), ValueError, "level_start_index"),
    "locations_5d": (_bad(3, lambda a: a[3][..., 0, :]), ValueError, "sampling_locations"),
    "locations_wrong_batch": (_bad(3, lambda a: a[3][:1]), ValueError, "sampling_locations"),
    "locations_wrong_heads": (_bad(3, lambda a: a[3][:, :, :2]), ValueError, "sampling_locations"),
    "locations_wrong_levels": (_bad(3, lambda a: a[3][:, :, :, :2]), ValueError, "sampling_locations"),
    "locations_3_coords": (
        _bad(3, lambda a: torch.cat([a[3], a[3][..., :1]], -1)),
        ValueError,
        "sampling_locations",
    ),
    "locations_dtype": (_bad(3, lambda a: a[3].float()), TypeError, "sampling_locations"),
    "weights_wrong_points": (_bad(4, lambda a: a[4][..., :1]), ValueError, "attention_weights"),
    "weights_wrong_queries": (_bad(4, lambda a: a[4][:, :2]), ValueError, "attention_weights"),
    "weights_flat": (_bad(4, lambda a: a[4].flatten(3)), ValueError, "attention_weights"),
    "weights_dtype": (_bad(4, lambda a: a[4].float()), TypeError, "attention_weights"),
}

# Values of the integer tensors: checked where they are read (the C++ entry point, and the pure-PyTorch path).
BAD_VALUES = {
    "start_overruns": lambda s, t, K: (s, t + torch.tensor([0, 0, 0, 1])),
    "start_far_beyond": lambda s, t, K: (s, t + 10 * K),
    "start_negative": lambda s, t, K: (s, t - 1),
    # start + H * W passes 2^63: wraps to a negative number in int64 arithmetic, which would pass a check
    "start_near_int64_max": lambda s, t, K: (s, t + torch.tensor([2**63 - 2, 0, 0, 0])),
    "shape_too_large": lambda s, t, K: (s * torch.tensor([1, 2]), t),
    "empty_level": lambda s, t, K: (s * torch.tensor([[1, 1], [0, 1], [1, 1], [1, 1]]), t),
    "shape_negative": lambda s, t, K: (-s, t),
    # H * W = 2^64 and 2^32: both wrap to 0 (in int64 and int32 arithmetic), which would pass a check against K
    "shape_overflowing_int64": lambda s, t, K: (torch.full_like(s, 2**32), t),
    "shape_overflowing_int32": lambda s, t, K: (
        torch.tensor([[65536, 65536]] + s[1:].tolist(), dtype=torch.int32),
        t.int(),
    ),
}


def _args(dtype=F64, seed=20):
    return make_problem(dtype, seed)


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_names_the_argument(case):
    change, error, name = BAD_INPUTS[case]
    with pytest.raises(error, match=name):
        msda(*change(_args()))


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_raw_op_checks_its_arguments(case):
    change, error, name = BAD_INPUTS[case]
    if case == "value_not_tensor":
        pytest.skip("the dispatcher itself refuses a non-tensor")
    with pytest.raises(error, match=name):
        RAW(*change(_args()))


@pytest.mark.parametrize("case", sorted(BAD_VALUES))
@pytest.mark.parametrize("entry", ["public", "raw_forward", "raw_backward", "torch_path"])
def test_bad_index_values_name_the_argument(case, entry):
    value, shapes, starts, loc, w = _args()
    K = value.shape[1]
    shapes, starts = BAD_VALUES[case](shapes, starts, K)
    name = "level_start_index" if case.startswith("start") else "spatial_shapes|level_start_index"
    with pytest.raises(ValueError, match=name):
        if entry == "public":
            msda(value, shapes, starts, loc, w)
        elif entry == "raw_forward":
            RAW(value, shapes, starts, loc, w)
        elif entry == "raw_backward":
            RAW_BACKWARD(value.new_zeros(2, 5, 12), value, shapes, starts, loc, w, [True, True, True])
        else:
            reference.kernel_rule_path(value, shapes, starts, loc, w)


def test_raw_backward_checks_grad_out():
    args = _args()
    with pytest.raises(ValueError, match="grad_out"):
        RAW_BACKWARD(torch.zeros(2, 5, 11, dtype=F64), *args, [True, True, True])
    with pytest.raises(TypeError, match="grad_out"):
        RAW_BACKWARD(torch.zeros(2, 5, 12, dtype=F32), *args, [True, True, True])


def test_integer_tensors_on_another_device_are_named():
    value, shapes, starts, loc, w = _args()
    with pytest.raises(ValueError, match="level_start_index"):
        msda(value, shapes, starts.to("meta"), loc, w)
