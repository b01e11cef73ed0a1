"""Bitwise determinism of detr3d_ops.feature_sampling: the output, the mask and every gradient (features,
points, matrices, weights) are the same bits on every run and for 1, 2, 3 and 5 threads.

The kernels give every output element one owning task and sum in a fixed order
(csrc/feature_sampling_kernel.cpp), so the partition of the work between threads must not show in any bit.
The machine has 2 cores: 3 and 5 threads oversubscribe it, which is the point: each thread count cuts the
work into other task ranges, and oversubscribed threads interleave differently on every run. With B = 2,
2 threads split most regions exactly at the batch boundary, where a racy scatter finds no collisions; 3 and
5 threads cut inside a batch element. Covered: float32 and float64, the masked average, per-level weights
and grouped weights (G > 1), NCHW and channels-last features, and the SharedFeatures path (several calls
scattering into one feature-gradient buffer).

The problem is big enough that every parallel region of the kernels is split: at::parallel_for runs a region
on the calling thread below kMinParallelWork = 2^15 multiply-adds (grain_for), and the fewest tasks of any
region are the NCHW forward's B x ceil(C / kPlaneChunk) = 8 (b, channel chunk) tasks, which 2, 3 and 5
threads cut differently (4 + 4, 3 + 3 + 2, 2 + 2 + 2 + 2); the other regions have hundreds to thousands.
`test_the_problem_is_split_between_threads` keeps the problem above those sizes.
"""

from __future__ import annotations

import functools
import math

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch

from detr3d_ops import SharedFeatures, feature_sampling

F32, F64 = torch.float32, torch.float64
THREADS = (1, 2, 3, 5, 5)  # compared with the first; 5 twice: run-to-run at the same count
B, Q, P, C, G = 2, 512, 2, 64, 4
WEIGHTS = {"average": "none", "per_level": "5d", "grouped": "6d"}  # 6d with G = 4 groups of 16 channels
LAYERS = 3  # SharedFeatures: calls sampling the same levels, as decoder layers do

# Constants of csrc/feature_sampling_kernel.cpp the problem size is chosen against (see the module docstring).
MIN_PARALLEL_WORK = 2**15
PLANE_CHUNK = 16


@functools.cache
def _problem(dtype: torch.dtype, weights: str) -> op.Problem:
    """The nuScenes rig at 1/8 scale (4 FPN levels, 6 cameras); 60% of the points placed in view."""
    return op.rig_problem(
        scale=0.125, B=B, Q=Q, P=P, C=C, weights=WEIGHTS[weights], G=G, visible=0.6, dtype=dtype, seed=7
    )


def _leaves(problem: op.Problem, layout: str) -> op.Problem:
    """Fresh leaves requiring grad, the features in ``layout``: their gradients are the op's own tensors."""
    leaves = op.relayout(problem, layout).tensors()
    return problem.with_tensors([t.detach().clone(memory_format=torch.preserve_format) for t in leaves])


