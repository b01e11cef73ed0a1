"""SharedFeatures: several sampling calls, one feature-gradient buffer, the same gradients as plain calls."""

from __future__ import annotations

import math

import pytest
import torch

import detr3d_ops
from detr3d_ops import SharedFeatures, reference

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
IMAGE = (96, 160)


def _problem(channels_last: bool, dtype=torch.float64, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    feats = [torch.randn(2, 4, 8, h, w, generator=gen, dtype=dtype) for h, w in ((12, 20), (6, 10), (3, 5))]
    if channels_last:
        feats = [f.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3) for f in feats]
    lidar2img = torch.zeros(2, 4, 4, 4, dtype=dtype)
    for n in range(4):  # four cameras looking out horizontally, 90 degrees apart
        yaw = n * math.pi / 2
        rot = torch.tensor(
            [[math.sin(yaw), -math.cos(yaw), 0.0], [0.0, 0.0, -1.0], [math.cos(yaw), math.sin(yaw), 0.0]],
            dtype=dtype,
        )
        k = torch.tensor([[80.0, 0, 80], [0, 80.0, 48], [0, 0, 1]], dtype=dtype)
        lidar2img[:, n, :3, :3] = k @ rot
        lidar2img[:, n, 3, 3] = 1
    points = torch.rand(2, 25, 2, 3, generator=gen, dtype=dtype)
    weights = torch.rand(2, 25, 4, 2, 3, 2, generator=gen, dtype=dtype)
    return feats, points, lidar2img, weights


def _three_layer_loss(sampler, feats, points, lidar2img, weights):
    """Three calls on the same levels with different points, as decoder layers make them."""
    total = 0
    for layer in range(3):
        out, _ = sampler(feats, points * (0.9 + 0.05 * layer), lidar2img, IMAGE, PC_RANGE, weights)
        total = total + (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view(out.shape)).sum()
    return total


def _grads(mode: str, channels_last: bool):
    feats, points, lidar2img, weights = _problem(channels_last)
    feats = [f.clone().requires_grad_() for f in feats]
    points.requires_grad_()
    weights.requires_grad_()
    levels = feats if mode == "plain" else SharedFeatures(feats)
    sampler = reference.feature_sampling if mode == "shared-reference" else detr3d_ops.feature_sampling
    _three_layer_loss(sampler, levels, points, lidar2img, weights).backward()
    return [f.grad for f in feats] + [points.grad, weights.grad]


