"""The plain-call entry (csrc/python_module.cpp): `feature_sampling` hands a plain call (CPU tensors, plain
numbers, nothing to differentiate, no autocast, mode, transform or tracer) to `_C.sample_plain`, which calls the
op below autograd in C++; everything else it returns None for, and the Python path runs. Checked here: that
plain calls take it and give the op's exact results, that every non-plain call is refused, and that the scalars
it accepts are a subset of `check_scalars`' with the same values."""

from __future__ import annotations

import math

import numpy as np
import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch
import torch.autograd.forward_ad as fwad
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

import detr3d_ops
from detr3d_ops import _C
from detr3d_ops._validation import check_scalars


def _problem(weights: str = "6d", pc_range: bool = True) -> op.Problem:
    return op.rig_problem(
        Q=12, C=8, weights=weights, dtype=torch.float32, seed=5, visible=0.8, normalised=pc_range
    )


def _args(p: op.Problem) -> tuple:
    return (p.feats, p.reference_points, p.lidar2img, p.image_size, p.pc_range, p.weights, p.eps)


def _by_torch_ops(p: op.Problem) -> tuple[torch.Tensor, torch.Tensor]:
    height, width, pc_range, eps = check_scalars(p.image_size, p.pc_range, p.eps)
    with torch.no_grad():
        return torch.ops.detr3d_ops.feature_sampling(
            list(p.feats), p.reference_points, p.lidar2img, height, width, pc_range, p.weights, eps
        )


@pytest.mark.parametrize("weights", ["none", "5d", "6d"])
@pytest.mark.parametrize("pc_range", [True, False])
def test_plain_calls_take_the_entry_and_give_the_ops_results(weights, pc_range, monkeypatch):
    p = _problem(weights, pc_range)
    calls = []
    entry = _C.sample_plain

    def recording(*args):
        result = entry(*args)
        calls.append(result is not None)
        return result

    monkeypatch.setattr(_C, "sample_plain", recording)
    expected_out, expected_mask = _by_torch_ops(p)
    assert expected_mask.any() and not expected_mask.all()
    for grad_mode in (False, True):  # with grad mode on, nothing requires grad: still plain
        with torch.set_grad_enabled(grad_mode):
            out, mask = detr3d_ops.feature_sampling(*_args(p))
        assert calls.pop() is True
        assert torch.equal(out, expected_out) and torch.equal(mask, expected_mask)
        assert not out.requires_grad and out.grad_fn is None


def test_a_call_to_differentiate_is_left_to_the_autograd_path():
    p = _problem()
    weights = p.weights.clone().requires_grad_()
    assert (
        _C.sample_plain(p.feats, p.reference_points, p.lidar2img, p.image_size, p.pc_range, weights, 1e-5)
        is None
    )
    out, _ = detr3d_ops.feature_sampling(
        p.feats, p.reference_points, p.lidar2img, p.image_size, p.pc_range, weights
    )
    assert out.grad_fn is not None
    with torch.no_grad():  # nothing is recorded under no_grad: plain again
        assert _C.sample_plain(*_args(p)[:5], weights, 1e-5) is not None


class _Subclass(torch.Tensor):
    pass


class _CountingFunctionMode(TorchFunctionMode):
    def __init__(self) -> None:
        super().__init__()
        self.seen = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.seen += 1
        return func(*args, **(kwargs or {}))


