"""Both ops at the limits of int64 and of memory (issue #27, items 1 and 3).

deformable_aggregation:
* The maps' bounds check: `start + H * W <= F` decided in overflow-checked arithmetic, at H * W just below, at
  and above 2^63 and start + H * W likewise, through the public function, both raw ops and the pure-PyTorch
  path. mc_ms_feat has B = 0 (nothing allocated, dim 1 as large as int64 allows), so only the check runs. The
  issue's out-of-bounds read (B = 1, H = W = 3,037,000,500: H * W wrapped negative) runs in a subprocess on 12 GB
  of untouched virtual memory, so that a build that reads out of bounds fails the test instead of killing it.
* The backward's memory: the plan of the feature gradient grows with the taps, not with the maps' declared rows
  (overlapping maps may declare dim 1 many times over), and B = 0 / C = 0 with a 2^40-row map returns at once.
  These run in subprocesses (peak RSS of a fresh process; an address-space limit, so that a build that
  allocates per declared row fails fast instead of swamping the machine).

multi_scale_deformable_attention shares the plan (csrc/flat_map_scatter.h): the same two properties on levels that
overlap value's keys many times over, against the CUDA kernel written from mmcv's source.

feature_sampling: sizes that only a dimension of size 0 lets a tensor declare (2^40 cameras with B = 0, or
2^40 x 2^20 planes with N = Q = 0) allocate nothing and loop over nothing.

Expected values are written from the check's definition (Python integers) and, for gradients, from Sparse4D's
CUDA kernel (tests/sparse4d_reference.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import msda_reference  # tests/ is on sys.path
import pytest
import sparse4d_reference as s4d
import torch

import detr3d_ops
from detr3d_ops import aggregation_torch, deformable_aggregation

RAW = torch.ops.detr3d_ops.deformable_aggregation
RAW_BACKWARD = torch.ops.detr3d_ops.deformable_aggregation_backward
INT64_MAX = 2**63 - 1
REPO = Path(__file__).resolve().parents[2]

# name: (H, W, start, F). F is mc_ms_feat's dim 1 (B = 0: nothing allocated); H, W <= F throughout, so that a
# check bounding H and W by F before multiplying them lets each case reach the multiplication.
EDGES = {
    # H * W = 2^63 - 1 (7 * 1317624576693539401): the largest product; fits exactly from row 0
    "hw_just_below_2_63": (7, INT64_MAX // 7, 0, INT64_MAX),
    # H * W = 2^63 (wraps to -2^63 in int64)
    "hw_at_2_63": (2**32, 2**31, 0, 2**62),
    # H * W = 3037000500^2 = 2^63 + 145224192 (wraps negative): the map
    "hw_above_2_63": (3037000500, 3037000500, 0, 2**62),
    # H * W = 2^64 + 2^32 (wraps to 2^32, a small positive row count)
    "hw_wraps_small": (2**32 + 1, 2**32, 0, 2**62),
    # start + H * W = 2^63 - 1: ends exactly at the last row
    "end_just_below_2_63": (1, 1, INT64_MAX - 1, INT64_MAX),
    # start + H * W = 2^63 (the sum wraps)
    "end_at_2_63": (1, 1, INT64_MAX, INT64_MAX),
    "end_at_2_63_from_product": (7, INT64_MAX // 7, 1, INT64_MAX),
    # start + H * W = 2^63 + 1 with H * W = 2^62 (only the sum passes int64)
    "end_above_2_63": (2**31, 2**31, 2**62 + 1, INT64_MAX),
    # start + H * W = 2^62 + 2^63 with H * W = 2^63 wrapping (the product too)
    "end_above_2_63_product_wraps": (2**32, 2**31, 2**62, INT64_MAX),
}


def _inside(H: int, W: int, start: int, F: int) -> bool:
    """The check's definition, in Python integers: rows [start, start + H * W) inside [0, F)."""
    return start >= 0 and start + H * W <= F


def _edge_args(H: int, W: int, start: int, F: int):
    feat = torch.empty(0, F, 1)
    shapes = torch.tensor([[[H, W]]])
    starts = torch.tensor([[start]])
    loc = torch.empty(0, 1, 1, 1, 2)
    w = torch.empty(0, 1, 1, 1, 1, 1)
    return feat, shapes, starts, loc, w


