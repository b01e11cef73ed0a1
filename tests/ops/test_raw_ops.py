"""The raw ops as a direct caller uses them: ``torch.ops.detr3d_ops.*`` without the Python wrapper.

opcheck (schema, fake kernels, autograd registration, torch.compile's AOT dispatch) on the backward op and the
mutating accumulate-gradient op; the C++ argument checks that SECURITY.md promises (pc_range ordering, the
gradient buffers' count, dtype, device, shape, strides and memory overlap); and a clear error, instead of a
silently missing term, when someone differentiates the op's gradients.
"""

from __future__ import annotations

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch

import detr3d_ops

F32, F64 = torch.float32, torch.float64
FORWARD = torch.ops.detr3d_ops.feature_sampling
BACKWARD = torch.ops.detr3d_ops.feature_sampling_backward
ACCUMULATE = torch.ops.detr3d_ops.feature_sampling_accumulate_grad
ALL = [True, True, True, True]

PROBLEMS = {
    "f64_average": lambda: op.random_rig_problem(seed=50, Q=4, P=2, C=4, visible=0.8, dtype=F64),
    "f64_6d_pc_range": lambda: op.random_rig_problem(
        seed=51, Q=4, P=2, C=4, weights="6d", G=2, normalised=True, visible=0.8, dtype=F64
    ),
    "f32_5d_channels_last": lambda: op.relayout(
        op.random_rig_problem(seed=52, Q=4, P=1, C=4, weights="5d", visible=0.8, dtype=F32), "channels_last"
    ),
}


def _args(case: str, requires_grad: bool = False) -> tuple[list, torch.Tensor]:
    """The forward op's positional arguments for ``case`` and a matching grad_out (B, Q, C)."""
    problem = PROBLEMS[case]()
    if requires_grad:
        problem = problem.with_tensors([t.detach().requires_grad_(True) for t in problem.tensors()])
    args = list(problem.raw_args())
    B, Q, _, _ = args[1].shape
    gen = torch.Generator().manual_seed(0)
    grad_out = torch.randn(B, Q, args[0][0].shape[2], generator=gen, dtype=args[1].dtype)
    return args, grad_out


# ---------------------------------------------------------------------------------------------------------
# opcheck
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "case, mask",
    [
        ("f64_average", ALL),
        ("f64_6d_pc_range", [False, True, False, True]),
        ("f32_5d_channels_last", ALL),
        ("f32_5d_channels_last", [True, False, False, False]),
    ],
)
def test_opcheck_backward(case, mask):
    args, grad_out = _args(case)
    torch.library.opcheck(BACKWARD.default, (grad_out, *args, mask))


@pytest.mark.parametrize("case", ["f64_6d_pc_range", "f32_5d_channels_last"])
def test_opcheck_backward_with_inputs_requiring_grad(case):
    """What autograd does with a backward under create_graph=True. The AOT check is left out: it differentiates
    the op's outputs, which raises by design (test_double_backward_raises)."""
    args, grad_out = _args(case, requires_grad=True)
    grad_out.requires_grad_(True)
    utils = ("test_schema", "test_autograd_registration", "test_faketensor")
    torch.library.opcheck(BACKWARD.default, (grad_out, *args, ALL), test_utils=utils)


@pytest.mark.parametrize(
    "case, requires_grad",
    [("f64_average", False), ("f64_6d_pc_range", True), ("f32_5d_channels_last", False)],
)
def test_opcheck_accumulate_grad(case, requires_grad):
    args, grad_out = _args(case, requires_grad)
    gen = torch.Generator().manual_seed(1)
    buffers = [torch.empty_like(f).normal_(generator=gen) for f in args[0]]  # the feats' strides
    torch.library.opcheck(ACCUMULATE.default, (buffers, grad_out, *args))


@pytest.mark.parametrize("case", list(PROBLEMS))
def test_accumulate_grad_adds_the_backward_feature_gradient(case):
    """Into zeros: the backward op's feature gradient, bit for bit (same kernel, same order); into values:
    those values plus it."""
    args, grad_out = _args(case)
    expected = BACKWARD(grad_out, *args, [True, False, False, False])[0]
    zeros = [torch.zeros_like(f) for f in args[0]]
    ACCUMULATE(zeros, grad_out, *args)
    for got, want in zip(zeros, expected, strict=True):
        assert got.stride() == want.stride() and torch.equal(got, want)
    start = [torch.full_like(f, 0.5) for f in args[0]]
    buffers = [s.clone() for s in start]
    ACCUMULATE(buffers, grad_out, *args)
    for got, s, want in zip(buffers, start, expected, strict=True):
        torch.testing.assert_close(got, s + want)


