"""Tests of the fused detr3d_ops.feature_sampling operator against the grid_sample reference chain.

Forward, mask and gradients are compared with ``detr3d_ops.reference`` (and, for small float64 problems, with
an independent scalar oracle in ``op_problems.numpy_sampling``) on the nuScenes rig, random rigs, hand-made
border cases and non-finite inputs, in every feature layout; plus gradcheck, opcheck, torch.compile,
argument validation and the non-CPU fallback. Bitwise determinism across runs and thread counts is
tests/ops/test_determinism.py.

Run with ``-s`` to see the largest forward/gradient errors against the reference.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch.utils._python_dispatch import TorchDispatchMode

import detr3d_ops
from detr3d_ops import feature_sampling, reference

F32, F64 = torch.float32, torch.float64
DTYPES = [F32, F64]
RAW = torch.ops.detr3d_ops.feature_sampling
RAW_BACKWARD = torch.ops.detr3d_ops.feature_sampling_backward


# ---------------------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------------------
_ERRORS: dict[tuple[str, str], tuple[float, float]] = {}


@pytest.fixture(scope="module", autouse=True)
def _error_summary():
    yield
    if _ERRORS:
        print("\nmax |fused - reference| (absolute, relative to max |reference|):")
        for (kind, dtype), (abs_err, rel_err) in sorted(_ERRORS.items()):
            print(f"  {dtype:8s} {kind:15s} abs {abs_err:.3e}  rel {rel_err:.3e}")


def _record(kind: str, actual: torch.Tensor, expected: torch.Tensor) -> None:
    if expected.numel() == 0:
        return
    err = (actual.double() - expected.double()).abs().max().item()
    scale = expected.abs().max().item()
    key = (kind, str(expected.dtype).removeprefix("torch."))
    old_abs, old_rel = _ERRORS.get(key, (0.0, 0.0))
    _ERRORS[key] = (max(old_abs, err), max(old_rel, err / scale if scale > 0 else err))


@pytest.fixture
def one_thread():
    """For tests that call the op thousands of times on tiny problems: with 2 shared, busy cores every
    parallel region can wait a scheduler tick (~15 ms) for the second thread. Parallel paths are covered by
    the other tests (and their thread-count independence by tests/ops/test_determinism.py)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def fwd_tol(dtype: torch.dtype) -> dict:
    return {"atol": 1e-5, "rtol": 1e-5} if dtype == F32 else {"atol": 1e-10, "rtol": 1e-10}


def assert_forward_close(actual, expected, dtype):
    out, mask = actual
    ref_out, ref_mask = expected
    assert mask.dtype == torch.bool and mask.shape == ref_mask.shape
    assert torch.equal(mask, ref_mask), f"mask differs at {(mask != ref_mask).nonzero().tolist()[:10]}"
    assert out.dtype == ref_out.dtype and out.shape == ref_out.shape
    _record("forward", out, ref_out)
    torch.testing.assert_close(out, ref_out, **fwd_tol(dtype))


def grad_names(problem: op.Problem) -> list[str]:
    names = [f"feats[{i}]" for i in range(len(problem.feats))] + ["reference_points", "lidar2img"]
    return names + (["weights"] if problem.weights is not None else [])


def assert_grads_close(actual, expected, names, dtype, tol=None):
    """Gradients agree to ``tol`` relative to the largest reference gradient of each input."""
    tol = tol if tol is not None else (1e-4 if dtype == F32 else 1e-10)
    assert len(actual) == len(expected) == len(names)
    for a, e, name in zip(actual, expected, names, strict=True):
        if e is None:
            assert a is None, name
            continue
        assert a is not None, name
        assert a.shape == e.shape and a.dtype == e.dtype, name
        assert torch.isfinite(a).all(), f"{name}: non-finite gradient"
        _record("grad " + name.split("[")[0], a, e)
        scale = max(e.abs().max().item(), 1e-3) if e.numel() else 1.0
        torch.testing.assert_close(a, e, atol=tol * scale, rtol=tol, msg=lambda m, name=name: f"{name}: {m}")


def evaluate(fn, problem: op.Problem, layout: str = "nchw", grad_seed: int = 0, grads: bool = True):
    """(out, mask, grads wrt every tensor input) with the feats in ``layout`` (grads wrt NCHW leaves)."""
    leaves = problem.leaves()
    kwargs = op.relayout(leaves, layout).kwargs()
    out, mask = fn(**kwargs)
    if not grads:
        return out.detach(), mask, None
    gen = torch.Generator().manual_seed(grad_seed)
    grad_out = torch.randn(out.shape, generator=gen, dtype=F64).to(out.dtype)
    g = torch.autograd.grad(out, leaves.tensors(), grad_out, allow_unused=True)
    return out.detach(), mask, list(g)


def pixel_points(mats: torch.Tensor, pixels, depth: float = 5.0) -> torch.Tensor:
    """Points (1, K, 3) projecting to the given (camera, u, v) through ``mats`` (1, N, 4, 4)."""
    out = []
    for n, u, v in pixels:
        hom = torch.tensor([u * depth, v * depth, depth, 1.0], dtype=F64)
        world = torch.linalg.solve(mats[0, n].double(), hom)
        out.append(world[:3] / world[3])
    return torch.stack(out)[None]


# ---------------------------------------------------------------------------------------------------------
# 1. Forward and mask vs the reference
# ---------------------------------------------------------------------------------------------------------
CASES = {
    "rig_4_levels": lambda dt: op.rig_problem(scale=0.125, Q=100, C=8, dtype=dt),
    "rig_3_levels_5d": lambda dt: op.rig_problem(scale=0.125, levels=3, Q=60, C=6, weights="5d", dtype=dt),
    "rig_b2_p3_6d_pc_range": lambda dt: op.rig_problem(
        scale=0.125, B=2, Q=40, P=3, C=8, weights="6d", G=4, normalised=True, dtype=dt
    ),
    "random_rig_s0": lambda dt: op.random_rig_problem(seed=0, Q=40, visible=0.5, dtype=dt),
    "random_rig_s1_b2_p2_6d": lambda dt: op.random_rig_problem(
        seed=1, B=2, Q=20, P=2, C=4, weights="6d", G=2, visible=0.6, dtype=dt
    ),
    "random_rig_s2_pc_range_5d": lambda dt: op.random_rig_problem(
        seed=2, Q=30, P=3, weights="5d", normalised=True, visible=0.6, dtype=dt
    ),
    "random_rig_G_eq_C": lambda dt: op.random_rig_problem(
        seed=3, Q=20, P=2, C=4, weights="6d", G=4, visible=0.7, dtype=dt
    ),
    "C1": lambda dt: op.random_rig_problem(seed=4, Q=20, P=2, C=1, visible=0.7, dtype=dt),
    "C40_G1": lambda dt: op.random_rig_problem(
        seed=5, Q=12, P=2, C=40, weights="6d", G=1, visible=0.7, dtype=dt
    ),
    "C48_G3": lambda dt: op.random_rig_problem(
        seed=6, Q=12, P=1, C=48, weights="6d", G=3, visible=0.7, dtype=dt
    ),
    "maps_1x1": lambda dt: op.random_rig_problem(
        seed=7, Q=20, P=2, C=4, shapes=((1, 1), (1, 1), (1, 2), (2, 1)), visible=0.7, dtype=dt
    ),
    "fractional_image_size": lambda dt: op.random_rig_problem(
        seed=8, Q=20, C=4, visible=0.7, dtype=dt
    ).replace(image_size=(95.5, 161.25)),
    "large_eps": lambda dt: op.random_rig_problem(seed=9, Q=40, C=4, visible=0.8, dtype=dt).replace(eps=8.0),
    "border_none": lambda dt: op.border_problem(dt),
    "border_5d": lambda dt: op.border_problem(dt, weights="5d"),
    "border_6d": lambda dt: op.border_problem(dt, weights="6d"),
}