def _grad_outputs(shape: torch.Size, dtype: torch.dtype, count: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(11)
    return [torch.randn(shape, generator=gen, dtype=F64).to(dtype) for _ in range(count)]


def _plain_run(problem: op.Problem, layout: str) -> list[torch.Tensor]:
    """out, mask and the gradients of every input of one call."""
    leaves = _leaves(problem, layout)
    tensors = [t.requires_grad_() for t in leaves.tensors()]
    out, mask = feature_sampling(**leaves.kwargs())
    (grad_out,) = _grad_outputs(out.shape, out.dtype, 1)
    grads = torch.autograd.grad(out, tensors, grad_out)
    return [out.detach(), mask, *grads]


def _shared_run(problem: op.Problem, layout: str) -> list[torch.Tensor]:
    """LAYERS calls on one SharedFeatures (other points per call): every output, mask and input gradient."""
    leaves = _leaves(problem, layout)
    tensors = [t.requires_grad_() for t in leaves.tensors()]
    shared = SharedFeatures(leaves.feats)
    kwargs = leaves.kwargs()
    outs, masks = [], []
    for layer in range(LAYERS):
        kwargs.update(feats=shared, reference_points=leaves.reference_points * (0.96 + 0.02 * layer))
        out, mask = feature_sampling(**kwargs)
        outs.append(out)
        masks.append(mask)
    grad_outs = _grad_outputs(outs[0].shape, outs[0].dtype, LAYERS)
    torch.autograd.backward(outs, grad_outs)
    return [*(o.detach() for o in outs), *masks, *(t.grad for t in tensors)]


def _across_threads(run) -> list[list[torch.Tensor]]:
    old = torch.get_num_threads()
    results = []
    try:
        for threads in THREADS:
            torch.set_num_threads(threads)
            results.append(run())
    finally:
        torch.set_num_threads(old)
    assert torch.get_num_threads() == old
    return results


_SAME_SIZE_INT = {torch.float32: torch.int32, torch.float64: torch.int64, torch.bool: torch.bool}


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The raw bits: NaN payloads and the sign of zero count, NaN equals the same NaN."""
    return t.view(_SAME_SIZE_INT[t.dtype])


def _assert_bitwise_equal(results: list[list[torch.Tensor]], names: list[str]) -> None:
    first = results[0]
    assert len(first) == len(names)
    for threads, other in zip(THREADS[1:], results[1:], strict=True):
        for name, a, b in zip(names, first, other, strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype, name
            if not torch.equal(_bits(a), _bits(b)):
                differ = int((_bits(a) != _bits(b)).sum())
                pytest.fail(f"{name}: {differ} of {a.numel()} elements differ at {threads} threads")


def _assert_nontrivial(result: list[torch.Tensor], names: list[str]) -> None:
    """Every result carries real values (all-zero gradients would make the comparison vacuous)."""
    for name, t in zip(names, result, strict=True):
        if t.dtype != torch.bool:
            assert (t != 0).float().mean() > 0.05, f"{name}: (almost) all zero"


def _names(problem: op.Problem, outputs: list[str]) -> list[str]:
    inputs = [f"grad feats[{i}]" for i in range(len(problem.feats))] + ["grad reference_points"]
    inputs += ["grad lidar2img"] + (["grad weights"] if problem.weights is not None else [])
    return outputs + inputs


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize("weights", list(WEIGHTS))
@pytest.mark.parametrize("dtype", [F32, F64], ids=["f32", "f64"])
def test_outputs_and_gradients_are_bitwise_identical_across_threads(dtype, weights, layout):
    problem = _problem(dtype, weights)
    results = _across_threads(lambda: _plain_run(problem, layout))
    names = _names(problem, ["out", "mask"])
    _assert_nontrivial(results[0], names)
    _assert_bitwise_equal(results, names)


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize("dtype", [F32, F64], ids=["f32", "f64"])
def test_shared_features_gradients_are_bitwise_identical_across_threads(dtype, layout):
    problem = _problem(dtype, "grouped")
    results = _across_threads(lambda: _shared_run(problem, layout))
    names = _names(problem, [f"out {i}" for i in range(LAYERS)] + [f"mask {i}" for i in range(LAYERS)])
    _assert_nontrivial(results[0], names)
    _assert_bitwise_equal(results, names)


def test_the_problem_is_split_between_threads():
    """The sizes the module docstring relies on: every parallel region has enough work to be split."""
    problem = _problem(F32, "grouped")
    _, mask = feature_sampling(**problem.kwargs())
    taps = int(mask.sum()) * len(problem.feats)  # valid (b, q, n, p) times levels
    assert taps * C >= 8 * MIN_PARALLEL_WORK  # forward and backward kernels
    assert taps * (C // PLANE_CHUNK) >= MIN_PARALLEL_WORK  # the NCHW backward's per-chunk reduction
    fewest_tasks = B * math.ceil(C / PLANE_CHUNK)  # of any region: the NCHW forward's (b, channel chunk)
    assert fewest_tasks >= max(THREADS)