class _CountingDispatchMode(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.seen = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.seen += 1
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize(
    "change",
    [
        "feats_tuple_subclass",
        "feats_empty",
        "feats_not_a_sequence",
        "points_subclass",
        "weights_subclass",
        "feats_on_meta",
        "image_size_tensor",
        "image_size_bool",
        "image_size_numpy",
        "pc_range_reversed",
        "eps_zero",
    ],
)
def test_non_plain_arguments_are_refused(change):
    p = _problem()
    args = list(_args(p))
    if change == "feats_tuple_subclass":
        args[0] = type("Levels", (tuple,), {})(p.feats)
    elif change == "feats_empty":
        args[0] = []
    elif change == "feats_not_a_sequence":
        args[0] = iter(p.feats)
    elif change == "points_subclass":
        args[1] = p.reference_points.as_subclass(_Subclass)
    elif change == "weights_subclass":
        args[5] = p.weights.as_subclass(_Subclass)
    elif change == "feats_on_meta":
        args[0] = [f.to("meta") for f in p.feats]
    elif change == "image_size_tensor":
        args[3] = torch.tensor(p.image_size)
    elif change == "image_size_bool":
        args[3] = (p.image_size[0], True)
    elif change == "image_size_numpy":
        args[3] = tuple(np.float64(v) for v in p.image_size)
    elif change == "pc_range_reversed":
        args[4] = (*p.pc_range[3:], *p.pc_range[:3])
    elif change == "eps_zero":
        args[6] = 0.0
    assert _C.sample_plain(*args) is None
    assert _C.sample_plain(*_args(p)) is not None  # the unchanged call is plain


def test_modes_autocast_and_transforms_are_refused():
    p = _problem()
    args = _args(p)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert _C.sample_plain(*args) is None
    # torch.device(...) as a context manager is a torch function mode too
    for mode in (_CountingFunctionMode(), torch.device("cpu")):
        with mode:
            assert _C.sample_plain(*args) is None
    function_mode = _CountingFunctionMode()
    with function_mode:
        detr3d_ops.feature_sampling(*args)
    assert function_mode.seen > 0  # the public call went through the path the mode sees
    dispatch_mode = _CountingDispatchMode()
    with dispatch_mode:
        assert _C.sample_plain(*args) is None
        detr3d_ops.feature_sampling(*args)
    assert dispatch_mode.seen > 0
    seen_in_vmap = []

    def per_sample(points):
        seen_in_vmap.append(_C.sample_plain(p.feats, points[None], *args[2:]))
        return points

    torch.vmap(per_sample)(p.reference_points.expand(2, *p.reference_points.shape[1:]))
    assert seen_in_vmap == [None]
    assert _C.sample_plain(*args) is not None  # and plain again once they are gone


def test_op_errors_of_a_plain_call_are_the_ops_own():
    p = _problem()
    bad_points = p.reference_points[..., :2]
    with pytest.raises(ValueError) as by_entry:
        _C.sample_plain(p.feats, bad_points, *_args(p)[2:])
    height, width, pc_range, eps = check_scalars(p.image_size, p.pc_range, p.eps)
    with pytest.raises(ValueError) as by_torch_ops:
        torch.ops.detr3d_ops.feature_sampling(
            list(p.feats), bad_points, p.lidar2img, height, width, pc_range, p.weights, eps
        )
    assert str(by_entry.value) == str(by_torch_ops.value)
    assert "reference_points" in str(by_entry.value)


_NUMBERS = [900, 900.0, 1e-5, 0.5, 2**60, 10**400, 0, -1, -0.0, math.inf, -math.inf, math.nan, True, False]
_NUMBERS += [np.float32(3.5), np.int64(7), torch.tensor(2.0), "3", None, 1 + 0j]


def _python(image_size, pc_range, eps):
    try:
        return check_scalars(image_size, pc_range, eps)
    except (TypeError, ValueError):
        return "refused"


@pytest.mark.parametrize("number", _NUMBERS, ids=repr)
def test_plain_scalars_are_a_subset_of_check_scalars_with_the_same_values(number):
    pc = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
    cases = []
    for container in (tuple, list):
        cases.append((container((number, 1600.0)), None, 1e-5))
        cases.append((container((900.0, number)), None, 1e-5))
        cases.append(((900.0, 1600.0), None, number))
        for i in range(6):
            cases.append(((900.0, 1600.0), container(pc[:i] + [number] + pc[i + 1 :]), 1e-5))
    cases += [((900.0,), None, 1e-5), ((900.0, 1600.0, 3.0), None, 1e-5), ((900.0, 1600.0), pc[:5], 1e-5)]
    cases += [((900.0, 1600.0), range(6), 1e-5), ("ab", None, 1e-5), ((900.0, 1600.0), (1.0,) * 6, 1e-5)]
    accepted = 0
    for image_size, pc_range, eps in cases:
        plain = _C.plain_scalars(image_size, pc_range, eps)
        python = _python(image_size, pc_range, eps)
        if plain is not None:
            accepted += 1
            assert python != "refused", (image_size, pc_range, eps)
            assert plain == python and [type(v) for v in plain] == [type(v) for v in python]
    exact = type(number) in (int, float)
    finite = exact and (abs(number) < 10**300 if type(number) is int else math.isfinite(number))
    if finite and number > 0:
        assert accepted > 0  # plain numbers are taken (the entry is not dead)
    if not finite:
        # nothing but exact, finite ints and floats: bools, numpy and torch scalars are Python's to check
        assert all(_C.plain_scalars(*c) is None for c in cases[:18])  # the cases holding `number`


def test_forward_mode_ad_is_refused_rather_than_its_tangents_dropped():
    # The op has no forward-mode derivative: a dual input must raise, never give an output without a tangent.
    p = _problem()
    with fwad.dual_level():
        dual = fwad.make_dual(p.weights, torch.ones_like(p.weights))
        assert not dual.requires_grad
        args = (p.feats, p.reference_points, p.lidar2img, p.image_size, p.pc_range, dual, p.eps)
        for grad_mode in (True, False):
            with torch.set_grad_enabled(grad_mode):
                assert _C.sample_plain(*args) is None
                with pytest.raises(NotImplementedError, match="forward-mode AD is not supported"):
                    detr3d_ops.feature_sampling(*args)
        plain = (p.feats, p.reference_points, p.lidar2img, p.image_size, p.pc_range, p.weights, p.eps)
        assert _C.sample_plain(*plain) is not None  # no dual input: plain, inside a dual level too
        detr3d_ops.feature_sampling(*plain)