@pytest.mark.parametrize("layout", op.ALL_LAYOUTS)
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_forward_matches_reference(case, layout, dtype):
    problem = CASES[case](dtype)
    got = evaluate(feature_sampling, problem, layout, grads=False)
    ref = evaluate(reference.feature_sampling, problem, layout, grads=False)
    assert_forward_close(got[:2], ref[:2], dtype)
    assert got[1].any(), "the case should have valid samples"
    if not case.startswith("border") and case != "large_eps":
        assert not got[1].all(), "the case should have invalid samples"


# "sliced" is copied to NCHW inside the op; its gradients are covered by test_layouts_agree and hypothesis.
@pytest.mark.parametrize("layout", [la for la in op.ALL_LAYOUTS if la != "sliced"])
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_gradients_match_reference(case, layout, dtype):
    problem = CASES[case](dtype)
    got = evaluate(feature_sampling, problem, layout)
    ref = evaluate(reference.feature_sampling, problem, layout)
    assert_grads_close(got[2], ref[2], grad_names(problem), dtype)


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_paper_size_rig_forward_and_gradients(dtype):
    """The nuScenes rig at full size: 928x1600 padded images, FPN 116x200 ... 15x25, 900 queries, 6-D weights."""
    rig = op.nuscenes_rig(1.0)
    assert rig.image_hw == (900, 1600) and rig.padded_hw == (928, 1600)
    assert op.fpn_shapes(rig.padded_hw) == [(116, 200), (58, 100), (29, 50), (15, 25)]
    problem = op.rig_problem(scale=1.0, Q=900, C=16, weights="6d", G=4, dtype=dtype)
    assert problem.feats[0].shape == (1, 6, 16, 116, 200)
    for layout in ("nchw", "channels_last") if dtype == F32 else ("nchw",):
        got = evaluate(feature_sampling, problem, layout)
        ref = evaluate(reference.feature_sampling, problem, layout)
        assert_forward_close(got[:2], ref[:2], dtype)
        assert_grads_close(got[2], ref[2], grad_names(problem), dtype)
    # Every query of a uniform pc_range sample is seen by about one camera: sanity of the rig itself.
    seen = got[1].any(dim=(2, 3)).float().mean().item()
    assert 0.6 < seen <= 1.0, seen