ENTRIES = {
    "public": lambda args: deformable_aggregation(*args),
    "raw_forward": lambda args: RAW(*args),
    # (no feature gradient: a build that accepts a wrapped map would plan it per declared row, 2^32+ of them;
    # test_backward_with_empty_gradient_and_huge_map covers that path in a subprocess)
    "raw_backward": lambda args: RAW_BACKWARD(args[0].new_empty(0, 1, 1), *args, [False, True, True]),
    "torch_path": lambda args: aggregation_torch.deformable_aggregation(*args),
}


def test_edges_cover_both_answers():
    """The premise: the cases straddle the bound, and the rejected ones include products and sums that wrap."""
    answers = {name: _inside(*case) for name, case in EDGES.items()}
    assert answers["hw_just_below_2_63"] and answers["end_just_below_2_63"]
    assert sum(answers.values()) == 2
    for H, W, start, F in EDGES.values():
        assert H <= F and W <= F and 0 <= start <= F


@pytest.mark.parametrize("entry", sorted(ENTRIES))
@pytest.mark.parametrize("case", sorted(EDGES))
def test_map_bounds_at_the_int64_edges(case, entry):
    H, W, start, F = EDGES[case]
    args = _edge_args(H, W, start, F)
    call = ENTRIES[entry]
    if _inside(H, W, start, F):
        result = call(args)
        if entry == "raw_backward":
            assert [tuple(g.shape) for g in result] == [(0,), (0, 1, 1, 1, 2), (0, 1, 1, 1, 1, 1)]
        else:
            assert result.shape == (0, 1, 1)
    else:
        with pytest.raises(
            ValueError, match=r"scale_start_index\[0, 0\] = .* must lie inside mc_ms_feat's dim 1"
        ):
            call(args)


def _under_asan() -> bool:
    """Whether this process runs with AddressSanitizer preloaded (.ci/sanitize): its shadow memory needs far more
    address space than any limit here, and its allocator's quarantine keeps freed memory resident."""
    return "libasan" in os.environ.get("LD_PRELOAD", "")


