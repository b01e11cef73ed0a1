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
