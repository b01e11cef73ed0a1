"""Property tests (hypothesis) of detr3d_ops.feature_sampling against the grid_sample reference chain.

Random shapes (B, Q = 0, 1x1 maps, C not a multiple of the vector width, ...), random and degenerate rigs
(points exactly at depth == eps, exactly on the image border, at +-1e30 / 1e37, NaN / inf in points and
matrices), every feature layout, non-contiguous points / matrices / weights, float32 and float64: forward,
mask and all gradients must agree with ``detr3d_ops.reference`` (tolerances of tests/ops/test_ops.py) and, in
float64, with the scalar oracle ``op_problems.numpy_sampling``; nothing may crash.

The example count comes from the hypothesis profile (tests/conftest.py): "ci" by default,
``--hypothesis-profile=long`` for thousands of examples.
"""

from __future__ import annotations

import math

import numpy as np
import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch
from hypothesis import given, note
from hypothesis import strategies as st
from test_ops import assert_forward_close, assert_grads_close, grad_names

from detr3d_ops import feature_sampling, reference

F32, F64 = torch.float32, torch.float64
NAN, INF = math.nan, math.inf
IMAGE_HW = (20, 36)
DYADIC_EPS = (0.25, 2.0**-10)
pytestmark = (
    pytest.mark.slow
)  # hundreds of examples per property: .ci/run runs them after the README's command