def _run_isolated(
    code: str, address_space: int | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    """Runs `code` in a fresh interpreter with this one's environment (and, when given, an address-space limit
    in bytes; not under AddressSanitizer), returning the finished process (a crash shows as a negative return
    code)."""
    prologue = ""
    if address_space is not None and not _under_asan():
        prologue = (
            f"import resource; resource.setrlimit(resource.RLIMIT_AS, ({address_space}, {address_space}))\n"
        )
    env = dict(os.environ)
    tests = [str(REPO / "tests"), str(REPO / "tests" / "ops")]
    env["PYTHONPATH"] = os.pathsep.join([*tests, *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run(
        [sys.executable, "-c", prologue + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=os.getcwd(),
    )


def _assert_ok(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, f"return code {proc.returncode}\n{proc.stdout}\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.mark.slow
def test_wrapped_map_is_refused_before_any_read():
    """The issue's crash: B = 1, F = 3037000500 rows of one channel (12 GB, mapped but never touched) and an
    (F, F) map. H * W wraps negative in int64; read as a map, its rows would lie far beyond the tensor."""
    proc = _run_isolated(
        """
        import mmap, torch
        from detr3d_ops import deformable_aggregation
        F = 3037000500
        try:
            buffer = mmap.mmap(-1, F * 4, flags=mmap.MAP_PRIVATE)
        except (OSError, OverflowError, ValueError) as err:
            print("SKIP", err)
            raise SystemExit(0)
        mc = torch.frombuffer(buffer, dtype=torch.float32, count=F).view(1, F, 1)
        args = (mc, torch.tensor([[[F, F]]]), torch.tensor([[0]]), torch.full((1, 1, 1, 1, 2), 0.5),
                torch.ones(1, 1, 1, 1, 1, 1))
        for name, call in [
            ("public", lambda: deformable_aggregation(*args)),
            ("raw_forward", lambda: torch.ops.detr3d_ops.deformable_aggregation(*args)),
            ("raw_backward", lambda: torch.ops.detr3d_ops.deformable_aggregation_backward(
                torch.ones(1, 1, 1), *args, [True, True, True])),
        ]:
            try:
                call()
                print(name, "accepted")
            except ValueError as err:
                print(name, "ValueError", str(err).splitlines()[0])
        """
    )
    out = _assert_ok(proc)
    if out.startswith("SKIP"):
        pytest.skip(f"cannot map 12 GB lazily: {out}")
    lines = out.splitlines()
    assert [line.split()[:2] for line in lines] == [
        ["public", "ValueError"],
        ["raw_forward", "ValueError"],
        ["raw_backward", "ValueError"],
    ], out
    assert all("spatial_shape[0, 0] = (3037000500, 3037000500)" in line for line in lines)


# ---------------------------------------------------------------------------------------------------------
# The backward's memory
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_backward_memory_grows_with_taps_not_declared_rows():
    """The issue's example: 4 MB of features (F = 1e6, C = 1), 6 cameras x 4 levels of (1e6, 1) maps that all
    overlap dim 1, 10 anchors of 13 points. The feature gradient (4 MB) and a plan for the rows the taps touch
    fit in well under 32 MB of peak RSS growth; a plan per declared row (24e6 rows) took about 1 GB."""
    if _under_asan():
        pytest.skip("peak RSS under AddressSanitizer's allocator is not the op's")
    proc = _run_isolated(
        """
        import resource, torch
        from detr3d_ops import deformable_aggregation

        def problem(F, A):
            gen = torch.Generator().manual_seed(0)
            feat = torch.randn(1, F, 1, generator=gen).requires_grad_()
            shapes = torch.tensor([[[F, 1]] * 4] * 6)
            loc = torch.rand(1, A, 13, 6, 2, generator=gen)
            w = torch.randn(1, A, 13, 6, 4, 1, generator=gen)
            return feat, shapes, torch.zeros(6, 4, dtype=torch.int64), loc, w

        small = problem(100, 2)  # first calls (lazy imports, autograd machinery) outside the measurement
        torch.autograd.grad(deformable_aggregation(*small).sum(), small[0])
        args = problem(10**6, 10)
        out = deformable_aggregation(*args)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        (grad,) = torch.autograd.grad(out.sum(), args[0])
        growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
        y = args[3][..., 1].flatten() * 10**6 - 0.5  # every map reads row y0 = floor(y) and y0 + 1
        touched = set(y.floor().long().tolist()) | set((y.floor().long() + 1).tolist())
        written = set((grad[0, :, 0] != 0).nonzero().flatten().tolist())
        print("growth_kb", growth, "written_outside_touched", len(written - touched), "written", len(written))
        """,
        timeout=300,
    )
    out = _assert_ok(proc).split()
    growth_kb, outside, written = int(out[1]), int(out[3]), int(out[5])
    assert outside == 0 and written > 0
    assert growth_kb < 32 * 1024, f"peak RSS grew by {growth_kb / 1024:.0f} MB during the backward"


def _sparse_long_maps(dtype):
    """Few taps on long maps: gaps between touched rows far longer than a zero-only task (2^16 elements),
    maps overlapping each other, rows no map covers before, between and after them."""
    gen = torch.Generator().manual_seed(5)
    F_rows, C = 160_000, 2
    shapes = torch.tensor([[[70_000, 1], [50, 1000]], [[1000, 100], [7, 3]]])
    starts = torch.tensor([[10, 90_000], [40, 159_000]])  # camera 1's level 0 overlaps camera 0's level 0
    feat = torch.randn(2, F_rows, C, generator=gen, dtype=torch.float64).to(dtype)
    loc = torch.rand(2, 5, 3, 2, 2, generator=gen, dtype=torch.float64).to(dtype)
    w = torch.randn(2, 5, 3, 2, 2, 2, generator=gen, dtype=torch.float64).to(dtype)
    return feat, shapes, starts, loc, w


def _assert_sparse_plan_matches_reference(op, reference, inputs, grad_out, dtype):
    """op(*inputs) against reference(*inputs) (the CUDA kernel written out): the output and every gradient
    (inputs 0, 3, 4 are differentiable), untouched rows of the map gradient zero, and the bits the same with
    1, 2 and 3 threads."""
    maps, shapes, starts, loc, w = inputs
    leaves = [t.clone().requires_grad_() for t in (maps, loc, w)]
    ref = reference(leaves[0], shapes, starts, leaves[1], leaves[2])
    expected = [ref.detach(), *torch.autograd.grad(ref, leaves, grad_out)]
    old = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            leaves = [t.clone().requires_grad_() for t in (maps, loc, w)]
            out = op(leaves[0], shapes, starts, leaves[1], leaves[2])
            runs.append([out.detach(), *torch.autograd.grad(out, leaves, grad_out)])
    finally:
        torch.set_num_threads(old)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for got, want in zip(runs[0], expected, strict=True):
        torch.testing.assert_close(got, want, rtol=tol, atol=tol * max(want.abs().max().item(), 1.0))
    assert (runs[0][1] == 0).float().mean() > 0.99 and (runs[0][1] != 0).any()
    for other in runs[1:]:
        for a, b in zip(runs[0], other, strict=True):
            assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sparse_taps_on_long_maps_match_the_cuda_kernel(dtype):
    """The plan of only touched rows plus zero-only tasks (deformable aggregation's feature gradient)."""
    grad_out = torch.randn(2, 5, 2, generator=torch.Generator().manual_seed(6), dtype=torch.float64).to(dtype)
    _assert_sparse_plan_matches_reference(
        deformable_aggregation, s4d.cuda_kernel_aggregation, _sparse_long_maps(dtype), grad_out, dtype
    )


def _sparse_overlapping_levels(dtype):
    """Few samples on long levels that overlap each other and leave keys no level covers, with gaps between
    touched rows far longer than a zero-only task."""
    gen = torch.Generator().manual_seed(7)
    keys, heads, head_dim = 150_000, 2, 3
    shapes = torch.tensor([[60_000, 1], [50, 1000], [1000, 100], [7, 3]])
    starts = torch.tensor([10, 90_000, 40, 149_000])  # level 2 overlaps level 0
    value = torch.randn(2, keys, heads, head_dim, generator=gen, dtype=torch.float64).to(dtype)
    loc = torch.rand(2, 5, heads, 4, 2, 2, generator=gen, dtype=torch.float64).to(dtype)
    w = torch.randn(2, 5, heads, 4, 2, generator=gen, dtype=torch.float64).to(dtype)
    return value, shapes, starts, loc, w


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_msda_sparse_samples_on_overlapping_levels_match_the_cuda_kernel(dtype):
    """The same plan for MSDA's value gradient."""
    grad_out = torch.randn(2, 5, 6, generator=torch.Generator().manual_seed(8), dtype=torch.float64).to(dtype)
    _assert_sparse_plan_matches_reference(
        detr3d_ops.multi_scale_deformable_attention,
        msda_reference.cuda_kernel_msda,
        _sparse_overlapping_levels(dtype),
        grad_out,
        dtype,
    )


@pytest.mark.slow
def test_msda_backward_memory_grows_with_samples_not_declared_rows():
    """4 MB of value (1e6 keys, 1 head, 1 channel) under 16 levels of (1e6, 1) that all overlap it, 10 queries of
    4 points: the value gradient (4 MB) and a plan for the rows the samples touch fit in well under 32 MB of
    peak RSS growth; a plan per declared image row (16e6 rows, 16 bytes each) needs about 256 MB."""
    if _under_asan():
        pytest.skip("peak RSS under AddressSanitizer's allocator is not the op's")
    proc = _run_isolated(
        """
        import resource, torch
        from detr3d_ops import multi_scale_deformable_attention

        def problem(K, Q):
            gen = torch.Generator().manual_seed(0)
            value = torch.randn(1, K, 1, 1, generator=gen).requires_grad_()
            shapes = torch.tensor([[K, 1]] * 16)
            loc = torch.rand(1, Q, 1, 16, 4, 2, generator=gen)
            w = torch.randn(1, Q, 1, 16, 4, generator=gen)
            return value, shapes, torch.zeros(16, dtype=torch.int64), loc, w

        small = problem(100, 2)  # first calls (lazy imports, autograd machinery) outside the measurement
        torch.autograd.grad(multi_scale_deformable_attention(*small).sum(), small[0])
        args = problem(10**6, 10)
        out = multi_scale_deformable_attention(*args)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        (grad,) = torch.autograd.grad(out.sum(), args[0])
        growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
        print("growth_kb", growth, "written", int((grad != 0).sum()))
        """,
        timeout=300,
    )
    out = _assert_ok(proc).split()
    growth_kb, written = int(out[1]), int(out[3])
    assert 0 < written <= 10 * 16 * 4 * 2
    assert growth_kb < 32 * 1024, f"peak RSS grew by {growth_kb / 1024:.0f} MB during the backward"


@pytest.mark.slow
@pytest.mark.parametrize("empty", ["B", "C"])
def test_backward_with_empty_gradient_and_huge_map(empty):
    """B = 0 or C = 0 and a (2^40, 1) map: the feature gradient holds nothing, so the backward allocates nothing
    per row (under a 6 GiB address-space limit; a plan per declared row would need 24 TiB)."""
    B, C = (0, 1) if empty == "B" else (1, 0)
    proc = _run_isolated(
        f"""
        import torch
        B, C, F = {B}, {C}, 2**40
        feat = torch.empty(B, F, C)
        args = (feat, torch.tensor([[[F, 1]]]), torch.tensor([[0]]), torch.full((B, 3, 2, 1, 2), 0.5),
                torch.ones(B, 3, 2, 1, 1, 1))
        import detr3d_ops
        grads = torch.ops.detr3d_ops.deformable_aggregation_backward(
            torch.ones(B, 3, C), *args, [True, True, True])
        print([tuple(g.shape) for g in grads])
        print(bool((grads[1] == 0).all()), bool((grads[2] == 0).all()))
        """,
        address_space=6 << 30,
        timeout=120,
    )
    out = _assert_ok(proc).splitlines()
    assert out[0] == str([(B, 2**40, C), (B, 3, 2, 1, 2), (B, 3, 2, 1, 1, 1)])
    assert out[1] == "True True"  # C = 0: nothing is sampled, so no location or weight moves the output


# ---------------------------------------------------------------------------------------------------------
# feature_sampling: declared sizes behind a dimension of size 0
# ---------------------------------------------------------------------------------------------------------
def _sampling_calls(B, N, C, H, W, Q, P):
    """Every entry of feature_sampling on empty tensors of these sizes (weights (B, Q, N, P, 1))."""
    f = torch.empty(B, N, C, H, W)
    pts, l2i, w, go = (
        torch.empty(B, Q, P, 3),
        torch.empty(B, N, 4, 4),
        torch.empty(B, Q, N, P, 1),
        torch.empty(B, Q, C),
    )
    op = torch.ops.detr3d_ops
    scalars = (8.0, 8.0, None, w, 1e-5)
    return {
        "public": lambda: detr3d_ops.feature_sampling([f], pts, l2i, (8.0, 8.0), weights=w),
        "raw_forward": lambda: op.feature_sampling([f], pts, l2i, *scalars),
        "raw_backward": lambda: op.feature_sampling_backward(go, [f], pts, l2i, *scalars, [True] * 4),
        "accumulate": lambda: op.feature_sampling_accumulate_grad(
            [torch.empty_like(f)], go, [f], pts, l2i, *scalars
        ),
    }


def test_sampling_with_no_batch_and_huge_camera_count():
    """B = 0 with N = 2^40 + 1 cameras: nothing to project, so no per-camera working memory (48 TiB)."""
    B, N = 0, 2**40 + 1
    calls = _sampling_calls(B, N, 1, 1, 1, 1, 1)
    out, mask = calls["public"]()
    assert out.shape == (0, 1, 1) and mask.shape == (0, 1, N, 1)
    out, mask = calls["raw_forward"]()
    assert out.shape == (0, 1, 1) and mask.shape == (0, 1, N, 1)
    feats, points, matrices, weights = calls["raw_backward"]()
    assert [tuple(t.shape) for t in (*feats, points, matrices, weights)] == [
        (0, N, 1, 1, 1),
        (0, 1, 1, 3),
        (0, N, 4, 4),
        (0, 1, N, 1, 1),
    ]
    calls["accumulate"]()


@pytest.mark.slow
def test_sampling_with_no_query_or_camera_and_huge_planes():
    """N = Q = 0 with B = 2^40 + 1 and C = 2^20 (planes layout): B * C planes declared, none held. Run in a
    subprocess with a timeout: a kernel that walks the declared planes (2^56 tasks) never returns."""
    proc = _run_isolated(
        """
        import torch, detr3d_ops
        import test_size_limits as t
        for name, call in t._sampling_calls(2**40 + 1, 0, 2**20, 2, 1, 0, 1).items():
            result = call()
            print(name, "ok")
        """,
        timeout=120,
    )
    assert _assert_ok(proc).split() == [
        "public",
        "ok",
        "raw_forward",
        "ok",
        "raw_backward",
        "ok",
        "accumulate",
        "ok",
    ]
