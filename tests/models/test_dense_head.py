"""The auxiliary centre-heatmap head: targets against a hand-computed pinhole projection, the loss's limits
and normaliser, and its wiring (training mode only, logged, absent from the paper configuration)."""

from __future__ import annotations

import math

import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path
from pinhole_camera import FEATURE, FOCAL, IMAGE, pinhole_lidar2img  # tests/ is on sys.path
from training_checks import read_log  # tests/ is on sys.path

from detr3d.config import ModelConfig, TrainConfig
from detr3d.models import build_model, dense_head
from detr3d.models.dense_head import CentreHeatmapHead, centre_heatmap_loss, centre_heatmap_targets
from detr3d.training.loop import train


def _box(x: float, y: float, z: float, size: float = 2.0) -> list[float]:
    return [x, y, z, size, size, size, 0.0, 0.0, 0.0]


def _targets(boxes: list[list[float]], labels: list[int], **kwargs):
    return centre_heatmap_targets(
        [torch.tensor(boxes, dtype=torch.float64).reshape(-1, 9)],
        [torch.tensor(labels, dtype=torch.long)],
        pinhole_lidar2img(),
        IMAGE,
        FEATURE,
        **kwargs,
    )


def test_centre_lands_on_the_projected_pixel_with_its_log_depth():
    # (20, -1.6, 0.8): u = 64 + 100 * 1.6 / 20 = 72, v = 32 - 100 * 0.8 / 20 = 28 -> feature pixel (3, 9).
    heatmap, depth, weight = _targets([_box(20.0, -1.6, 0.8)], [3])
    assert heatmap.shape == (1, 1, 10, *FEATURE) and depth.shape == weight.shape == (1, 1, *FEATURE)
    assert heatmap[0, 0, 3, 3, 9] == 1.0 and int(heatmap.eq(1.0).sum()) == 1
    assert heatmap[0, 0, [k for k in range(10) if k != 3]].abs().max() == 0  # other classes empty
    assert weight.count_nonzero() == 1 and weight[0, 0, 3, 9] == 1.0  # the centre alone
    assert depth[0, 0, 3, 9] == pytest.approx(math.log(20.0))
    # A 2 m box at 19-21 m spans 100 * 2 / 19 = 10.5 image px = 1.3 feature px: sigma clamps to 0.5.
    assert heatmap[0, 0, 3, 3, 10] == pytest.approx(math.exp(-1 / (2 * 0.25)))
    assert heatmap[0, 0, 3, 4, 10] == pytest.approx(math.exp(-2 / (2 * 0.25)))


def test_large_near_box_gets_a_wide_gaussian():
    # A 6 m box at 10 m: corners from depth 7 to 13 m; x extent 100 * 3 / 7 * 2 = 85.7 image px = 10.7 px.
    heatmap, depth, weight = _targets([_box(10.0, 0.0, 0.0, size=6.0)], [0])
    sigma = (2 * FOCAL * 3.0 / 7.0) * (FEATURE[1] / IMAGE[1]) / 6.0
    peak_row, peak_col = 4, 8
    assert heatmap[0, 0, 0, peak_row, peak_col] == 1.0
    two_off = math.exp(-4 / (2 * sigma**2))  # 0.53
    assert heatmap[0, 0, 0, peak_row, peak_col + 2] == pytest.approx(two_off, rel=1e-6)
    # However wide the Gaussian, the depth is supervised at the centre pixel only, with the centre's depth.
    assert weight.count_nonzero() == 1 and weight[0, 0, peak_row, peak_col] == 1.0
    assert depth[0, 0, peak_row, peak_col] == pytest.approx(math.log(10.0))


def test_behind_outside_and_nan_boxes_give_no_target():
    heatmap, depth, weight = _targets(
        [_box(-10.0, 0.0, 0.0), _box(10.0, -30.0, 0.0), [math.nan] * 9, _box(0.05, 0.0, 0.0, 0.01)],
        [0, 1, 2, 3],
    )
    assert heatmap.abs().max() == 0 and not weight.any() and depth.abs().max() == 0


def test_nearest_centre_owns_the_depth_pixel_and_classes_keep_their_peaks():
    heatmap, depth, weight = _targets([_box(40.0, -3.2, 1.6), _box(20.0, -1.6, 0.8)], [0, 5])
    assert weight.count_nonzero() == 1 and depth[0, 0, 3, 9] == pytest.approx(math.log(20.0))
    assert heatmap[0, 0, 0, 3, 9] == 1.0 and heatmap[0, 0, 5, 3, 9] == 1.0


def test_a_centre_inside_another_box_gaussian_keeps_its_own_depth():
    # A large near box (centre pixel (4, 8), sigma 1.8 px) and a small far one two pixels to its right:
    # each centre pixel is supervised with its own box's depth, the pixel between them not at all.
    heatmap, depth, weight = _targets([_box(10.0, 0.0, 0.0, size=6.0), _box(40.0, -8.0, 0.0)], [0, 1])
    assert heatmap[0, 0, 1, 4, 10] == 1.0 and heatmap[0, 0, 0, 4, 8] == 1.0
    assert depth[0, 0, 4, 10] == pytest.approx(math.log(40.0)) and weight[0, 0, 4, 10] == 1.0
    assert depth[0, 0, 4, 8] == pytest.approx(math.log(10.0)) and weight[0, 0, 4, 8] == 1.0
    assert weight[0, 0, 4, 9] == 0.0 and weight.count_nonzero() == 2