# ---------------------------------------------------------------------------------------------------------
# Strategies
# ---------------------------------------------------------------------------------------------------------
def _exact_rig(draw, N: int) -> torch.Tensor:
    """(N, 4, 4) cameras u = (s x + ox) / z, v = (s y + oy) / z, depth z: exact in float32 for dyadic points."""
    mats = []
    for _ in range(N):
        s = draw(st.sampled_from([1.0, 2.0, 0.5]))
        ox, oy = draw(st.integers(-3, 3)), draw(st.integers(-3, 3))
        mats.append(torch.tensor([[s, 0, 0, ox], [0, s, 0, oy], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=F64))
    return torch.stack(mats)


def _exact_point(draw, mats: torch.Tensor, eps: float) -> list[float]:
    """A metric point whose projection through a random camera is exactly a border / eps case."""
    H, W = IMAGE_HW
    t = 2.0**-8
    n = draw(st.integers(0, mats.shape[0] - 1))
    u = draw(st.sampled_from([0.0, W, W / 2, t, W - t, -t, W + t, 0.5, 7.25]))
    v = draw(st.sampled_from([0.0, H, H / 2, t, H - t, -t, H + t, 0.5, 3.75]))
    z = draw(st.sampled_from([eps, 2 * eps, eps + eps * 2.0**-6, eps - eps * 2.0**-6, 0.0, -1.0, 1.0, 4.0]))
    m = mats[n]
    s, ox, oy = float(m[0, 0]), float(m[0, 3]), float(m[1, 3])
    return [(u * z - ox) / s, (v * z - oy) / s, z]


SPECIAL_POINTS = {
    "nan": lambda draw: [draw(st.sampled_from([NAN, 0.5])), NAN, draw(st.sampled_from([NAN, 1.0]))],
    "inf": lambda draw: [draw(st.sampled_from([INF, -INF])), 0.0, 1.0],
    "huge": lambda draw: [draw(st.sampled_from([1e30, -1e30, 0.0])) for _ in range(3)],
    "huge_z": lambda draw: [0.0, 0.0, draw(st.sampled_from([1e30, -1e30, 1e37, -1e37]))],
    "huge_37": lambda draw: [draw(st.sampled_from([1e37, -1e37])) for _ in range(3)],
}


@st.composite
def problems(draw, *, dtypes=(F32, F64), allow_empty=True):
    dtype = draw(st.sampled_from(dtypes))
    B = draw(st.integers(0 if allow_empty else 1, 2))
    Q = draw(st.integers(0 if allow_empty else 1, 6))
    P = draw(st.sampled_from([None, 1, 2, 3]))
    N = draw(st.integers(1, 3))
    C = draw(st.sampled_from([1, 2, 3, 4, 8, 17, 20]))
    L = draw(st.integers(1, 3))
    side = st.one_of(st.just(1), st.integers(1, 9))
    shapes = [(draw(side), draw(side)) for _ in range(L)]
    weights = draw(st.sampled_from(["none", "5d", "6d"]))
    G = draw(st.sampled_from([g for g in range(1, C + 1) if C % g == 0]))
    rig = draw(st.sampled_from(["random", "exact"]))
    normalised = rig == "random" and draw(st.booleans())
    seed = draw(st.integers(0, 2**16))
    problem = op.random_rig_problem(
        seed=seed,
        n_cams=N,
        image_hw=IMAGE_HW,
        shapes=shapes,
        B=max(B, 1),
        Q=max(Q, 1),
        P=P,
        C=C,
        weights=weights,
        G=G,
        visible=0.7,
        dtype=F64,
    )
    points = problem.reference_points.clone()  # float64, metric
    mats = problem.lidar2img.clone()
    eps = 1e-5
    if rig == "exact":
        eps = draw(st.sampled_from(DYADIC_EPS))
        mats = _exact_rig(draw, N).expand(mats.shape[0], N, 4, 4).clone()
        flat = points.view(points.shape[0], -1, 3)
        for b in range(flat.shape[0]):
            for k in range(flat.shape[1]):
                flat[b, k] = torch.tensor(_exact_point(draw, mats[b], eps), dtype=F64)
    # Degenerate points: NaN / inf / huge components at random (b, q, p).
    flat = points.view(points.shape[0], -1, 3)
    for kind in draw(st.lists(st.sampled_from(sorted(SPECIAL_POINTS)), max_size=4)):
        b = draw(st.integers(0, flat.shape[0] - 1))
        k = draw(st.integers(0, flat.shape[1] - 1))
        flat[b, k] = torch.tensor(SPECIAL_POINTS[kind](draw), dtype=F64)
    if rig == "random" and draw(st.booleans()):
        b, k = draw(st.integers(0, flat.shape[0] - 1)), draw(st.integers(0, flat.shape[1] - 1))
        axis = mats[b, 0, 2, :3] / mats[b, 0, 2, :3].norm()
        flat[b, k] = draw(st.sampled_from([1e30, -1e30, 1e6])) * axis
    # Non-finite matrix entries (rows 0-2 invalidate the camera, row 3 is unused).
    bad = st.tuples(st.integers(0, 3), st.integers(0, 3), st.sampled_from([NAN, INF, -INF]))
    for r, c, value in draw(st.lists(bad, max_size=2)):
        b, n = draw(st.integers(0, mats.shape[0] - 1)), draw(st.integers(0, N - 1))
        mats[b, n, r, c] = value
    pc_range = None
    if normalised:
        pc_range = (-20.0, -20.0, -3.0, 20.0, 20.0, 3.0)
        with np.errstate(all="ignore"):
            points = op.normalise(points, pc_range)
    problem = problem.replace(reference_points=points, lidar2img=mats, pc_range=pc_range, eps=eps)
    if B == 0 or Q == 0:  # cut to the empty size after building (the builders need B, Q >= 1)
        problem = problem.replace(
            feats=[f[:B] for f in problem.feats],
            reference_points=problem.reference_points[:B, :Q],
            lidar2img=problem.lidar2img[:B],
            weights=None if problem.weights is None else problem.weights[:B, :Q],
        )
    return problem.to(dtype)


def _interleaved(t: torch.Tensor) -> torch.Tensor:
    """Same values, every other element of a NaN-filled buffer along the last axis (not dense)."""
    return torch.stack([t, torch.full_like(t, NAN)], -1)[..., 0]


def _reversed_order(t: torch.Tensor) -> torch.Tensor:
    """Same values, dense but with the axes' memory order reversed (not contiguous)."""
    dims = list(range(t.dim()))[::-1]
    inverse = list(np.argsort(dims))
    return t.permute(dims).contiguous().permute(inverse)


VIEWS = {"contiguous": lambda t: t, "interleaved": _interleaved, "reversed": _reversed_order}


def evaluate(fn, problem: op.Problem, layout: str, view: str, grad_seed: int):
    """(out, mask, grads wrt every tensor input) with feats in ``layout`` and the other tensors in ``view``."""
    leaves = problem.leaves()
    p = op.relayout(leaves, layout)
    to_view = VIEWS[view]
    p = p.replace(
        reference_points=to_view(p.reference_points),
        lidar2img=to_view(p.lidar2img),
        weights=None if p.weights is None else to_view(p.weights),
    )
    out, mask = fn(**p.kwargs())
    gen = torch.Generator().manual_seed(grad_seed)
    grad_out = torch.randn(out.shape, generator=gen, dtype=F64).to(out.dtype)
    grads = torch.autograd.grad(out, leaves.tensors(), grad_out, allow_unused=True)
    return out.detach(), mask, list(grads)


def _describe(problem: op.Problem) -> str:
    f = problem.feats[0]
    return (
        f"dtype={f.dtype} B,N,C={tuple(f.shape[:3])} shapes={[tuple(x.shape[3:]) for x in problem.feats]} "
        f"points={tuple(problem.reference_points.shape)} weights="
        f"{None if problem.weights is None else tuple(problem.weights.shape)} eps={problem.eps} "
        f"pc_range={problem.pc_range}\npoints={problem.reference_points.tolist()}\n"
        f"lidar2img={problem.lidar2img.tolist()}"
    )


# ---------------------------------------------------------------------------------------------------------
# Properties
# ---------------------------------------------------------------------------------------------------------
@given(
    problem=problems(),
    layout=st.sampled_from(op.ALL_LAYOUTS),
    view=st.sampled_from(sorted(VIEWS)),
    grad_seed=st.integers(0, 1000),
)
def test_fused_matches_reference(problem, layout, view, grad_seed):
    """Forward, mask and every gradient agree with the reference; outputs and gradients stay finite."""
    note(_describe(problem))
    dtype = problem.feats[0].dtype
    got = evaluate(feature_sampling, problem, layout, view, grad_seed)
    ref = evaluate(reference.feature_sampling, problem, layout, view, grad_seed)
    assert_forward_close(got[:2], ref[:2], dtype)
    assert torch.isfinite(got[0]).all()
    assert_grads_close(got[2], ref[2], grad_names(problem), dtype)  # also: every gradient finite
    if dtype == F64:  # the scalar oracle shares no code with either implementation
        out, mask = op.numpy_sampling(problem)
        np.testing.assert_array_equal(got[1].numpy(), mask)
        np.testing.assert_allclose(got[0].numpy(), out, rtol=1e-10, atol=1e-10)


@given(
    problem=problems(allow_empty=False),
    layout=st.sampled_from(["nchw", "channels_last", "mixed"]),
    poison=st.lists(
        st.tuples(st.integers(0, 10**6), st.sampled_from([NAN, INF, -INF])), min_size=1, max_size=3
    ),
)
def test_non_finite_features_propagate_like_the_reference(problem, layout, poison):
    """NaN / inf feature values are data, not errors: they reach exactly the outputs the reference's do."""
    note(_describe(problem))
    feats = [f.clone() for f in problem.feats]
    for where, value in poison:
        level = feats[where % len(feats)]
        level.view(-1)[where % level.numel()] = value
    problem = problem.replace(feats=feats)
    dtype = feats[0].dtype
    p = op.relayout(problem.leaves(), layout)
    out, mask = feature_sampling(**p.kwargs())
    ref_out, ref_mask = reference.feature_sampling(**p.kwargs())
    assert torch.equal(mask, ref_mask)
    assert torch.equal(torch.isnan(out), torch.isnan(ref_out))
    torch.testing.assert_close(out, ref_out, equal_nan=True, **_tol(dtype))
    # The gradient wrt the features does not depend on their values: still finite and equal.
    g = torch.autograd.grad(out.sum(), p.feats)
    ref_g = torch.autograd.grad(ref_out.sum(), p.feats)
    for a, e in zip(g, ref_g, strict=True):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, e, **_tol(dtype))