def test_rig_projects_known_directions():
    """The rebuilt rig: a point 20 m ahead (lidar +y) lands near CAM_FRONT's principal point, behind others."""
    rig = op.nuscenes_rig(1.0)
    m = torch.as_tensor(rig.lidar2img)
    ahead = torch.tensor([0.0, 20.0, 0.0, 1.0], dtype=F64)
    behind = torch.tensor([0.0, -20.0, 0.0, 1.0], dtype=F64)
    h = m @ ahead
    u, v = h[0, 0] / h[0, 2], h[0, 1] / h[0, 2]
    assert abs(u - 816) < 60 and abs(v - 490) < 120 and h[0, 2] > 15
    assert (m @ behind)[3, 2] > 15  # CAM_BACK sees it
    assert (m @ behind)[0, 2] < 0  # CAM_FRONT does not
    # scaled rigs scale the intrinsics with the image
    quarter = op.nuscenes_rig(0.25)
    hq = torch.as_tensor(quarter.lidar2img) @ ahead
    torch.testing.assert_close(hq[0, 0] / hq[0, 2], u / 4, rtol=1e-12, atol=1e-9)
    assert quarter.image_hw == (225, 400) and quarter.padded_hw == (256, 416)


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(data=st.data())
def test_random_small_problems_match_oracles(data):
    """Random shapes (including empty ones), layouts and options, float64: reference and scalar oracle."""
    B = data.draw(st.integers(0, 2), label="B")
    Q = data.draw(st.integers(0, 5), label="Q")
    P = data.draw(st.sampled_from([None, 1, 2, 3]), label="P")
    N = data.draw(st.integers(1, 3), label="N")
    C = data.draw(st.sampled_from([1, 2, 3, 4, 6, 17]), label="C")
    L = data.draw(st.integers(1, 3), label="L")
    shapes = [(data.draw(st.integers(1, 7)), data.draw(st.integers(1, 7))) for _ in range(L)]
    weights = data.draw(st.sampled_from(["none", "5d", "6d"]), label="weights")
    G = data.draw(st.sampled_from([g for g in range(1, C + 1) if C % g == 0]), label="G")
    normalised = data.draw(st.booleans(), label="normalised")
    layout = data.draw(st.sampled_from(op.ALL_LAYOUTS), label="layout")
    seed = data.draw(st.integers(0, 10_000), label="seed")
    problem = op.random_rig_problem(
        seed=seed,
        n_cams=N,
        image_hw=(20, 36),
        shapes=shapes,
        B=max(B, 1),
        Q=max(Q, 1),
        P=P,
        C=C,
        weights=weights,
        G=G,
        normalised=normalised,
        visible=0.7,
        dtype=F64,
    )
    if B == 0 or Q == 0:  # cut to the empty size after building (the builders need B, Q >= 1)
        problem = problem.replace(
            feats=[f[:B] for f in problem.feats],
            reference_points=problem.reference_points[:B, :Q],
            lidar2img=problem.lidar2img[:B],
            weights=None if problem.weights is None else problem.weights[:B, :Q],
        )
    got = evaluate(feature_sampling, problem, layout)
    ref = evaluate(reference.feature_sampling, problem, layout)
    assert_forward_close(got[:2], ref[:2], F64)
    assert_grads_close(got[2], ref[2], grad_names(problem), F64)
    out, mask = op.numpy_sampling(problem)
    np.testing.assert_array_equal(got[1].numpy(), mask)
    np.testing.assert_allclose(got[0].numpy(), out, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("weights", ["none", "5d", "6d"])
@pytest.mark.parametrize("seed", [0, 1])
def test_forward_matches_scalar_oracle(seed, weights):
    """An oracle that shares no code with either implementation (plain float64 loops)."""
    problem = op.random_rig_problem(seed=seed, Q=10, P=2, C=6, weights=weights, G=3, visible=0.7, dtype=F64)
    out, mask = feature_sampling(**problem.kwargs())
    ref_out, ref_mask = op.numpy_sampling(problem)
    assert ref_mask.any() and not ref_mask.all()
    np.testing.assert_array_equal(mask.numpy(), ref_mask)
    np.testing.assert_allclose(out.numpy(), ref_out, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_border_cases_mask_exact(dtype):
    """Exact border cases: gx, gy = +-1 are outside, +-(1 - 2^-12) inside, depth == eps is behind."""
    problem = op.border_problem(dtype)
    out, mask = feature_sampling(**problem.kwargs())
    # camera 0 (identity): the table's expectation
    expected0 = torch.tensor([valid for _, valid, _ in op.BORDER_POINTS])
    for i, (_, valid, name) in enumerate(op.BORDER_POINTS):
        assert bool(mask[0, i, 0, 0]) == valid, name
    assert torch.equal(mask[0, :, 0, 0], expected0)
    # camera 1, u = (2x + 1) / z, v = (2y - 1) / z: exact rational arithmetic
    H, W = op.BORDER_IMAGE_HW
    for i, ((x, y, z), _, name) in enumerate(op.BORDER_POINTS):
        x, y, z = Fraction(x), Fraction(y), Fraction(z)
        valid = z > Fraction(op.BORDER_EPS) and 0 < (2 * x + 1) / z < W and 0 < (2 * y - 1) / z < H
        assert bool(mask[0, i, 1, 0]) == valid, f"camera 1: {name}"
    # Invalid entries contribute nothing: queries with no valid camera give exactly 0.
    none_valid = ~mask[0].any(dim=(1, 2))
    assert none_valid.any()
    assert torch.equal(out[0, none_valid], torch.zeros_like(out[0, none_valid]))


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_depth_exactly_default_eps(dtype):
    """With the default eps=1e-5, a projection at depth exactly eps (in the working dtype) is invalid."""
    eps = torch.tensor(1e-5, dtype=dtype)
    above = torch.nextafter(eps, torch.tensor(1.0, dtype=dtype))
    z = torch.stack([eps, above, eps * 2])
    points = torch.stack([4 * z, 2 * z, z], -1)[None]  # u = 4, v = 2 on an 8 x 4 image
    mats = torch.eye(4, dtype=dtype)[None, None]
    feats = [torch.randn(1, 1, 3, 4, 8, dtype=dtype)]
    out, mask = feature_sampling(feats, points, mats, (4, 8))
    ref_out, ref_mask = reference.feature_sampling(feats, points, mats, (4, 8))
    assert mask[0, :, 0, 0].tolist() == [False, True, True]
    assert torch.equal(mask, ref_mask)
    torch.testing.assert_close(out, ref_out, **fwd_tol(dtype))
    assert torch.equal(out[0, 0], torch.zeros(3, dtype=dtype))


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_tap_boundaries_pick_the_same_taps_as_grid_sample(dtype):
    """Projections on tap boundaries (source index (k + 0.5) * W_img / W_l - 0.5 = k, up to rounding).

    The gradient wrt the points jumps there (the taps switch), so it only matches the reference's when the
    op rounds the source index exactly as grid_sample does.
    """
    H_img, W_img = 928.0, 1600.0
    shapes = op.fpn_shapes((928, 1600))
    us, vs = [], []
    for h, w in shapes:
        us += [(k + 0.5) * W_img / w for k in range(w)] + [W_img / 2 + 0.37] * h
        vs += [H_img / 2 + 0.37] * w + [(k + 0.5) * H_img / h for k in range(h)]
    u, v = torch.tensor(us, dtype=F64), torch.tensor(vs, dtype=F64)
    points = torch.stack([u, v, torch.ones_like(u)], -1)[None].to(dtype)
    gen = torch.Generator().manual_seed(0)
    problem = op.Problem(
        feats=op.make_feats(gen, 1, 1, 3, shapes, dtype),
        reference_points=points,
        lidar2img=torch.eye(4, dtype=dtype)[None, None],
        image_size=(H_img, W_img),
    )
    got = evaluate(feature_sampling, problem)
    ref = evaluate(reference.feature_sampling, problem)
    assert got[1].all()
    assert_forward_close(got[:2], ref[:2], dtype)
    assert_grads_close(got[2], ref[2], grad_names(problem), dtype)


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize("weights", ["none", "6d"])
@pytest.mark.parametrize("empty", ["B", "Q", "P"])
def test_empty_problems(empty, weights, layout):
    problem = op.random_rig_problem(seed=0, B=2, Q=3, P=2, C=4, weights=weights, visible=0.8, dtype=F64)
    B, Q, P = 2, 3, 2
    if empty == "B":
        B = 0
    elif empty == "Q":
        Q = 0
    else:
        P = 0
    problem = problem.replace(
        feats=[f[:B] for f in problem.feats],
        reference_points=problem.reference_points[:B, :Q, :P],
        lidar2img=problem.lidar2img[:B],
        weights=None if problem.weights is None else problem.weights[:B, :Q, :, :P],
    )
    got = evaluate(feature_sampling, problem, layout)
    ref = evaluate(reference.feature_sampling, problem, layout)
    assert got[0].shape == (B, Q, 4) and got[1].shape == (B, Q, 4, P)
    assert_forward_close(got[:2], ref[:2], F64)
    assert_grads_close(got[2], ref[2], grad_names(problem), F64)
    for g in got[2]:
        assert torch.equal(g, torch.zeros_like(g))


def test_projection_semantics_with_coordinate_ramps():
    """Feature maps holding their own x / y index sample back the source index ((g + 1) size - 1) / 2."""
    H_img, W_img = 40.0, 64.0
    cam = torch.tensor(
        [[[[30.0, 1.0, 32.0, 3.0], [0.0, 28.0, 20.0, -2.0], [0.0, 0.1, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]]]],
        dtype=F64,
    )
    pixels = [(0, 11.3, 7.7), (0, 31.1, 22.9), (0, 50.2, 30.6), (0, 16.0, 20.0)]
    points = pixel_points(cam, pixels)
    shapes = [(10, 16), (5, 8), (4, 3)]
    feats = []
    for h, w in shapes:
        xs = torch.arange(w, dtype=F64).expand(h, w)
        ys = torch.arange(h, dtype=F64)[:, None].expand(h, w)
        feats.append(torch.stack([xs, ys])[None, None])
    L = len(shapes)
    weights = torch.zeros(1, len(pixels), 1, 1, L, 2, dtype=F64)
    for level in range(L):
        weights[..., level, :] = 10.0**level  # decode the levels from one output
    out, mask = feature_sampling(feats, points, cam, (H_img, W_img), weights=weights)
    assert mask.all()
    for i, (_, u, v) in enumerate(pixels):
        expected = torch.zeros(2, dtype=F64)
        for level, (h, w) in enumerate(shapes):
            ix, iy = u * w / W_img - 0.5, v * h / H_img - 0.5
            assert 0 <= ix <= w - 1 and 0 <= iy <= h - 1  # all taps with weight > 0 inside: no zero padding
            expected += 10.0**level * torch.tensor([ix, iy], dtype=F64)
        torch.testing.assert_close(out[0, i], expected, rtol=1e-9, atol=1e-9)


def test_masked_average_divisor():
    """weights=None divides by max(1, L * #valid (camera, point)): constant maps give 1 or exactly 0."""
    H_img, W_img = 40.0, 64.0
    mats = torch.stack(
        [
            torch.tensor([[30.0, 0, 32, 0], [0, 30, 20, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=F64),
            torch.tensor([[30.0, 0, 32, 1], [0, 30, 20, 2], [0, 0, 1, 1], [0, 0, 0, 1]], dtype=F64),
        ]
    )[None]
    inside = pixel_points(mats, [(0, 20.0, 15.0), (0, 40.0, 25.0), (1, 30.0, 20.0)])  # interior pixels
    behind = torch.tensor([[[0.0, 0.0, -5.0]]], dtype=F64)
    points = torch.cat([inside, behind], 1)[:, None].expand(1, 2, 4, 3).clone()  # Q=2, P=4
    points[0, 1] = behind[0, 0]  # query 1: nothing valid
    feats = [torch.full((1, 2, 3, h, w), 7.0, dtype=F64) for h, w in [(10, 16), (5, 8)]]
    out, mask = feature_sampling(feats, points, mats, (H_img, W_img))
    assert mask[0, 0, :, :3].all() and not mask[0, 0, :, 3].any() and not mask[0, 1].any()
    torch.testing.assert_close(out[0, 0], torch.full((3,), 7.0, dtype=F64), rtol=1e-12, atol=1e-12)
    assert torch.equal(out[0, 1], torch.zeros(3, dtype=F64))
    # with weights: out = 7 * sum of the valid weights of the channel's group
    w = torch.rand(1, 2, 2, 4, 2, 3, dtype=F64)
    out_w, _ = feature_sampling(feats, points, mats, (H_img, W_img), weights=w)
    expected = 7.0 * (w * mask[..., None, None]).sum(dim=(2, 3, 4))  # (1, Q, G)
    torch.testing.assert_close(out_w, expected, rtol=1e-12, atol=1e-12)


def test_pc_range_is_denormalisation():
    """Points in [0, 1] with pc_range equal metric points; their gradients are the metric ones times the span."""
    problem = op.random_rig_problem(seed=11, Q=20, P=2, C=4, weights="6d", visible=0.7, dtype=F64)
    pc = (-20.0, -20.0, -3.0, 20.0, 20.0, 3.0)
    normalised = problem.replace(reference_points=op.normalise(problem.reference_points, pc), pc_range=pc)
    a = evaluate(feature_sampling, problem)
    b = evaluate(feature_sampling, normalised)
    assert torch.equal(a[1], b[1])
    torch.testing.assert_close(a[0], b[0], rtol=1e-9, atol=1e-9)
    span = torch.tensor([40.0, 40.0, 6.0], dtype=F64)
    L = len(problem.feats)
    torch.testing.assert_close(b[2][L], a[2][L] * span, rtol=1e-8, atol=1e-8)


def test_equivalent_argument_forms():
    """(B, Q, 3) == (B, Q, 1, 3) points; 5-D == 6-D G=1 weights; image_size as ints, floats, or a tensor; tuple feats."""
    problem = op.random_rig_problem(seed=12, Q=10, C=4, weights="5d", visible=0.7, dtype=F64)
    base = feature_sampling(**problem.kwargs())
    variants = [
        problem.replace(reference_points=problem.reference_points[:, :, None]),
        problem.replace(weights=problem.weights[..., None]),
        problem.replace(image_size=(96, 160)),
        problem.replace(image_size=torch.tensor([96.0, 160.0])),
    ]
    for v in variants:
        got = feature_sampling(**v.kwargs())
        assert torch.equal(got[0], base[0]) and torch.equal(got[1], base[1])
    got = feature_sampling(
        tuple(problem.feats), problem.reference_points, problem.lidar2img, (96, 160), None, problem.weights
    )
    assert torch.equal(got[0], base[0])
    # groups with equal weights are the ungrouped weights
    grouped = problem.replace(weights=problem.weights[..., None].expand(*problem.weights.shape, 2))
    torch.testing.assert_close(feature_sampling(**grouped.kwargs())[0], base[0], rtol=1e-12, atol=1e-12)


def test_expanded_and_shared_feats():
    """Stride-0 (expanded) feature maps and the same tensor used for two levels."""
    problem = op.random_rig_problem(seed=13, B=2, Q=10, C=4, visible=0.7, dtype=F64)
    base = problem.feats[0][:1].detach().clone().requires_grad_(True)
    for feats in ([base.expand(2, -1, -1, -1, -1)] * 2, [base.expand(2, -1, -1, -1, -1), problem.feats[1]]):
        p = problem.replace(feats=feats)
        out, mask = feature_sampling(**p.kwargs())
        ref_out, ref_mask = reference.feature_sampling(**p.kwargs())
        assert_forward_close((out, mask), (ref_out, ref_mask), F64)
        g = torch.autograd.grad(out.sum(), base)[0]
        ref_g = torch.autograd.grad(ref_out.sum(), base)[0]
        torch.testing.assert_close(g, ref_g, rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------------------------------------------------
# 2. Gradients: gradcheck, requested subsets
# ---------------------------------------------------------------------------------------------------------
def _gradcheck_problem(P, weights, normalised):
    return op.gradcheck_problem(
        op.random_rig_problem,
        n_cams=2,
        image_hw=(24, 40),
        shapes=((6, 10), (3, 5)),
        Q=3,
        P=P,
        C=4,
        weights=weights,
        G=2,
        normalised=normalised,
        visible=0.8,
        dtype=F64,
        min_valid=4,
    )


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize("normalised", [False, True], ids=["metric", "pc_range"])
@pytest.mark.parametrize("weights", ["none", "5d", "6d"])
@pytest.mark.parametrize("P", [None, 2], ids=["P1", "P2"])
def test_gradcheck(P, weights, normalised, layout, one_thread):
    problem = _gradcheck_problem(P, weights, normalised)
    assert op.tap_margin(problem) >= 2e-3

    def fn(*tensors):
        p = op.relayout(problem.with_tensors(tensors), layout)
        return feature_sampling(**p.kwargs())[0]

    inputs = [t.detach().clone().requires_grad_(True) for t in problem.tensors()]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


class _OpLog(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.calls.append((func, args))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize(
    "wanted",
    [
        ("feats",),
        ("reference_points",),
        ("lidar2img",),
        ("weights",),
        ("reference_points", "weights"),
        ("feats", "lidar2img"),
        ("feats0",),
    ],
)
def test_only_requested_gradients(wanted, layout):
    problem = op.random_rig_problem(seed=14, Q=10, P=2, C=4, weights="6d", visible=0.7, dtype=F64)
    full = evaluate(reference.feature_sampling, problem, layout)
    L = len(problem.feats)
    leaves = problem.leaves()
    for t in leaves.tensors():
        t.requires_grad_(False)
    chosen = []
    if "feats" in wanted:
        chosen += [(i, leaves.feats[i]) for i in range(L)]
    if "feats0" in wanted:
        chosen.append((0, leaves.feats[0]))
    for k, name in ((L, "reference_points"), (L + 1, "lidar2img"), (L + 2, "weights")):
        if name in wanted:
            chosen.append((k, getattr(leaves, name)))
    for _, t in chosen:
        t.requires_grad_(True)
    out, _ = feature_sampling(**op.relayout(leaves, layout).kwargs())
    grad_out = torch.randn(out.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    with _OpLog() as log:
        grads = torch.autograd.grad(out, [t for _, t in chosen], grad_out)
    calls = [args for func, args in log.calls if func is RAW_BACKWARD.default]
    assert len(calls) == 1
    output_mask = list(calls[0][-1])
    assert output_mask == [
        "feats" in wanted or "feats0" in wanted,
        "reference_points" in wanted,
        "lidar2img" in wanted,
        "weights" in wanted,
    ]
    for (k, _), g in zip(chosen, grads, strict=True):
        torch.testing.assert_close(g, full[2][k], rtol=1e-10, atol=1e-10)


def test_autograd_grad_on_a_subset_equals_full_backward():
    problem = op.random_rig_problem(seed=15, Q=10, P=2, C=4, weights="5d", visible=0.7, dtype=F64)
    leaves = problem.leaves()
    out, _ = feature_sampling(**leaves.kwargs())
    g_full = torch.autograd.grad(out.sum(), leaves.tensors(), retain_graph=True)
    g_pts = torch.autograd.grad(out.sum(), [leaves.reference_points])[0]
    assert torch.equal(g_pts, g_full[len(problem.feats)])


@pytest.mark.parametrize("mask", [[False, True, False, False], [True, False, False, True], [False] * 4])
def test_raw_backward_returns_empty_for_unrequested(mask):
    problem = op.random_rig_problem(seed=16, Q=6, P=2, C=4, weights="6d", visible=0.7, dtype=F64)
    feats, points, mats, h, w, pc, weights, eps = problem.raw_args()
    grad_out = torch.randn(1, 6, 4, dtype=F64)
    g_feats, g_points, g_mats, g_weights = RAW_BACKWARD(
        grad_out, feats, points, mats, h, w, pc, weights, eps, mask
    )
    assert len(g_feats) == (len(feats) if mask[0] else 0)
    for wanted, g, like in (
        (mask[1], g_points, points),
        (mask[2], g_mats, mats),
        (mask[3], g_weights, weights),
    ):
        assert g.shape == (like.shape if wanted else (0,))
    # the average mode has no weights gradient even if asked for
    g = RAW_BACKWARD(grad_out, feats, points, mats, h, w, pc, None, eps, [False, False, False, True])
    assert g[3].numel() == 0


# ---------------------------------------------------------------------------------------------------------
# 3. Non-finite and huge inputs
# ---------------------------------------------------------------------------------------------------------
def _poisoned_problem(dtype, weights, normalised):
    """Cameras 1-3 have a non-finite entry in rows 0-2, camera 0 a NaN row 3 (unused); 4 and 5 are clean.

    Points: NaN / +-inf components (queries 0-2), +-1e30 (3, 5), straight up / down at 1e30 (4), 1e37
    (6: h overflows in float32), and 1e30 m along camera 0's optical axis (7, p 0: valid and huge) and
    against it (7, p 1: behind).
    """
    pc = (-20.0, -20.0, -3.0, 20.0, 20.0, 3.0)
    problem = op.random_rig_problem(
        seed=17, n_cams=6, Q=16, P=2, C=4, weights=weights, G=2, normalised=normalised, visible=0.9, dtype=F64
    )
    nan, inf = math.nan, math.inf
    metric = problem.reference_points.clone()
    if normalised:
        lo, hi = torch.tensor(pc[:3], dtype=F64), torch.tensor(pc[3:], dtype=F64)
        metric = metric * (hi - lo) + lo
    axis = problem.lidar2img[0, 0, 2, :3] / problem.lidar2img[0, 0, 2, :3].norm()  # camera 0's forward
    huge = {
        (3, 0): torch.full((3,), 1e30),
        (3, 1): torch.full((3,), -1e30),
        (4, 0): torch.tensor([0.0, 0.0, 1e30]),
        (4, 1): torch.tensor([0.0, 0.0, -1e30]),
        (5, 0): torch.tensor([1e30, 0.0, 0.0]),
        (5, 1): torch.tensor([0.0, -1e30, 0.0]),
        (6, 0): torch.full((3,), 1e37),
        (7, 0): 1e30 * axis,
        (7, 1): -1e30 * axis,
    }
    for (q, p), value in huge.items():
        metric[0, q, p] = value
    pts = op.normalise(metric, pc) if normalised else metric
    pts[0, 0, 0, 0] = nan
    pts[0, 1, 1, 1] = inf
    pts[0, 2, 0, 2] = -inf
    pts[0, 2, 1] = torch.tensor([nan, inf, -inf])
    mats = problem.lidar2img.clone()
    mats[0, 1, 0, 2] = nan
    mats[0, 2, 2, 3] = inf
    mats[0, 3, 1, 1] = -inf
    mats[0, 0, 3, :] = nan  # row 3 is not used: camera 0 stays valid
    return problem.replace(reference_points=pts, lidar2img=mats).to(dtype)


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize("normalised", [False, True], ids=["metric", "pc_range"])
@pytest.mark.parametrize("weights", ["none", "6d"])
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_non_finite_inputs(dtype, weights, normalised, layout):
    problem = _poisoned_problem(dtype, weights, normalised)
    got = evaluate(feature_sampling, problem, layout)
    ref = evaluate(reference.feature_sampling, problem, layout)
    out, mask, grads = got
    assert torch.isfinite(out).all()
    for g in grads:
        assert torch.isfinite(g).all()
    assert not mask[0, 0, :, 0].any() and not mask[0, 1, :, 1].any() and not mask[0, 2].any()
    assert not mask[0, 4].any()  # straight up / down
    assert not mask[0, :, 1:4].any()  # cameras with non-finite rows 0-2
    assert mask[0, :, 0].sum() >= 3 and mask[0, :, 4:].sum() >= 3  # the clean cameras still see points
    assert mask[0, 7, 0, 0] and not mask[0, 7, :, 1].any()  # 1e30 m ahead of camera 0: valid; behind: not
    if dtype == F32:
        assert not mask[0, 6].any()  # h overflows to inf
    assert_forward_close(got[:2], ref[:2], dtype)
    assert_grads_close(grads, ref[2], grad_names(problem), dtype)
    L = len(problem.feats)
    assert torch.equal(grads[L][0, 0, 0], torch.zeros(3, dtype=dtype))  # NaN point: zero gradient
    assert torch.equal(grads[L][0, 2], torch.zeros(2, 3, dtype=dtype))
    assert torch.equal(grads[L + 1][0, 1:4], torch.zeros(3, 4, 4, dtype=dtype))  # poisoned cameras
    assert torch.equal(grads[L + 1][0, :, 3], torch.zeros(6, 4, dtype=dtype))  # row 3 never matters
    assert grads[L + 1][0, 0].abs().sum() > 0  # camera 0 has a gradient


@pytest.mark.parametrize("layout", ["nchw", "channels_last", "sliced"])
@pytest.mark.parametrize("weights", ["none", "6d"])
def test_nan_in_unused_weights_and_pixels_does_not_leak(weights, layout):
    """NaN weights of invalid entries and NaN pixels no valid tap reads must not reach out or any gradient."""
    problem = op.random_rig_problem(seed=18, Q=12, P=2, C=4, weights=weights, visible=0.6, dtype=F64)
    _, mask = feature_sampling(**problem.kwargs())
    assert mask.any() and not mask.all()
    touched = op.touched_pixels(problem)
    feats = [torch.where(t[:, :, None], f, math.nan) for f, t in zip(problem.feats, touched, strict=True)]
    assert all(torch.isnan(f).any() for f in feats)
    poisoned = problem.replace(feats=feats)
    if weights != "none":
        w = problem.weights
        poisoned = poisoned.replace(
            weights=torch.where(mask[..., None, None], w, torch.full_like(w, math.nan))
        )
    got = evaluate(feature_sampling, poisoned, layout)
    ref = evaluate(reference.feature_sampling, poisoned, layout)
    assert torch.isfinite(got[0]).all() and all(torch.isfinite(g).all() for g in got[2])
    assert_forward_close(got[:2], ref[:2], F64)
    assert_grads_close(got[2], ref[2], grad_names(problem), F64)
    clean = evaluate(feature_sampling, problem, layout)
    torch.testing.assert_close(got[0], clean[0], rtol=0, atol=0)
    L = len(problem.feats)
    for level in range(L):  # untouched pixels get exactly zero gradient
        g = got[2][level].permute(0, 1, 3, 4, 2)[~touched[level]]
        assert torch.equal(g, torch.zeros_like(g))
    if weights != "none":
        gw = got[2][L + 2][~mask]
        assert torch.equal(gw, torch.zeros_like(gw))


# ---------------------------------------------------------------------------------------------------------
# 4. opcheck and torch.compile
# ---------------------------------------------------------------------------------------------------------
OPCHECK_CASES = {
    "f64_average": lambda: op.random_rig_problem(seed=20, Q=4, P=2, C=4, visible=0.8, dtype=F64),
    "f64_6d_pc_range": lambda: op.random_rig_problem(
        seed=21, Q=4, P=2, C=4, weights="6d", G=2, normalised=True, visible=0.8, dtype=F64
    ),
    "f32_5d_channels_last": lambda: op.relayout(
        op.random_rig_problem(seed=22, Q=4, P=1, C=4, weights="5d", visible=0.8, dtype=F32), "channels_last"
    ),
    "f32_sliced": lambda: op.relayout(
        op.random_rig_problem(seed=23, Q=3, P=2, C=2, weights="6d", G=2, visible=0.8, dtype=F32), "sliced"
    ),
}


@pytest.mark.parametrize(
    "case, requires_grad", [("f64_average", False)] + [(case, True) for case in OPCHECK_CASES]
)
def test_opcheck(case, requires_grad):
    problem = OPCHECK_CASES[case]()
    if requires_grad:
        problem = problem.with_tensors([t.detach().requires_grad_(True) for t in problem.tensors()])
    torch.library.opcheck(RAW.default, problem.raw_args())


def _compiled_run(backend, problem, dynamic=False):
    def fn(feats, points, mats, weights):
        out, mask = feature_sampling(feats, points, mats, problem.image_size, problem.pc_range, weights)
        return out * 2.0, mask

    torch._dynamo.reset()
    compiled = torch.compile(fn, backend=backend, fullgraph=True, dynamic=dynamic)
    results = []
    for f in (fn, compiled):
        p = problem.leaves()
        out, mask = f(p.feats, p.reference_points, p.lidar2img, p.weights)
        grads = torch.autograd.grad(out, p.tensors(), torch.ones_like(out))
        results.append((out.detach(), mask, grads))
    return results


@pytest.mark.parametrize("backend", ["eager", "aot_eager"])
@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
def test_torch_compile(backend, layout):
    problem = op.relayout(
        op.random_rig_problem(seed=24, Q=6, P=2, C=4, weights="6d", normalised=True, visible=0.8, dtype=F32),
        layout,
    )
    (out, mask, grads), (c_out, c_mask, c_grads) = _compiled_run(backend, problem)
    assert torch.equal(out, c_out) and torch.equal(mask, c_mask)
    for g, cg in zip(grads, c_grads, strict=True):
        assert torch.equal(g, cg)


def _check_compiled_across_query_counts(compiled, fn, extra=(), counts=(5, 7, 9)):
    for Q in counts:
        problem = op.random_rig_problem(seed=25 + Q, Q=Q, C=4, visible=0.8, dtype=F64)
        p = problem.leaves()
        out = compiled(p.feats, p.reference_points, p.lidar2img, *extra)
        ref_p = problem.leaves()
        ref = fn(ref_p.feats, ref_p.reference_points, ref_p.lidar2img, *extra)
        assert torch.equal(out.detach(), ref.detach())
        g = torch.autograd.grad(out.sum(), p.reference_points)[0]
        ref_g = torch.autograd.grad(ref.sum(), ref_p.reference_points)[0]
        assert torch.equal(g, ref_g)


def test_torch_compile_automatic_dynamic_shapes():
    """aot_eager, automatic dynamic shapes: the second query count recompiles with symbolic sizes."""

    def fn(feats, points, mats):
        return feature_sampling(feats, points, mats, (96, 160))[0].sum(-1)

    torch._dynamo.reset()
    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True)
    _check_compiled_across_query_counts(compiled, fn)


@pytest.mark.slow
@pytest.mark.parametrize("how", ["default_eps", "pc_range_argument"])
def test_torch_compile_dynamic_true(how):
    """dynamic=True (fullgraph): Python floats reaching the validation are traced as SymFloats.

    Fails at the time of writing: ``_validation._positive_finite`` / ``_pc_range`` call ``math.isfinite`` on
    the symbolic float (the default ``eps=1e-5`` is symbolic under dynamic=True, and so is any float passed
    as an argument of the compiled function), which Dynamo cannot put in a graph ("torch.* op returned
    non-Tensor"), so fullgraph compilation fails. The same happens with automatic dynamic shapes when such a
    float changes between calls.
    """
    pc = (-20.0, -20.0, -3.0, 20.0, 20.0, 3.0)
    if how == "default_eps":

        def fn(feats, points, mats):
            return feature_sampling(feats, points, mats, (96, 160))[0].sum(-1)

        extra = ()
    else:

        def fn(feats, points, mats, pc_range):
            return feature_sampling(feats, points, mats, (96, 160), pc_range, eps=1e-5)[0].sum(-1)

        extra = (pc,)
    torch._dynamo.reset()
    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True, dynamic=True)
    _check_compiled_across_query_counts(compiled, fn, extra)


@pytest.mark.slow
def test_torch_compile_inductor():
    """The default backend. Cold compilation takes ~35 s on 2 cores (~4 s with a warm inductor cache)."""
    problem = op.random_rig_problem(
        seed=24, Q=6, P=2, C=4, weights="6d", normalised=True, visible=0.8, dtype=F32
    )
    (out, mask, grads), (c_out, c_mask, c_grads) = _compiled_run("inductor", problem)
    assert torch.equal(mask, c_mask)
    torch.testing.assert_close(c_out, out, rtol=0, atol=0)
    for g, cg in zip(grads, c_grads, strict=True):
        torch.testing.assert_close(cg, g, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------------------
# 5. Determinism: tests/ops/test_determinism.py (bitwise, runs and 1 / 2 / 3 / 5 threads)
# ---------------------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------------------
# 6. Argument validation
# ---------------------------------------------------------------------------------------------------------
def _valid_kwargs():
    problem = op.random_rig_problem(seed=30, B=2, Q=3, P=2, n_cams=2, C=4, weights="6d", G=2, dtype=F64)
    kw = problem.kwargs()
    kw["pc_range"] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    return kw


def _set_level(kw, level, value):
    kw["feats"][level] = value


BAD_ARGS = {
    # name: (mutation of the valid kwargs, exception type, pattern naming the argument)
    "feats_rank_4": (lambda kw: _set_level(kw, 0, kw["feats"][0][0]), ValueError, r"feats\[0\]"),
    "feats_rank_6": (lambda kw: _set_level(kw, 1, kw["feats"][1][None]), ValueError, r"feats\[1\]"),
    "feats_B_mismatch": (lambda kw: _set_level(kw, 1, kw["feats"][1][:1]), ValueError, r"feats\[1\]"),
    "feats_N_mismatch": (lambda kw: _set_level(kw, 1, kw["feats"][1][:, :1]), ValueError, r"feats\[1\]"),
    "feats_C_mismatch": (lambda kw: _set_level(kw, 2, kw["feats"][2][:, :, :2]), ValueError, r"feats\[2\]"),
    "feats_empty_H": (lambda kw: _set_level(kw, 1, kw["feats"][1][..., :0, :]), ValueError, r"feats\[1\]"),
    "feats_empty_W": (lambda kw: _set_level(kw, 0, kw["feats"][0][..., :0]), ValueError, r"feats\[0\]"),
    "feats_dtype_mix": (lambda kw: _set_level(kw, 1, kw["feats"][1].float()), TypeError, r"feats\[1\]"),
    "feats_int": (lambda kw: kw.update(feats=[f.long() for f in kw["feats"]]), TypeError, r"feats\[0\]"),
    "feats_int_level": (lambda kw: _set_level(kw, 2, kw["feats"][2].int()), TypeError, r"feats\[2\]"),
    "feats_half": (lambda kw: kw.update(feats=[f.half() for f in kw["feats"]]), TypeError, r"feats\[0\]"),
    "feats_not_tensor": (lambda kw: _set_level(kw, 1, kw["feats"][1].tolist()), TypeError, r"feats\[1\]"),
    "feats_empty_list": (lambda kw: kw.update(feats=[]), ValueError, r"feats"),
    "feats_bare_tensor": (lambda kw: kw.update(feats=kw["feats"][0]), TypeError, r"feats"),
    "feats_device_mix": (lambda kw: _set_level(kw, 1, kw["feats"][1].to("meta")), ValueError, r"feats\[1\]"),
    "points_rank_2": (
        lambda kw: kw.update(reference_points=kw["reference_points"][0, 0]),
        ValueError,
        r"reference_points",
    ),
    "points_rank_5": (
        lambda kw: kw.update(reference_points=kw["reference_points"][None]),
        ValueError,
        r"reference_points",
    ),
    "points_last_dim": (
        lambda kw: kw.update(reference_points=kw["reference_points"][..., :2]),
        ValueError,
        r"reference_points",
    ),
    "points_B": (
        lambda kw: kw.update(reference_points=kw["reference_points"][:1]),
        ValueError,
        r"reference_points",
    ),
    "points_dtype": (
        lambda kw: kw.update(reference_points=kw["reference_points"].float()),
        TypeError,
        r"reference_points",
    ),
    "points_int": (
        lambda kw: kw.update(reference_points=kw["reference_points"].long()),
        TypeError,
        r"reference_points",
    ),
    "points_not_tensor": (
        lambda kw: kw.update(reference_points=kw["reference_points"].tolist()),
        TypeError,
        r"reference_points",
    ),
    "points_device": (
        lambda kw: kw.update(reference_points=kw["reference_points"].to("meta")),
        ValueError,
        r"reference_points",
    ),
    "lidar2img_rank_3": (lambda kw: kw.update(lidar2img=kw["lidar2img"][0]), ValueError, r"lidar2img"),
    "lidar2img_3x4": (lambda kw: kw.update(lidar2img=kw["lidar2img"][..., :3, :]), ValueError, r"lidar2img"),
    "lidar2img_N": (lambda kw: kw.update(lidar2img=kw["lidar2img"][:, :1]), ValueError, r"lidar2img"),
    "lidar2img_B": (lambda kw: kw.update(lidar2img=kw["lidar2img"][:1]), ValueError, r"lidar2img"),
    "lidar2img_dtype": (lambda kw: kw.update(lidar2img=kw["lidar2img"].float()), TypeError, r"lidar2img"),
    "lidar2img_int": (lambda kw: kw.update(lidar2img=kw["lidar2img"].int()), TypeError, r"lidar2img"),
    "lidar2img_device": (
        lambda kw: kw.update(lidar2img=kw["lidar2img"].to("meta")),
        ValueError,
        r"lidar2img",
    ),
    "weights_G_not_dividing": (
        lambda kw: kw.update(weights=kw["weights"][..., :1].expand(2, 3, 2, 2, 3, 3)),
        ValueError,
        r"weights",
    ),
    "weights_L": (lambda kw: kw.update(weights=kw["weights"][:, :, :, :, :1]), ValueError, r"weights"),
    "weights_Q": (lambda kw: kw.update(weights=kw["weights"][:, :1]), ValueError, r"weights"),
    "weights_N": (lambda kw: kw.update(weights=kw["weights"][:, :, :1]), ValueError, r"weights"),
    "weights_P": (lambda kw: kw.update(weights=kw["weights"][:, :, :, :1]), ValueError, r"weights"),
    "weights_G0": (lambda kw: kw.update(weights=kw["weights"][..., :0]), ValueError, r"weights"),
    "weights_rank_4": (lambda kw: kw.update(weights=kw["weights"][..., 0, 0]), ValueError, r"weights"),
    "weights_rank_7": (lambda kw: kw.update(weights=kw["weights"][..., None]), ValueError, r"weights"),
    "weights_dtype": (lambda kw: kw.update(weights=kw["weights"].float()), TypeError, r"weights"),
    "weights_int": (lambda kw: kw.update(weights=kw["weights"].long()), TypeError, r"weights"),
    "weights_bool": (lambda kw: kw.update(weights=kw["weights"] > 0), TypeError, r"weights"),
    "weights_device": (lambda kw: kw.update(weights=kw["weights"].to("meta")), ValueError, r"weights"),
    "image_size_zero": (lambda kw: kw.update(image_size=(0, 160)), ValueError, r"image_size"),
    "image_size_negative": (lambda kw: kw.update(image_size=(96, -160)), ValueError, r"image_size"),
    "image_size_nan": (lambda kw: kw.update(image_size=(math.nan, 160)), ValueError, r"image_size"),
    "image_size_inf": (lambda kw: kw.update(image_size=(96, math.inf)), ValueError, r"image_size"),
    "image_size_len1": (lambda kw: kw.update(image_size=(96,)), ValueError, r"image_size"),
    "image_size_len3": (lambda kw: kw.update(image_size=(96, 160, 3)), ValueError, r"image_size"),
    "image_size_scalar": (lambda kw: kw.update(image_size=96), ValueError, r"image_size"),
    "image_size_str": (lambda kw: kw.update(image_size="96"), ValueError, r"image_size"),
    "image_size_bool": (lambda kw: kw.update(image_size=(True, 160)), TypeError, r"image_size"),
    "pc_range_len5": (lambda kw: kw.update(pc_range=(0, 0, 0, 1, 1)), ValueError, r"pc_range"),
    "pc_range_len7": (lambda kw: kw.update(pc_range=(0, 0, 0, 1, 1, 1, 1)), ValueError, r"pc_range"),
    "pc_range_x_equal": (lambda kw: kw.update(pc_range=(1, 0, 0, 1, 1, 1)), ValueError, r"pc_range"),
    "pc_range_z_reversed": (lambda kw: kw.update(pc_range=(0, 0, 3, 1, 1, -3)), ValueError, r"pc_range"),
    "pc_range_nan": (lambda kw: kw.update(pc_range=(0, 0, math.nan, 1, 1, 1)), ValueError, r"pc_range"),
    "pc_range_inf": (lambda kw: kw.update(pc_range=(-math.inf, 0, 0, 1, 1, 1)), ValueError, r"pc_range"),
    "pc_range_str": (lambda kw: kw.update(pc_range=(0, 0, 0, 1, 1, "1")), ValueError, r"pc_range"),
    "eps_zero": (lambda kw: kw.update(eps=0.0), ValueError, r"eps"),
    "eps_negative": (lambda kw: kw.update(eps=-1e-5), ValueError, r"eps"),
    "eps_nan": (lambda kw: kw.update(eps=math.nan), ValueError, r"eps"),
    "eps_inf": (lambda kw: kw.update(eps=math.inf), ValueError, r"eps"),
    "eps_str": (lambda kw: kw.update(eps="1e-5"), TypeError, r"eps"),
}


@pytest.mark.parametrize("case", list(BAD_ARGS))
def test_bad_arguments_raise(case):
    mutate, exc, pattern = BAD_ARGS[case]
    kw = _valid_kwargs()
    feature_sampling(**kw)  # the unmutated arguments are valid
    mutate(kw)
    with pytest.raises(exc, match=pattern):
        feature_sampling(**kw)
    with pytest.raises(exc, match=pattern):  # the reference validates identically
        reference.feature_sampling(**kw)


HUGE = 10**400  # too large for a float; its repr has 401 digits


@pytest.mark.parametrize(
    ("change", "name"),
    [
        (dict(pc_range=(0, 0, 0, 1, 1, HUGE)), "pc_range[5]"),
        (dict(pc_range=tuple(range(500))), "pc_range"),
        (dict(eps=HUGE), "eps"),
        (dict(image_size=(HUGE, 8)), "image_size[0] (H_img)"),
        (dict(image_size=list(range(500))), "image_size"),
    ],
)
def test_huge_scalars_are_refused_in_one_short_line(change, name):
    """A value of hundreds of digits or items is named and shown in brief (issue #27, item 9), not as ``inf``
    or in full."""
    kw = _valid_kwargs()
    kw.update(change)
    for fn in (feature_sampling, reference.feature_sampling):
        with pytest.raises(ValueError) as error:
            fn(**kw)
        message = str(error.value)
        assert message.startswith(f"{name}: expected ") and "\n" not in message
        assert len(message) < 200 and " inf" not in message


@pytest.mark.parametrize("case", list(BAD_ARGS))
def test_bad_arguments_read_the_same_on_every_path(case, monkeypatch):
    """A plain CPU call leaves its tensor checks to the C++ op, the reference chain and the fake kernels make
    them in Python (_validation.check_tensors): the same exception, word for word."""
    mutate, exc, _ = BAD_ARGS[case]
    kw = _valid_kwargs()
    mutate(kw)
    with pytest.raises(exc) as python_error:
        reference.feature_sampling(**kw)
    if detr3d_ops._plain_cpu_call(kw["feats"], kw["reference_points"], kw["lidar2img"], kw["weights"]):

        def python_checks_ran(*args):
            raise AssertionError("a plain CPU call ran the Python tensor checks")

        monkeypatch.setattr(detr3d_ops._validation, "check_tensors", python_checks_ran)
    with pytest.raises(exc) as public_error:
        feature_sampling(**kw)
    assert str(public_error.value) == str(python_error.value)


def test_most_bad_arguments_reach_the_op_checks():
    """The comparison above means something: most of its cases are plain CPU calls, checked by the C++ op."""
    plain = 0
    for mutate, _, _ in BAD_ARGS.values():
        kw = _valid_kwargs()
        mutate(kw)
        plain += detr3d_ops._plain_cpu_call(
            kw["feats"], kw["reference_points"], kw["lidar2img"], kw["weights"]
        )
    assert plain >= 40, plain


def test_raw_op_takes_both_point_and_weight_forms():
    """(B, Q, 3) points and (B, Q, N, P, L) weights are (B, Q, 1, 3) points and (B, Q, N, P, L, 1) weights to
    the op (the same memory): same outputs, and each gradient comes back in its input's form."""
    problem = op.random_rig_problem(seed=17, Q=8, C=4, weights="5d", visible=0.7, dtype=F64)
    feats, points, mats, h, w, pc, weights, eps = problem.raw_args()
    assert points.dim() == 3 and weights.dim() == 5
    results = []
    for p, wt in ((points, weights), (points[:, :, None], weights[..., None])):
        out, mask = RAW(feats, p, mats, h, w, pc, wt, eps)
        grad_out = torch.linspace(-1, 1, out.numel(), dtype=F64).reshape(out.shape)
        grads = RAW_BACKWARD(grad_out, feats, p, mats, h, w, pc, wt, eps, [True] * 4)
        assert grads[1].shape == p.shape and grads[3].shape == wt.shape
        results.append((out, mask, *grads[0], grads[1].flatten(), grads[2], grads[3].flatten()))
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


def _raw_valid():
    problem = op.random_rig_problem(seed=31, B=2, Q=3, P=2, n_cams=2, C=4, weights="6d", G=2, dtype=F64)
    return list(problem.raw_args())


def _raw_set(i, fn):
    def mutate(a):
        a[i] = fn(a)

    return mutate


def _raw_level(level, fn):
    def mutate(a):
        a[0] = list(a[0])
        a[0][level] = fn(a[0][level])

    return mutate


RAW_BAD = {
    "feats_empty": (_raw_set(0, lambda a: []), ValueError, r"feats"),
    "feats_rank_4": (_raw_level(0, lambda f: f[0]), ValueError, r"feats\[0\]"),
    "feats_rank_4_level1": (_raw_level(1, lambda f: f[0]), ValueError, r"feats\[1\]"),
    "feats_C": (_raw_level(1, lambda f: f[:, :, :3]), ValueError, r"feats\[1\]"),
    "feats_B": (_raw_level(2, lambda f: f[:1]), ValueError, r"feats\[2\]"),
    "feats_empty_H": (_raw_level(1, lambda f: f[..., :0, :]), ValueError, r"feats\[1\]"),
    "feats_dtype_mix": (_raw_level(1, lambda f: f.float()), TypeError, r"feats\[1\]"),
    "feats_int": (_raw_set(0, lambda a: [f.long() for f in a[0]]), TypeError, r"feats\[0\]"),
    "points_rank_2": (_raw_set(1, lambda a: a[1][:, :, 0, 0]), ValueError, r"reference_points"),
    "points_rank_5": (_raw_set(1, lambda a: a[1][None]), ValueError, r"reference_points"),
    "points_last_dim": (_raw_set(1, lambda a: a[1][..., :2]), ValueError, r"reference_points"),
    "points_B": (_raw_set(1, lambda a: a[1][:1]), ValueError, r"reference_points"),
    "points_dtype": (_raw_set(1, lambda a: a[1].float()), TypeError, r"reference_points"),
    "lidar2img_3x4": (_raw_set(2, lambda a: a[2][..., :3, :]), ValueError, r"lidar2img"),
    "lidar2img_N": (_raw_set(2, lambda a: a[2][:, :1]), ValueError, r"lidar2img"),
    "lidar2img_rank": (_raw_set(2, lambda a: a[2][0]), ValueError, r"lidar2img"),
    "lidar2img_dtype": (_raw_set(2, lambda a: a[2].float()), TypeError, r"lidar2img"),
    "weights_rank_4": (_raw_set(6, lambda a: a[6][..., 0, 0]), ValueError, r"weights"),
    "weights_G3": (_raw_set(6, lambda a: a[6][..., :1].expand(*a[6].shape[:5], 3)), ValueError, r"weights"),
    "weights_G0": (_raw_set(6, lambda a: a[6][..., :0]), ValueError, r"weights"),
    "weights_L": (_raw_set(6, lambda a: a[6][:, :, :, :, :1]), ValueError, r"weights"),
    "weights_P": (_raw_set(6, lambda a: a[6][:, :, :, :1]), ValueError, r"weights"),
    "weights_dtype": (_raw_set(6, lambda a: a[6].float()), TypeError, r"weights"),
    "image_height_zero": (_raw_set(3, lambda a: 0.0), ValueError, r"image_height"),
    "image_width_nan": (_raw_set(4, lambda a: math.nan), ValueError, r"image_width"),
    "image_width_negative": (_raw_set(4, lambda a: -3.0), ValueError, r"image_width"),
    "pc_range_len5": (_raw_set(5, lambda a: [0.0, 0, 0, 1, 1]), ValueError, r"pc_range"),
    "pc_range_nan": (_raw_set(5, lambda a: [0.0, 0, 0, 1, math.nan, 1]), ValueError, r"pc_range"),
    "eps_zero": (_raw_set(7, lambda a: 0.0), ValueError, r"eps"),
    "eps_inf": (_raw_set(7, lambda a: math.inf), ValueError, r"eps"),
}


@pytest.mark.parametrize("case", list(RAW_BAD))
def test_raw_op_bad_arguments_raise(case):
    mutate, exc, pattern = RAW_BAD[case]
    args = _raw_valid()
    RAW(*args)
    mutate(args)
    with pytest.raises(exc, match=pattern):
        RAW(*args)
    grad_out = torch.zeros(2, 3, 4, dtype=F64)
    with pytest.raises(exc, match=pattern):
        RAW_BACKWARD(grad_out, *args, [True, True, True, True])


@pytest.mark.parametrize(
    "grad_out, exc",
    [
        (torch.zeros(2, 3, 5, dtype=F64), ValueError),
        (torch.zeros(2, 4, 4, dtype=F64), ValueError),
        (torch.zeros(2, 3, 4, 1, dtype=F64), ValueError),
        (torch.zeros(6, 4, dtype=F64), ValueError),
        (torch.zeros(2, 3, 4, dtype=F32), TypeError),
    ],
)
def test_raw_backward_bad_grad_out_raises(grad_out, exc):
    with pytest.raises(exc, match="grad_out"):
        RAW_BACKWARD(grad_out, *_raw_valid(), [True, True, True, True])


@pytest.mark.parametrize("moved", [0, 1, 2, 6])
def test_raw_op_mixed_devices_raise(moved):
    args = _raw_valid()
    args[moved] = [f.to("meta") for f in args[0]] if moved == 0 else args[moved].to("meta")
    with pytest.raises(ValueError, match="device"):
        RAW(*args)


# ---------------------------------------------------------------------------------------------------------
# 7. Device fallback
# ---------------------------------------------------------------------------------------------------------
def test_non_cpu_device_runs_the_reference(monkeypatch):
    problem = op.random_rig_problem(seed=40, B=2, Q=5, P=2, C=4, weights="6d", visible=0.7, dtype=F32)
    calls = []
    original = reference._sample

    def spy(args):
        calls.append(args.feats[0].device)
        return original(args)

    monkeypatch.setattr(reference, "_sample", spy)
    meta = problem.with_tensors([t.to("meta").requires_grad_(True) for t in problem.tensors()])
    with _OpLog() as log:
        out, mask = detr3d_ops.feature_sampling(**meta.kwargs())
    assert calls == [torch.device("meta")]
    assert not any("detr3d_ops" in str(func) for func, _ in log.calls)
    assert out.device.type == "meta" and out.shape == (2, 5, 4) and out.dtype == F32
    assert mask.device.type == "meta" and mask.shape == (2, 5, 4, 2) and mask.dtype == torch.bool
    grads = torch.autograd.grad(out.sum(), meta.tensors())
    assert [g.shape for g in grads] == [t.shape for t in meta.tensors()]
    # the CPU path does not go through the reference
    calls.clear()
    detr3d_ops.feature_sampling(**problem.kwargs())
    assert calls == []


# ---------------------------------------------------------------------------------------------------------
# 8. Layout equivalence
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("weights", ["none", "5d", "6d"])
@pytest.mark.parametrize("P", [None, 3], ids=["P1", "P3"])
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_layouts_agree(dtype, P, weights):
    problem = op.rig_problem(scale=0.125, Q=100, P=P, C=32, weights=weights, G=4, dtype=dtype)
    results = {layout: evaluate(feature_sampling, problem, layout) for layout in op.ALL_LAYOUTS}
    base = results["nchw"]
    tol = 1e-6 if dtype == F32 else 1e-12
    for layout, (out, mask, grads) in results.items():
        assert torch.equal(mask, base[1]), layout
        torch.testing.assert_close(out, base[0], rtol=tol, atol=tol, msg=lambda m, la=layout: f"{la}: {m}")
        for g, bg in zip(grads, base[2], strict=True):
            scale = bg.abs().max().item()
            torch.testing.assert_close(
                g, bg, rtol=tol, atol=tol * scale, msg=lambda m, la=layout: f"{la}: {m}"
            )
    # P = 1: every output element is summed in the same order in both kernels, so the bits agree.
    if P is None:
        for layout in op.ALL_LAYOUTS:
            assert torch.equal(results[layout][0], base[0]), f"{layout}: not bit-identical to NCHW"
