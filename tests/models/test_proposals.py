"""Queries from the centre heatmap (detr3d.models.proposals): peak picking, lifting a peak back to 3D (against a
hand-computed pinhole camera and round trips through the heatmap targets on the real rig), and the wiring
into the head and the model (appended queries, detached points, errors naming the argument)."""

from __future__ import annotations

import math

import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path
from pinhole_camera import FEATURE, IMAGE, pinhole_lidar2img  # tests/ is on sys.path

from detr3d.boxes import PC_RANGE
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.models import build_model
from detr3d.models.dense_head import centre_heatmap_targets
from detr3d.models.head import Detr3DHead
from detr3d.models.proposals import dense_proposals, heatmap_peaks, lift_peaks


def _logits(batch: int, cams: int, classes: int, size=FEATURE) -> torch.Tensor:
    out = torch.full((batch, cams, classes + 1, *size), -6.0)
    out[:, :, classes] = 2.0  # log depth everywhere
    return out


def test_peaks_are_the_strongest_local_maxima_with_their_class_camera_pixel_and_depth():
    logits = _logits(2, 3, 4)
    logits[0, 2, 1, 5, 7] = 3.0  # the best peak of sample 0
    logits[0, 2, 1, 5, 8] = 2.9  # its neighbour: not a local maximum, must not be picked
    logits[0, 2, 4, 5, 7] = math.log(30.0)
    logits[0, 0, 3, 0, 0] = 1.0  # a corner peak
    logits[0, 1, 3, 0, 0] = 0.0  # same pixel, another camera: a peak of its own
    logits[1, 1, 0, 7, 15] = 2.0
    peaks = heatmap_peaks(logits, num_classes=4, num_proposals=3)
    assert peaks["labels"][0].tolist() == [1, 3, 3]
    assert peaks["cams"][0].tolist() == [2, 0, 1]
    assert peaks["rows"][0].tolist() == [5, 0, 0] and peaks["cols"][0].tolist() == [7, 0, 0]
    assert peaks["log_depth"][0, 0] == pytest.approx(math.log(30.0))
    assert peaks["scores"][0].tolist() == pytest.approx(torch.sigmoid(torch.tensor([3.0, 1.0, 0.0])).tolist())
    # Sample 1 has one peak above the flat background; every background pixel ties as a local maximum.
    assert (peaks["labels"][1, 0], peaks["cams"][1, 0], peaks["rows"][1, 0], peaks["cols"][1, 0]) == (
        0,
        1,
        7,
        15,
    )
    assert peaks["scores"][1, 1:].tolist() == pytest.approx([torch.sigmoid(torch.tensor(-6.0)).item()] * 2)


def test_peaks_fill_in_with_the_next_best_pixels_when_there_are_too_few():
    logits = _logits(1, 1, 1, size=(1, 3))
    logits[0, 0, 0, 0] = torch.tensor([0.0, 1.0, 0.5])  # one local maximum
    peaks = heatmap_peaks(logits, num_classes=1, num_proposals=3)
    assert peaks["cols"][0].tolist() == [1, 2, 0]  # the peak, then the rest by score
    with pytest.raises(ValueError, match="num_proposals: expected 1 .. 3"):
        heatmap_peaks(logits, num_classes=1, num_proposals=4)
    with pytest.raises(ValueError, match="dense_logits: expected"):
        heatmap_peaks(logits, num_classes=2, num_proposals=1)


def test_peaks_do_not_depend_on_the_memory_format():
    logits = torch.randn(2, 6, 11, 8, 16)
    channels_last = logits.flatten(0, 1).contiguous(memory_format=torch.channels_last).view(logits.shape)
    assert not channels_last.is_contiguous()
    a, b = heatmap_peaks(logits, 10, 40), heatmap_peaks(channels_last, 10, 40)
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_a_peak_lifts_to_its_pixel_centre_at_its_depth():
    # Feature pixel (3, 9) is image pixel centre (u, v) = (76, 28); at depth 20 m the lidar point is
    # x = 20, y = -(76 - 64) * 20 / 100 = -2.4, z = -(28 - 32) * 20 / 100 = 0.8.
    peaks = {
        "cams": torch.tensor([[0]]),
        "rows": torch.tensor([[3]]),
        "cols": torch.tensor([[9]]),
        "log_depth": torch.tensor([[math.log(20.0)]]),
    }
    points = lift_peaks(peaks, pinhole_lidar2img(), IMAGE, FEATURE, PC_RANGE)
    lo, hi = torch.tensor(PC_RANGE[:3], dtype=torch.float64), torch.tensor(PC_RANGE[3:], dtype=torch.float64)
    metres = points[0, 0] * (hi - lo) + lo
    torch.testing.assert_close(metres, torch.tensor([20.0, -2.4, 0.8], dtype=torch.float64))
    # 200 m away lies outside pc_range: clamped to its border.
    peaks["log_depth"] = torch.tensor([[math.log(200.0)]])
    far = lift_peaks(peaks, pinhole_lidar2img(), IMAGE, FEATURE, PC_RANGE, eps=1e-3)
    assert far[0, 0, 0] == pytest.approx(1 - 1e-3)