@pytest.mark.parametrize("channels_last", [False, True])
def test_shared_gradients_equal_plain_calls(channels_last):
    plain = _grads("plain", channels_last)
    shared = _grads("shared", channels_last)
    for a, b in zip(plain, shared, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
    assert all(g.abs().sum() > 0 for g in shared)  # every input got a real gradient


def test_reference_unwraps_shared_features():
    for a, b in zip(_grads("plain", False), _grads("shared-reference", False), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-10)


def test_shared_buffer_follows_the_feature_layout():
    feats, points, lidar2img, weights = _problem(channels_last=True)
    feats = [f.requires_grad_() for f in feats]
    shared = SharedFeatures(feats)
    _three_layer_loss(detr3d_ops.feature_sampling, shared, points, lidar2img, weights).backward()
    assert all(f.grad.stride() == f.stride() for f in feats)
    assert shared._grads is None  # handed to autograd and released


def test_frozen_features_and_no_grad_use_the_plain_op():
    feats, points, lidar2img, weights = _problem(channels_last=False)
    points.requires_grad_()
    shared = SharedFeatures(feats)  # features need no gradient: no token, no buffer
    assert shared._token is None
    out, mask = detr3d_ops.feature_sampling(shared, points, lidar2img, IMAGE, PC_RANGE, weights)
    out.sum().backward()
    assert points.grad is not None and points.grad.abs().sum() > 0
    expected, expected_mask = detr3d_ops.feature_sampling(feats, points, lidar2img, IMAGE, PC_RANGE, weights)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    assert torch.equal(mask, expected_mask)
    with torch.no_grad():
        wanting = SharedFeatures([f.requires_grad_() for f in feats])
    assert wanting._token is None


def test_bad_feats_name_the_argument():
    with pytest.raises(TypeError, match="feats"):
        SharedFeatures(torch.zeros(1, 1, 1, 2, 2))
    with pytest.raises(ValueError, match="feats"):
        SharedFeatures([])


# --- Every autograd pattern gives the gradients of plain calls --------------------------------------------------
# A backward pass that does not reach the features (torch.autograd.grad on points or weights, backward(inputs=...))
# still runs every sampling call's backward; only a pass that reaches the features may scatter into the shared
# buffer, or the next pass hands autograd its own taps plus the leftovers (2x gradients).


def _layer_outputs(sampler, levels, points, lidar2img, weights, layers: int):
    """`layers` calls on the same levels with different points, as the decoder's layers make them."""
    outs = []
    for layer in range(layers):
        out, _ = sampler(levels, points * (0.9 + 0.05 * layer), lidar2img, IMAGE, PC_RANGE, weights)
        outs.append(out)
    return outs


def _loss(outs, phase: float = 0.0):
    total = 0
    for i, out in enumerate(outs):
        ramp = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view(out.shape)
        total = total + (out * torch.cos(ramp * (i + 1) + phase)).sum()
    return total


def _pattern_grad(subset):
    """torch.autograd.grad on a subset of the inputs (retaining the graph), then a full backward."""

    def run(loss, feats, points, weights):
        chosen = {"points": [points], "weights": [weights], "feats": feats, "feats+points": [*feats, points]}
        got = torch.autograd.grad(loss(), chosen[subset], retain_graph=True)
        untouched = [t.grad for t in (*feats, points, weights)]
        assert all(g is None for g in untouched), "autograd.grad must not touch .grad"
        loss().backward()
        return list(got)

    return run


def _pattern_backward_inputs(subset):
    """backward(inputs=...) on a subset first: only those get .grad; then a full backward."""

    def run(loss, feats, points, weights):
        chosen = {"points": [points], "weights": [weights]}[subset]
        loss().backward(inputs=chosen, retain_graph=True)
        first = [t.grad.clone() if t.grad is not None else None for t in (*feats, points, weights)]
        assert all(first[i] is None for i in range(len(feats))), "features must get nothing"
        loss().backward()
        return first

    return run


def _pattern_retain_twice(loss, feats, points, weights):
    loss().backward(retain_graph=True)
    first = [t.grad.clone() for t in (*feats, points, weights)]
    loss().backward()
    return first


def _pattern_two_losses(loss, feats, points, weights):
    """Two losses on the same forward: all layers, then only some of them."""
    loss().backward(retain_graph=True)
    loss(second=True).backward()
    return []


PATTERNS = {
    "grad-points": _pattern_grad("points"),
    "grad-weights": _pattern_grad("weights"),
    "grad-feats": _pattern_grad("feats"),
    "grad-feats+points": _pattern_grad("feats+points"),
    "backward-inputs-points": _pattern_backward_inputs("points"),
    "backward-inputs-weights": _pattern_backward_inputs("weights"),
    "retain-twice": _pattern_retain_twice,
    "two-losses": _pattern_two_losses,
}


def _run_pattern(pattern: str, mode: str, layers: int, channels_last: bool = False, dtype=torch.float64):
    """The pattern's intermediate results, then every input's final .grad."""
    feats, points, lidar2img, weights = _problem(channels_last, dtype=dtype)
    feats = [f.clone().requires_grad_() for f in feats]
    points.requires_grad_()
    weights.requires_grad_()
    levels = SharedFeatures(feats) if mode == "shared" else feats
    sampler = reference.feature_sampling if mode == "reference" else detr3d_ops.feature_sampling
    outs = _layer_outputs(sampler, levels, points, lidar2img, weights, layers)

    def loss(second: bool = False):
        return _loss(outs[1::2] or outs, phase=0.5) if second else _loss(outs)

    got = PATTERNS[pattern](loss, feats, points, weights)
    if mode == "shared":
        assert levels._grads is None  # every buffer handed to autograd, none left for a later pass
    return got + [t.grad for t in (*feats, points, weights)]


def _assert_same(got, expected, rtol, atol):
    assert len(got) == len(expected)
    for i, (a, b) in enumerate(zip(got, expected, strict=True)):
        assert (a is None) == (b is None), f"result {i}: {a is None=} but {b is None=}"
        if a is not None:
            torch.testing.assert_close(a, b, rtol=rtol, atol=atol, msg=lambda m, i=i: f"result {i}: {m}")


@pytest.mark.parametrize("layers", [1, 3, 6])
@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_every_autograd_pattern_matches_plain_calls(pattern, layers):
    plain = _run_pattern(pattern, "plain", layers)
    shared = _run_pattern(pattern, "shared", layers)
    _assert_same(shared, plain, rtol=1e-12, atol=1e-12)
    # Points and weights never go through the buffer: the very same kernels and sums as plain calls.
    num_feats = 3
    for a, b in [(shared[-2], plain[-2]), (shared[-1], plain[-1])]:
        assert torch.equal(a, b)
    assert all(g.abs().sum() > 0 for g in shared[-num_feats - 2 :])


@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_every_autograd_pattern_matches_the_reference_chain(pattern):
    reference_grads = _run_pattern(pattern, "reference", layers=3)
    shared = _run_pattern(pattern, "shared", layers=3)
    _assert_same(shared, reference_grads, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("pattern", ["grad-points", "two-losses", "retain-twice"])
def test_every_autograd_pattern_matches_plain_calls_in_float32_channels_last(pattern):
    plain = _run_pattern(pattern, "plain", 6, channels_last=True, dtype=torch.float32)
    shared = _run_pattern(pattern, "shared", 6, channels_last=True, dtype=torch.float32)
    _assert_same(shared, plain, rtol=1e-6, atol=1e-6)


def test_retained_graph_accumulates_exactly_twice():
    once = _run_pattern("retain-twice", "shared", layers=6)
    # The first pass's .grad (cloned) doubled is, bit for bit, the final .grad: both passes filled fresh buffers.
    for first, final in zip(once[:5], once[5:], strict=True):
        assert torch.equal(first * 2, final)


@pytest.mark.parametrize("wanted", ["points", "weights"])
def test_passes_not_reaching_the_features_allocate_no_buffer(wanted, monkeypatch):
    feats, points, lidar2img, weights = _problem(channels_last=False)
    feats = [f.requires_grad_() for f in feats]
    points.requires_grad_()
    weights.requires_grad_()
    shared = SharedFeatures(feats)
    calls = []
    accumulate = SharedFeatures._accumulate
    monkeypatch.setattr(
        SharedFeatures, "_accumulate", lambda self, *a: calls.append(1) or accumulate(self, *a)
    )
    loss = _loss(_layer_outputs(detr3d_ops.feature_sampling, shared, points, lidar2img, weights, 6))
    (grad,) = torch.autograd.grad(loss, [points if wanted == "points" else weights], retain_graph=True)
    assert grad.abs().sum() > 0
    assert not calls and shared._grads is None and all(f.grad is None for f in feats)
    loss.backward(inputs=[weights], retain_graph=True)
    assert not calls and shared._grads is None and all(f.grad is None for f in feats)
    loss.backward()
    assert len(calls) == 6 and shared._grads is None and all(f.grad is not None for f in feats)


# Bitwise determinism of the shared path across runs and thread counts: tests/ops/test_determinism.py.


def test_a_pass_stopped_half_way_leaves_nothing_for_the_next():
    """An exception mid-pass (here in a hook, after some calls scattered) must not add to a retry's gradients."""

    def run(mode: str):
        feats, points, lidar2img, weights = _problem(channels_last=False)
        feats = [f.requires_grad_() for f in feats]
        levels = SharedFeatures(feats) if mode == "shared" else feats
        outs = _layer_outputs(detr3d_ops.feature_sampling, levels, points, lidar2img, weights, 6)
        loss = _loss(outs)
        if mode == "shared":
            handle = outs[0].register_hook(lambda g: (_ for _ in ()).throw(RuntimeError("stop")))
            with pytest.raises(RuntimeError, match="stop"):
                loss.backward(retain_graph=True)
            handle.remove()
            assert all(f.grad is None for f in feats)
        loss.backward()
        return [f.grad for f in feats]

    _assert_same(run("shared"), run("plain"), rtol=1e-12, atol=1e-12)


# --- In-place changes of the levels: what a plain call does ----------------------------------------------------
# A call reads the levels as they are when it is made (an in-place change before it is seen, by dense and
# non-dense levels alike); an in-place change after it makes its backward raise autograd's error, word for word
# the plain call's.


def _levels_with_a_non_dense_one():
    """Leaves, and levels computed from them (non-leaves, as an FPN's outputs): level 1 not dense (every other
    element of a wider tensor), the others dense."""
    feats, points, lidar2img, weights = _problem(channels_last=False)
    leaves = [f.clone().requires_grad_() for f in feats]
    levels = [f * 1 for f in leaves]
    levels[1] = (torch.stack([leaves[1], leaves[1]], dim=-1) * 1)[..., 0]
    assert not levels[1].is_contiguous() and levels[0].is_contiguous()
    points.requires_grad_()
    return leaves, levels, points, lidar2img, weights


def _sample(levels, points, lidar2img, weights, scale: float = 1.0):
    return detr3d_ops.feature_sampling(levels, points * scale, lidar2img, IMAGE, PC_RANGE, weights)[0]


def _error_of(fn) -> str:
    with pytest.raises(RuntimeError, match="modified by an inplace operation") as info:
        fn()
    return str(info.value)


@pytest.mark.parametrize("changed", [0, 1], ids=["dense-level", "non-dense-level"])
@pytest.mark.parametrize("wanted", ["all", "feats", "points"])
def test_backward_after_an_in_place_change_raises_the_plain_calls_error(changed, wanted):
    leaves, levels, points, lidar2img, weights = _levels_with_a_non_dense_one()
    inputs = {"all": [*leaves, points], "feats": leaves, "points": [points]}[wanted]
    shared = SharedFeatures(levels)
    plain_out = _sample(levels, points, lidar2img, weights)
    shared_out = _sample(shared, points, lidar2img, weights)
    with torch.no_grad():
        levels[changed].mul_(3)
    later = _sample(shared, points, lidar2img, weights, scale=0.9)
    plain = _error_of(lambda: torch.autograd.grad(_loss([plain_out]), inputs, retain_graph=True))
    assert f"[torch.DoubleTensor {list(levels[changed].shape)}]" in plain
    assert _error_of(lambda: torch.autograd.grad(_loss([shared_out]), inputs, retain_graph=True)) == plain
    # A call made after the change reads the changed levels, and its backward is the plain call's.
    got = torch.autograd.grad(_loss([later]), [*leaves, points], retain_graph=True)
    expected = torch.autograd.grad(
        _loss([_sample(levels, points, lidar2img, weights, scale=0.9)]), [*leaves, points]
    )
    _assert_same(list(got), list(expected), rtol=1e-12, atol=1e-12)


def test_a_call_after_an_in_place_change_reads_the_changed_levels_dense_or_not():
    leaves, levels, points, lidar2img, weights = _levels_with_a_non_dense_one()
    shared = SharedFeatures(levels)
    with torch.no_grad():
        for level in levels:
            level.mul_(3)
    out = _sample(shared, points, lidar2img, weights)
    expected = _sample(levels, points, lidar2img, weights)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    with torch.no_grad():
        unchanged = _sample([level / 3 for level in levels], points, lidar2img, weights)
    assert (out - unchanged).abs().max() > 0.1  # the change is large enough to be seen
    got = torch.autograd.grad(_loss([out]), [*leaves, points], retain_graph=True)
    expected_grads = torch.autograd.grad(_loss([expected]), [*leaves, points])
    _assert_same(list(got), list(expected_grads), rtol=1e-12, atol=1e-12)
    assert all(g.abs().sum() > 0 for g in got)


def test_non_dense_levels_get_plain_gradients_across_calls():
    leaves, levels, points, lidar2img, weights = _levels_with_a_non_dense_one()
    inputs = [*leaves, points]
    shared = _loss(
        _layer_outputs(detr3d_ops.feature_sampling, SharedFeatures(levels), points, lidar2img, weights, 3)
    )
    plain = _loss(_layer_outputs(detr3d_ops.feature_sampling, levels, points, lidar2img, weights, 3))
    got = torch.autograd.grad(shared, inputs, retain_graph=True)
    expected = torch.autograd.grad(plain, inputs)
    _assert_same(list(got), list(expected), rtol=1e-12, atol=1e-12)