# ---------------------------------------------------------------------------------------------------------
# pc_range ordering (every op)
# ---------------------------------------------------------------------------------------------------------
def _call(which: str, args: list, grad_out: torch.Tensor) -> None:
    if which == "forward":
        FORWARD(*args)
    elif which == "backward":
        BACKWARD(grad_out, *args, ALL)
    else:
        ACCUMULATE([torch.zeros_like(f) for f in args[0]], grad_out, *args)


@pytest.mark.parametrize("which", ["forward", "backward", "accumulate"])
@pytest.mark.parametrize(
    "pc_range, axis",
    [
        ([1.0, -1.0, -1.0, -1.0, 1.0, 1.0], "x"),  # reversed
        ([-1.0, 2.0, -1.0, 1.0, 2.0, 1.0], "y"),  # empty
        ([-1.0, -1.0, 3.0, 1.0, 1.0, -3.0], "z"),
    ],
)
def test_pc_range_must_increase(which, pc_range, axis):
    args, grad_out = _args("f64_6d_pc_range")
    _call(which, args, grad_out)  # valid as given
    args[5] = pc_range
    with pytest.raises(ValueError, match=rf"pc_range: expected {axis}_min < {axis}_max"):
        _call(which, args, grad_out)


# ---------------------------------------------------------------------------------------------------------
# The gradient buffers of the accumulate op
# ---------------------------------------------------------------------------------------------------------
def _buffers(args: list) -> list[torch.Tensor]:
    return [torch.zeros_like(f) for f in args[0]]


def _replace(level: int, make):
    def mutate(buffers, args, grad_out):
        buffers[level] = make(buffers[level], args, grad_out)

    return mutate


def _carved(level: int, source: str, offset: int):
    """Buffer ``level`` (right shape and strides) starting ``offset`` elements before the end of another tensor,
    so that it overlaps that tensor's last ``offset`` elements."""

    def mutate(buffers, args, grad_out):
        tensors = {
            "grad_feats[0]": buffers[0],
            "feats[0]": args[0][0],
            "grad_out": grad_out,
            "reference_points": args[1],
            "lidar2img": args[2],
            "weights": args[6],
        }
        target = tensors[source]
        # one storage: the target (its values copied), then the buffer from `offset` elements before its end
        g = buffers[level]
        storage = torch.zeros(target.numel() + g.numel(), dtype=g.dtype)
        moved = storage[: target.numel()].view(target.shape).copy_(target)
        carved = storage.as_strided(g.shape, g.stride(), target.numel() - offset)
        if source == "grad_feats[0]":
            buffers[0] = moved
        elif source == "feats[0]":
            args[0] = [moved, *args[0][1:]]
        elif source == "grad_out":
            grad_out.set_(moved)
        else:
            args[{"reference_points": 1, "lidar2img": 2, "weights": 6}[source]] = moved
        buffers[level] = carved

    return mutate


def _same_buffer_twice(buffers, args, grad_out):
    """Levels 0 and 1 of one shape, one tensor passed as both buffers."""
    args[0] = [args[0][0], args[0][0].clone(), *args[0][2:]]
    buffers[1] = buffers[0]


def _drop_last(buffers, args, grad_out):
    buffers.pop()


def _one_more(buffers, args, grad_out):
    buffers.append(torch.zeros_like(buffers[0]))


BAD_BUFFERS = {
    # name: (mutation of (buffers, args, grad_out), exception type, pattern naming the argument)
    "too_few": (_drop_last, ValueError, r"grad_feats: expected 3 tensors"),
    "too_many": (_one_more, ValueError, r"grad_feats: expected 3 tensors"),
    "dtype": (_replace(1, lambda g, a, go: g.float()), TypeError, r"grad_feats\[1\]: expected dtype"),
    "device": (_replace(2, lambda g, a, go: g.to("meta")), ValueError, r"grad_feats\[2\]: expected .*device"),
    "shape_H": (_replace(0, lambda g, a, go: g[..., :-1, :].clone()), ValueError, r"grad_feats\[0\]"),
    "shape_C": (_replace(2, lambda g, a, go: g[:, :, :-1].clone()), ValueError, r"grad_feats\[2\]"),
    "strides_channels_last": (
        _replace(1, lambda g, a, go: op.channels_last(g)),
        ValueError,
        r"grad_feats\[1\]: expected the shape .* and strides",
    ),
    "strides_not_dense": (
        _replace(2, lambda g, a, go: torch.zeros(*g.shape[:4], 2 * g.shape[4], dtype=g.dtype)[..., ::2]),
        ValueError,
        r"grad_feats\[2\]: expected the shape .* and strides",
    ),
    "same_buffer_twice": (
        _same_buffer_twice,
        ValueError,
        r"grad_feats\[1\]: expected a buffer that shares no memory with grad_feats\[0\]",
    ),
    "overlaps_grad_feats": (
        _carved(2, "grad_feats[0]", 3),
        ValueError,
        r"grad_feats\[2\]: expected a buffer that shares no memory with grad_feats\[0\]",
    ),
    "is_feats": (
        _replace(0, lambda g, a, go: a[0][0]),
        ValueError,
        r"grad_feats\[0\]: expected a buffer that shares no memory with feats\[0\]",
    ),
    "overlaps_feats": (
        _carved(1, "feats[0]", 1),
        ValueError,
        r"grad_feats\[1\]: expected a buffer that shares no memory with feats\[0\]",
    ),
    "overlaps_grad_out": (
        _carved(2, "grad_out", 2),
        ValueError,
        r"grad_feats\[2\]: expected a buffer that shares no memory with grad_out",
    ),
    "overlaps_reference_points": (
        _carved(0, "reference_points", 1),
        ValueError,
        r"grad_feats\[0\]: expected a buffer that shares no memory with reference_points",
    ),
    "overlaps_lidar2img": (
        _carved(1, "lidar2img", 5),
        ValueError,
        r"grad_feats\[1\]: expected a buffer that shares no memory with lidar2img",
    ),
    "overlaps_weights": (
        _carved(2, "weights", 1),
        ValueError,
        r"grad_feats\[2\]: expected a buffer that shares no memory with weights",
    ),
}