def test_the_heatmap_targets_round_trip_to_the_box_centres_on_the_real_rig():
    # Logits that are exactly the targets (peaks at the centres' pixels, their log depth there) must give
    # proposals at every visible box centre, up to where in its feature pixel the centre fell.
    sample = SyntheticNuScenes("train", num_samples=1, image_scale=0.14)[0]
    lidar2img, size = sample["lidar2img"][None].double(), sample["image_size"]
    feature = (size[0] // 8, size[1] // 8)
    heatmap, depth, depth_weight = centre_heatmap_targets(
        [sample["gt_boxes"].double()], [sample["gt_labels"]], lidar2img, size, feature
    )
    logits = torch.cat((torch.logit(heatmap.clamp(1e-4, 1 - 1e-4)), depth[:, :, None]), dim=2)
    visible = int(heatmap.eq(1.0).sum())
    assert visible >= 5  # else the scene does not test much
    proposals = dense_proposals(logits, lidar2img, size, PC_RANGE, 10, visible)
    lo, hi = torch.tensor(PC_RANGE[:3], dtype=torch.float64), torch.tensor(PC_RANGE[3:], dtype=torch.float64)
    points = proposals["reference_points"][0] * (hi - lo) + lo  # (visible, 3) metres
    homo = torch.cat((points, torch.ones_like(points[:, :1])), dim=1)
    centres = sample["gt_boxes"][:, :3].double()
    checked = 0
    for cam in range(lidar2img.shape[1]):
        cam_xyz = homo @ lidar2img[0, cam].T
        for box, label in zip(centres, sample["gt_labels"].tolist(), strict=True):
            gt = lidar2img[0, cam] @ torch.cat((box, box.new_ones(1)))
            if gt[2] < 0.1:
                continue
            col, row = int(gt[0] / gt[2] * feature[1] / size[1]), int(gt[1] / gt[2] * feature[0] / size[0])
            if not (0 <= row < feature[0] and 0 <= col < feature[1]) or not depth_weight[0, cam, row, col]:
                continue
            if depth[0, cam, row, col] != math.log(gt[2]):
                continue  # another, nearer centre owns this pixel's depth
            # A proposal in this camera lands in the same feature pixel at the same depth, with that label.
            u = cam_xyz[:, 0] / cam_xyz[:, 2] * feature[1] / size[1]
            v = cam_xyz[:, 1] / cam_xyz[:, 2] * feature[0] / size[0]
            same = (u.floor() == col) & (v.floor() == row) & torch.isclose(cam_xyz[:, 2], gt[2], rtol=1e-6)
            assert same.any(), f"camera {cam}: no proposal for the box at {box.tolist()}"
            assert label in proposals["labels"][0][same].tolist()
            checked += 1
    assert checked >= 5


def test_head_appends_the_proposals_after_the_learned_queries():
    head = Detr3DHead(num_queries=5, embed_dims=16, num_layers=2, num_cams=2, num_proposals=3).eval()
    feats = [torch.randn(1, 2, 16, 8 >> i, 12 >> i) for i in range(4)]
    lidar2img = torch.eye(4).expand(1, 2, 4, 4).clone()
    points = torch.rand(1, 3, 3, requires_grad=True)
    proposals = {"reference_points": points, "labels": torch.tensor([[0, 9, 4]])}
    out = head(feats, lidar2img, (64, 96), proposals)
    assert out[0]["cls_logits"].shape == (1, 8, 10) and out[1]["box_code"].shape == (1, 8, 10)
    assert torch.equal(out[0]["reference_points"][:, 5:], points.detach())
    assert torch.equal(out[0]["reference_points"][0, :5], head.initial_reference_points().detach())
    lo, hi = torch.tensor(PC_RANGE[:3]), torch.tensor(PC_RANGE[3:])
    for layer in out:  # the centre offsets start at zero: every layer's first boxes sit on the proposals
        centres = layer["box_code"][0, 5:][:, [0, 1, 4]]
        torch.testing.assert_close(centres, (points[0] * (hi - lo) + lo).detach(), rtol=0, atol=1e-3)
    out[-1]["box_code"].sum().backward()
    assert points.grad is None  # detached: the set loss does not reach through the peaks
    for bad, message in (
        (None, "expects 3 proposals"),
        (
            {"reference_points": points[:, :2], "labels": proposals["labels"]},
            r"reference_points'\]: expected",
        ),
        ({"reference_points": points, "labels": torch.tensor([[0, 10, 4]])}, r"labels'\]: expected class"),
    ):
        with pytest.raises(ValueError, match=message):
            head(feats, lidar2img, (64, 96), bad)
    plain = Detr3DHead(num_queries=5, embed_dims=16, num_layers=1, num_cams=2)
    with pytest.raises(ValueError, match="num_proposals=0"):
        plain(feats, lidar2img, (64, 96), proposals)
    with pytest.raises(ValueError, match="num_proposals: expected"):
        Detr3DHead(num_proposals=-1)


def _head_with_three_proposals():
    """A small eval-mode head (5 learned queries + 3 proposals, 2 cameras), its inputs and proposals."""
    torch.manual_seed(0)
    head = Detr3DHead(num_queries=5, embed_dims=16, num_layers=2, num_cams=2, num_proposals=3).eval()
    feats = [torch.randn(1, 2, 16, 8 >> i, 12 >> i) for i in range(4)]
    lidar2img = torch.eye(4).expand(1, 2, 4, 4).clone()
    proposals = {"reference_points": torch.rand(1, 3, 3), "labels": torch.tensor([[0, 9, 4]])}
    return head, feats, lidar2img, proposals


def test_the_class_prior_is_added_to_the_proposal_queries_only():
    head, feats, lidar2img, proposals = _head_with_three_proposals()
    prior = torch.randn(1, 3, 10, requires_grad=True)
    plain = head(feats, lidar2img, (64, 96), proposals)
    with_prior = head(feats, lidar2img, (64, 96), {**proposals, "class_prior": prior})
    for a, b in zip(plain, with_prior, strict=True):
        assert torch.equal(a["cls_logits"][:, :5], b["cls_logits"][:, :5])
        torch.testing.assert_close(b["cls_logits"][:, 5:] - a["cls_logits"][:, 5:], prior.detach())
        assert torch.equal(a["box_code"], b["box_code"])
    with_prior[-1]["cls_logits"].sum().backward()
    assert prior.grad is None
    with pytest.raises(ValueError, match=r"class_prior'\]: expected shape \(1, 3, 10\)"):
        head(feats, lidar2img, (64, 96), {**proposals, "class_prior": prior[..., :9]})


def test_peaks_carry_every_class_logit_of_their_pixel():
    logits = torch.randn(2, 3, 11, 6, 7)
    peaks = heatmap_peaks(logits, 10, 4)
    for b in range(2):
        for j in range(4):
            cam, row, col = (int(peaks[key][b, j]) for key in ("cams", "rows", "cols"))
            assert torch.equal(peaks["class_logits"][b, j], logits[b, cam, :10, row, col])
            assert peaks["scores"][b, j] == torch.sigmoid(logits[b, cam, peaks["labels"][b, j], row, col])


def test_the_proposals_class_prior_is_the_peaks_own_class_only():
    """Two classes peaking on one pixel must not both enter decoding as the stronger class (duplicates)."""
    logits = torch.full((1, 2, 11, 5, 6), -8.0)
    logits[0, 1, 0, 2, 3] = 3.0  # car
    logits[0, 1, 1, 2, 3] = 1.0  # truck, same pixel
    lidar2img = torch.eye(4).expand(1, 2, 4, 4).clone()
    out = dense_proposals(logits, lidar2img, (40, 48), PC_RANGE, 10, 2)
    assert out["labels"].tolist() == [[0, 1]]
    expected = torch.zeros(1, 2, 10)
    expected[0, 0, 0], expected[0, 1, 1] = 3.0, 1.0
    assert torch.equal(out["class_prior"], expected)


def test_model_with_proposal_queries_uses_the_dense_head_in_every_mode():
    cfg = demo_model(num_queries=10, num_layers=2, embed_dims=32, num_proposals=6)
    model = build_model(cfg)
    sample = SyntheticNuScenes("train", num_samples=1, image_scale=0.06)[0]
    images, lidar2img = sample["images"][None], sample["lidar2img"][None]
    out = model(images, lidar2img, sample["image_size"])
    assert out[-1]["cls_logits"].shape == (1, 16, 10) and "dense_logits" in out[-1]
    # The set loss reaches the dense head only through its own loss, never through the proposal points.
    sum(o["cls_logits"].sum() + o["box_code"].sum() for o in out).backward()
    assert all(p.grad is None for p in model.dense_head.parameters())
    model.eval()
    with torch.no_grad():
        out = model(images, lidar2img, sample["image_size"])
        expected = dense_proposals(
            model.dense_head(model.extract_features(images)), lidar2img, sample["image_size"], PC_RANGE, 10, 6
        )
    assert "dense_logits" not in out[-1]
    assert torch.equal(out[0]["reference_points"][:, 10:], expected["reference_points"])


def test_too_many_proposals_for_tiny_images_is_a_clear_error():
    model = build_model(demo_model(num_queries=4, num_layers=1, embed_dims=32, num_proposals=500))
    images = torch.zeros(1, 6, 3, 16, 32)  # stride-8 map of 2x4 pixels: 6 x 10 x 8 = 480 candidates
    lidar2img = torch.eye(4).expand(1, 6, 4, 4).clone()
    with pytest.raises(ValueError, match=r"num_proposals: expected 1 \.\. 480 .* got 500"):
        model(images, lidar2img)


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"num_proposals": 5, "dense_head": False}, "num_proposals: needs dense_head"),
        ({"num_proposals": -1}, "num_proposals: expected a non-negative int"),
        ({"num_proposals": True}, "num_proposals: expected a non-negative int"),
    ],
)
def test_config_rejects_bad_proposal_settings(overrides, message):
    with pytest.raises(ValueError, match=message):
        demo_model(**overrides)
