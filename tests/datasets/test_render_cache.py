"""The render cache of the embedded dataset: a kept sample is the fresh render bit for bit, the bound holds
(counted from the arrays a sample is made of), callers cannot change what is kept, and training with it
sees exactly the batches it sees without it, augmented afresh at every step."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path
from training_checks import assert_same_training  # tests/ is on sys.path

from detr3d.config import DataConfig, TrainConfig
from detr3d.datasets.rig import CAM_NAMES
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.models import build_model
from detr3d.training import loop

SCALE = 0.04  # 64 x 36 images, padded to 64 x 64
TRAIN_STEP = loop.train_step  # the real one, wrapped by _train_recording

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _assert_same_sample(got: dict, expected: dict) -> None:
    assert got.keys() == expected.keys()
    for key in ("images", "lidar2img", "gt_boxes", "gt_labels", "gt_attributes"):
        assert got[key].dtype == expected[key].dtype, key
        assert torch.equal(got[key], expected[key]), key
    assert got["image_size"] == expected["image_size"]
    assert got["meta"].keys() == expected["meta"].keys()
    for key, value in expected["meta"].items():
        if isinstance(value, np.ndarray):
            assert value.dtype == got["meta"][key].dtype and np.array_equal(got["meta"][key], value), key
        else:
            assert got["meta"][key] == value, key


def test_a_cached_sample_is_the_fresh_render_bit_for_bit():
    fresh = SyntheticNuScenes("train", num_samples=4, image_scale=SCALE)
    cached = SyntheticNuScenes("train", num_samples=4, image_scale=SCALE, cache_mb=16)
    for index in (2, 0, 2, 3, 0, 2):  # misses, then hits
        _assert_same_sample(cached[index], fresh[index])
    assert len(cached.cache) == 3


def test_a_caller_cannot_change_the_cached_sample():
    fresh = SyntheticNuScenes("train", num_samples=1, image_scale=SCALE)[0]
    cached = SyntheticNuScenes("train", num_samples=1, image_scale=SCALE, cache_mb=16)
    first = cached[0]
    for key in ("images", "gt_boxes", "gt_labels", "gt_attributes", "lidar2img"):
        first[key].add_(1)
    first["meta"]["num_pts"][:] = -7
    first["meta"]["sample_token"] = "changed"
    _assert_same_sample(cached[0], fresh)


def _entry_size(sample: dict) -> int:
    """The bytes the cache should count for a sample, from what it is made of: the uint8 pictures before
    padding, the gt tensors and the meta arrays."""
    h, w = sample["meta"]["image_size_unpadded"]
    m = len(sample["gt_labels"])
    pictures = len(CAM_NAMES) * h * w * 3  # uint8 RGB
    gt = m * 9 * 4 + m * 8 + m * 8  # float32 boxes, int64 labels and attributes
    meta = 2 * 16 * 8 + 3 * m * 8  # lidar2ego, ego2global (4x4 float64); instance ids, num_pts, cameras
    return pictures + gt + meta


def test_the_bound_counts_the_kept_arrays_and_holds():
    fresh = SyntheticNuScenes("train", num_samples=6, image_scale=SCALE)
    sizes = [_entry_size(fresh[i]) for i in range(6)]
    bound = sizes[0] + sizes[1] + sizes[2] // 2  # room for two and a half
    cached = SyntheticNuScenes("train", num_samples=6, image_scale=SCALE, cache_mb=bound / 2**20)
    for index in range(6):
        _assert_same_sample(cached[index], fresh[index])  # kept or not, the same sample
    assert len(cached.cache) == 2 + (sizes[0] + sizes[1] + min(sizes[3:]) <= bound)
    assert cached.cache.bytes <= cached.cache.max_bytes == int(bound / 2**20 * 2**20)
    assert cached.cache.bytes == sum(sizes[i] for i in range(6) if cached.cache.get(i) is not None)
    for index in range(6):  # hits stay hits, misses are rendered again, still the same samples
        _assert_same_sample(cached[index], fresh[index])


def test_no_cache_keeps_nothing():
    ds = SyntheticNuScenes("train", num_samples=2, image_scale=SCALE)
    ds[0], ds[1]
    assert len(ds.cache) == 0 and ds.cache.bytes == 0


@pytest.mark.parametrize("value", [-1, float("nan"), float("inf"), "1", True])
def test_bad_cache_sizes_are_refused_by_name(value):
    with pytest.raises(ValueError, match="cache_mb: expected a non-negative finite number"):
        SyntheticNuScenes("train", num_samples=1, image_scale=SCALE, cache_mb=value)
    if not isinstance(value, str):
        with pytest.raises(ValueError, match="render_cache_mb: expected a non-negative number"):
            DataConfig(render_cache_mb=value)


def test_the_demo_configs_render_cache_carries_over_to_nuscenes(tmp_path):
    """``detr3d demo --data nuscenes --root R`` keeps the demo config's cache size, which nuScenes ignores: the
    config is valid and names no cache."""
    assert DataConfig(dataset="nuscenes", root=str(tmp_path), render_cache_mb=512).render_cache_mb == 512


def _train_recording(monkeypatch, dataset, steps: int, tmp_path) -> tuple[list[torch.Tensor], dict, dict]:
    """Train a tiny model ``steps`` steps with photometric distortion and GridMask on; returns the images of
    every batch that reached the step, the initial and the final weights."""
    seen: list[torch.Tensor] = []

    def recording_step(model, batch, *args, **kwargs):
        seen.append(batch["images"].clone())
        return TRAIN_STEP(model, batch, *args, **kwargs)

    monkeypatch.setattr(loop, "train_step", recording_step)
    torch.manual_seed(0)
    model = build_model(demo_model(num_queries=20, num_layers=1, embed_dims=32, num_proposals=20))
    initial = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = TrainConfig(
        total_steps=steps,
        warmup_steps=1,
        checkpoint_every=100,
        progress=False,
        photometric=True,
        grid_mask=True,
    )
    loop.train(model, dataset, cfg, tmp_path)
    return seen, initial, model.state_dict()


def test_training_with_the_cache_is_training_without_it(monkeypatch, tmp_path):
    n = 2
    fresh = SyntheticNuScenes("train", num_samples=n, image_scale=SCALE)
    cached = SyntheticNuScenes("train", num_samples=n, image_scale=SCALE, cache_mb=16)
    expected, initial, expected_state = _train_recording(monkeypatch, fresh, 2 * n, tmp_path / "fresh")
    got, _, got_state = _train_recording(monkeypatch, cached, 2 * n, tmp_path / "cached")
    assert len(cached.cache) == n  # the later passes were served from the cache
    assert len(got) == len(expected) == 2 * n
    for step, (a, b) in enumerate(zip(got, expected, strict=True)):
        assert torch.equal(a, b), f"step {step}: the batch differs from the one trained without the cache"
    # Each sample was seen twice and augmentation made every visit's images different: the cache
    # holds the un-augmented render only.
    unaugmented = [cached[i]["images"] for i in range(n)]
    assert not any(torch.equal(images[0], u) for images in got for u in unaugmented)
    assert all(not torch.equal(got[i], got[j]) for i in range(len(got)) for j in range(i))
    # The same batches give the same training (to the BLAS noise of tests/training_checks.py).
    assert_same_training(got_state, expected_state, initial)