@pytest.mark.parametrize("case", list(BAD_BUFFERS))
def test_accumulate_grad_bad_buffers_raise(case):
    mutate, exc, pattern = BAD_BUFFERS[case]
    args, grad_out = _args("f64_6d_pc_range")
    buffers = _buffers(args)
    ACCUMULATE(buffers, grad_out, *args)  # valid as given
    buffers = _buffers(args)
    mutate(buffers, args, grad_out)
    before = [b.clone() for b in buffers if b.device.type == "cpu"]
    with pytest.raises(exc, match=pattern):
        ACCUMULATE(buffers, grad_out, *args)
    after = [b for b in buffers if b.device.type == "cpu"]
    assert all(torch.equal(a, b) for a, b in zip(after, before, strict=True)), "a rejected call wrote"


def test_accumulate_grad_accepts_disjoint_views_of_one_storage():
    """The overlap check has no false positives: the levels' buffers cut side by side from one allocation."""
    args, grad_out = _args("f64_6d_pc_range")
    sizes = [f.numel() for f in args[0]]
    storage = torch.zeros(sum(sizes), dtype=F64)
    views = [chunk.view(f.shape) for chunk, f in zip(storage.split(sizes), args[0], strict=True)]
    ACCUMULATE(views, grad_out, *args)
    expected = BACKWARD(grad_out, *args, [True, False, False, False])[0]
    for got, want in zip(views, expected, strict=True):
        assert torch.equal(got, want)


# ---------------------------------------------------------------------------------------------------------
# Double backward
# ---------------------------------------------------------------------------------------------------------
def test_double_backward_raises():
    """The op's gradients are not differentiable: differentiating them raises instead of leaving the op's
    second-order term out (PyTorch's fallback for an op without an autograd kernel drops it silently)."""
    problem = PROBLEMS["f64_6d_pc_range"]().leaves()
    out, _ = detr3d_ops.feature_sampling(**problem.kwargs())
    first = torch.autograd.grad((out * out).sum(), problem.tensors(), create_graph=True)
    assert all(g.requires_grad for g in first)  # first-order gradients with a graph work as usual
    L = len(problem.feats)
    for name, g in (("feats[0]", first[0]), ("reference_points", first[L]), ("weights", first[L + 2])):
        with pytest.raises(NotImplementedError, match="double backward"):
            torch.autograd.grad(g.sum(), problem.tensors(), allow_unused=True)
            pytest.fail(f"the gradient of {name} was differentiated")


def test_shared_features_double_backward_raises():
    """SharedFeatures fills its feature-gradient buffers outside the graph: with create_graph=True a pass that
    reaches the features raises at once; one that does not (points, weights) works until differentiated."""
    problem = PROBLEMS["f64_6d_pc_range"]().leaves()
    kwargs = problem.kwargs()
    kwargs["feats"] = detr3d_ops.SharedFeatures(kwargs["feats"])
    out, _ = detr3d_ops.feature_sampling(**kwargs)
    loss = (out * out).sum()
    with pytest.raises(NotImplementedError, match="SharedFeatures: .*create_graph=True"):
        torch.autograd.grad(loss, problem.feats[0], create_graph=True)
    g_points, g_weights = torch.autograd.grad(
        loss, [problem.reference_points, problem.weights], create_graph=True
    )
    for g in (g_points, g_weights):
        with pytest.raises(NotImplementedError, match="double backward"):
            torch.autograd.grad(g.sum(), problem.tensors(), allow_unused=True)