def test_loss_vanishes_for_perfect_logits_and_uses_the_normaliser():
    heatmap, depth, weight = _targets([_box(20.0, -1.6, 0.8), _box(30.0, 6.0, 0.0)], [3, 7])
    assert weight.count_nonzero() == 2
    logits = torch.where(heatmap.eq(1.0), 30.0, -30.0)
    prediction = torch.cat((logits, depth[:, :, None]), dim=2)
    assert float(centre_heatmap_loss(prediction, heatmap, depth, weight)) < 1e-6
    zero = torch.zeros_like(prediction)
    plain = centre_heatmap_loss(zero, heatmap, depth, weight)
    doubled = centre_heatmap_loss(zero, heatmap, depth, weight, num_reduce=lambda n: 2 * n)
    assert float(plain) > 1.0
    torch.testing.assert_close(doubled, plain / 2)


def test_dense_depth_weight_scales_only_the_depth_term():
    heatmap, depth, weight = _targets([_box(20.0, -1.6, 0.8), _box(30.0, 6.0, 0.0)], [3, 7])
    logits = torch.where(heatmap.eq(1.0), 30.0, -30.0)
    prediction = torch.cat((logits, depth[:, :, None] + 0.2), dim=2)  # log depth 0.2 off on both centres
    assert float(centre_heatmap_loss(prediction, heatmap, depth, weight)) == pytest.approx(0.2, abs=1e-5)
    weighted = centre_heatmap_loss(prediction, heatmap, depth, weight, dense_depth_weight=5.0)
    assert float(weighted) == pytest.approx(1.0, abs=1e-5)
    prediction[:, :, 3] = 0.0  # class 3's logits at 0: the focal term is the same at any depth weight
    focal = centre_heatmap_loss(prediction, heatmap, depth, weight, dense_depth_weight=0.0)
    torch.testing.assert_close(
        centre_heatmap_loss(prediction, heatmap, depth, weight, dense_depth_weight=5.0), focal + 1.0
    )


def test_targets_reject_labels_outside_the_classes():
    with pytest.raises(ValueError, match=r"gt_labels\[0\]"):
        _targets([_box(20.0, 0.0, 0.0)], [10])


def test_loss_rejects_mismatched_predictions():
    heatmap, depth, weight = _targets([_box(20.0, 0.0, 0.0)], [0])
    with pytest.raises(ValueError, match="prediction"):
        centre_heatmap_loss(torch.zeros(1, 1, 10, *FEATURE), heatmap, depth, weight)


def test_head_starts_at_the_focal_prior_and_20_m():
    head = CentreHeatmapHead(16, num_classes=10)
    out = head([torch.randn(2, 3, 16, *FEATURE)])
    assert out.shape == (2, 3, 11, *FEATURE)
    torch.testing.assert_close(out[:, :, :10].sigmoid(), torch.full_like(out[:, :, :10], 0.01))
    torch.testing.assert_close(out[:, :, 10], torch.full_like(out[:, :, 10], 3.0))


@pytest.mark.slow
def test_model_runs_the_dense_head_only_in_training_and_logs_its_loss(tmp_path, monkeypatch):
    from detr3d.datasets.sample import collate
    from detr3d.datasets.synthetic import SyntheticNuScenes

    assert ModelConfig().dense_head is False and demo_model().dense_head is True
    torch.manual_seed(0)
    model = build_model(demo_model(num_queries=20, num_layers=2, embed_dims=32, dense_head=True))
    data = SyntheticNuScenes("train", num_samples=2, image_scale=0.04)
    batch = collate([data[0]])
    out = model(batch["images"], batch["lidar2img"], batch["image_size"])
    assert out[-1]["dense_logits"].shape[:3] == (1, 6, 11)
    model.eval()
    assert "dense_logits" not in model(batch["images"], batch["lidar2img"], batch["image_size"])[-1]
    before = model.dense_head.out.weight.detach().clone()
    depth_weights = []

    def recording_loss(*args, **kwargs):
        depth_weights.append(kwargs["dense_depth_weight"])
        return centre_heatmap_loss(*args, **kwargs)

    monkeypatch.setattr(dense_head, "centre_heatmap_loss", recording_loss)
    cfg = TrainConfig(
        total_steps=2,
        warmup_steps=1,
        log_every=1,
        progress=False,
        photometric=False,
        dense_depth_weight=3.0,
    )
    with torch.random.fork_rng():
        train(model, data, cfg, tmp_path)
    assert not torch.equal(model.dense_head.out.weight, before)  # trained by its loss
    assert depth_weights == [3.0, 3.0]  # the configured depth weight reaches the loss
    with pytest.raises(ValueError, match="dense_depth_weight"):
        TrainConfig(dense_depth_weight=-1.0)

    rows = read_log(tmp_path)
    dense = [r["loss_dense"] for r in rows if r["event"] == "train"]
    assert len(dense) == 2 and all(math.isfinite(v) and v > 0 for v in dense)
