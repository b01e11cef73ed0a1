"""The path that tensors off the CPU take (CUDA, ...): the reference chain behind the same public call.

`detr3d_ops.feature_sampling` sends tensors on a device without fused kernels to `reference._sample`. These tests
run that path on CPU tensors by making the routing predicate (`detr3d_ops._has_fused_kernels`) say "no kernels
here", so the public function's argument handling, SharedFeatures handling, autocast and autograd run exactly as
for a CUDA user, and compare its values and gradients with the fused CPU op and with the original DETR3D chain
(tests/original_detr3d.py). On a machine with a GPU the real CUDA path is compared too.
"""

from __future__ import annotations

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch
from original_detr3d import feature_sampling as original_feature_sampling  # tests/ is on sys.path
from torch.utils._python_dispatch import TorchDispatchMode

import detr3d_ops
from detr3d_ops import SharedFeatures, feature_sampling, reference

F32, F64 = torch.float32, torch.float64
ROUTE = detr3d_ops._has_fused_kernels  # the real predicate


class _FusedOpCalls(TorchDispatchMode):
    """Counts calls of the fused C++ ops."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += "detr3d_ops" in str(func)
        return func(*args, **(kwargs or {}))


@pytest.fixture
def off_cpu_route(monkeypatch):
    """CPU tensors take the non-CPU route; yields the devices the reference chain saw."""
    seen = []
    original = reference._sample

    def spy(args):
        seen.append(args.feats[0].device.type)
        return original(args)

    monkeypatch.setattr(detr3d_ops, "_has_fused_kernels", lambda device: False)
    monkeypatch.setattr(reference, "_sample", spy)
    return seen


def _run(problem: op.Problem, fn=feature_sampling, shared: bool = False, calls: int = 1):
    """(outputs of the first call, mask, gradients wrt every tensor) of ``calls`` calls on the same levels."""
    leaves = problem.leaves()
    kwargs = leaves.kwargs()
    if shared:
        kwargs["feats"] = SharedFeatures(kwargs["feats"])
    loss, first = 0, None
    gen = torch.Generator().manual_seed(1)
    for k in range(calls):
        kwargs["reference_points"] = leaves.reference_points * (1 - 0.03 * k)  # each layer its own points
        out, mask = fn(**kwargs)
        if first is None:
            first = (out.detach(), mask)
        weight = torch.randn(out.shape, generator=gen, dtype=F64).to(out.device, out.dtype)
        loss = loss + (out * weight).sum()
    grads = torch.autograd.grad(loss, leaves.tensors())
    return first[0], first[1], grads


def _assert_close(got, expected, dtype):
    tol = 1e-5 if dtype == F32 else 1e-10
    out, mask, grads = got
    ref_out, ref_mask, ref_grads = expected
    assert torch.equal(mask, ref_mask)
    torch.testing.assert_close(out, ref_out, rtol=tol, atol=tol)
    for g, r in zip(grads, ref_grads, strict=True):
        scale = max(r.abs().max().item(), 1e-3)
        torch.testing.assert_close(g, r, rtol=10 * tol, atol=10 * tol * scale)


CASES = {
    "average_3d_points": lambda dt: op.random_rig_problem(seed=60, Q=12, C=4, visible=0.7, dtype=dt),
    "5d_weights_pc_range": lambda dt: op.random_rig_problem(
        seed=61, Q=10, P=2, C=4, weights="5d", normalised=True, visible=0.7, dtype=dt
    ),
    "6d_groups_b2_channels_last": lambda dt: op.relayout(
        op.random_rig_problem(seed=62, B=2, Q=8, P=3, C=8, weights="6d", G=4, visible=0.7, dtype=dt),
        "channels_last",
    ),
    "border": lambda dt: op.border_problem(dt, weights="6d"),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("dtype", [F32, F64], ids=["f32", "f64"])
def test_off_cpu_route_matches_the_fused_op(case, dtype, off_cpu_route, monkeypatch):
    problem = CASES[case](dtype)
    with _FusedOpCalls() as fused:
        got = _run(problem)
    assert off_cpu_route == ["cpu"] and fused.count == 0, "the call did not take the off-CPU route"
    monkeypatch.setattr(detr3d_ops, "_has_fused_kernels", ROUTE)
    with _FusedOpCalls() as fused:
        expected = _run(problem)
    assert off_cpu_route == ["cpu"] and fused.count > 0
    _assert_close(got, expected, dtype)


@pytest.mark.parametrize("channels_last", [False, True])
def test_off_cpu_route_with_shared_features(channels_last, off_cpu_route, monkeypatch):
    """Three calls on SharedFeatures: off the CPU they are plain autograd on the wrapped tensors."""
    problem = op.random_rig_problem(seed=63, Q=10, P=2, C=8, weights="6d", G=2, normalised=True, dtype=F64)
    problem = op.relayout(problem, "channels_last" if channels_last else "nchw")
    got = _run(problem, shared=True, calls=3)
    assert off_cpu_route == ["cpu"] * 3
    monkeypatch.setattr(detr3d_ops, "_has_fused_kernels", ROUTE)
    expected = _run(problem, shared=True, calls=3)  # the fused op with its shared gradient buffer
    _assert_close(got, expected, F64)


def test_off_cpu_route_matches_the_original_chain(off_cpu_route):
    """Against the original DETR3D feature_sampling + the attention-weighted sum of Detr3DCrossAtten, values and
    gradients (P = 1, normalised points, the original's eps)."""
    problem = op.rig_problem(scale=0.125, Q=60, C=6, weights="5d", normalised=True, dtype=F64)
    got = _run(problem)
    assert off_cpu_route == ["cpu"]

    def original(feats, reference_points, lidar2img, image_size, pc_range, weights, eps):
        assert eps == 1e-5  # the original's constant
        _, sampled, mask = original_feature_sampling(feats, reference_points, pc_range, lidar2img, image_size)
        w = weights.permute(0, 3, 1, 2, 4).unsqueeze(
            4
        )  # (B, 1, Q, N, 1, L): the original's attention weights
        out = (torch.nan_to_num(sampled) * (w * mask)).sum(-1).sum(-1).sum(-1)  # (B, C, Q)
        return out.transpose(1, 2), mask[:, 0, :, :, :, 0]  # (B, Q, N, P = 1)

    _assert_close(got, _run(problem, fn=original), F64)


def test_off_cpu_route_under_autocast(off_cpu_route):
    """bfloat16 inputs under CPU autocast are computed in float32 on both routes; gradients in bfloat16."""
    problem = op.random_rig_problem(seed=64, Q=8, P=2, C=4, weights="6d", visible=0.7, dtype=F32).to(
        torch.bfloat16
    )
    leaves = problem.leaves()
    results = []
    for fused in (False, True):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(detr3d_ops, "_has_fused_kernels", lambda device, fused=fused: fused)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                out, mask = feature_sampling(**leaves.kwargs())
            assert out.dtype == F32
            grads = torch.autograd.grad(out.sum(), leaves.tensors())
            assert all(g.dtype == torch.bfloat16 for g in grads)
            results.append((out.detach(), mask, grads))
    assert off_cpu_route == ["cpu"]
    torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-5, atol=1e-5)
    assert torch.equal(results[0][1], results[1][1])
    for a, b in zip(results[0][2], results[1][2], strict=True):
        torch.testing.assert_close(
            a.float(), b.float(), rtol=2e-2, atol=2e-2 * max(b.abs().max().item(), 1e-3)
        )


def test_off_cpu_route_checks_arguments(off_cpu_route):
    kwargs = op.random_rig_problem(seed=65, Q=4, C=4, weights="6d", dtype=F64).kwargs()
    kwargs["pc_range"] = (1.0, -1.0, -1.0, -1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="pc_range: expected x_min < x_max"):
        feature_sampling(**kwargs)
    assert off_cpu_route == []


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("shared", [False, True])
def test_cuda_matches_the_fused_cpu_op(shared):
    problem = op.random_rig_problem(
        seed=66, B=2, Q=10, P=2, C=8, weights="6d", G=2, normalised=True, dtype=F64
    )
    expected = _run(problem, shared=shared, calls=2)
    cuda = problem.with_tensors([t.cuda() for t in problem.tensors()])
    out, mask, grads = _run(cuda, shared=shared, calls=2)
    assert out.device.type == "cuda" and all(g.device.type == "cuda" for g in grads)
    _assert_close((out.cpu(), mask.cpu(), [g.cpu() for g in grads]), expected, F64)