def _tol(dtype: torch.dtype) -> dict:
    return {"atol": 1e-5, "rtol": 1e-5} if dtype == F32 else {"atol": 1e-10, "rtol": 1e-10}


@given(problem=problems(), subset=st.lists(st.booleans(), min_size=4, max_size=4))
def test_raw_backward_any_requested_subset(problem, subset):
    """The raw backward op for any output_mask returns the requested gradients, equal to the full ones."""
    note(_describe(problem))
    args = problem.raw_args()
    out, _ = torch.ops.detr3d_ops.feature_sampling(*args)
    grad_out = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=F64).to(out.dtype)
    full = torch.ops.detr3d_ops.feature_sampling_backward(grad_out, *args, [True] * 4)
    part = torch.ops.detr3d_ops.feature_sampling_backward(grad_out, *args, subset)
    assert len(part[0]) == (len(args[0]) if subset[0] else 0)
    for a, e in zip(part[0], full[0], strict=False):
        assert torch.equal(a, e)
    has_weights = args[6] is not None
    for wanted, a, e in ((subset[1], part[1], full[1]), (subset[2], part[2], full[2])):
        assert torch.equal(a, e) if wanted else a.numel() == 0
    if subset[3] and has_weights:
        assert torch.equal(part[3], full[3])
    else:
        assert part[3].numel() == 0
