"""`detr3d.viz`: the corner projection against hand computations, and the PNGs (files, not pixels)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from detr3d.cli import main
from detr3d.config import ModelConfig
from detr3d.datasets.rig import camera_rig
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.models import build_model
from detr3d.viz import plot_bev, plot_cameras, project_corners, run_sample, visualize

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TINY = ["--image-scale", "0.04", "--layers", "2", "--queries", "20", "--depth", "18", "--embed-dims", "32"]


@pytest.fixture(autouse=True)
def _restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _box(centre, width, length, height, yaw=0.0):
    return np.array([[*centre, width, length, height, yaw, 0.0, 0.0]])


# ------------------------------------------------------------------------------------------ projection


def test_a_small_box_on_the_optical_axis_projects_to_the_principal_point():
    rig = camera_rig(0.14)
    for n in range(len(rig.cam_names)):
        centre = (rig.cam2lidar[n] @ np.array([0.0, 0.0, 12.0, 1.0]))[:3]  # 12 m along the optical axis
        pixels, in_front = project_corners(_box(centre, 1e-6, 1e-6, 1e-6), rig.lidar2img, rig.image_size)
        assert pixels.shape == (6, 1, 8, 2) and in_front.shape == (6, 1, 8)
        assert in_front[n].all()
        cx, cy = rig.intrinsics[n, 0, 2], rig.intrinsics[n, 1, 2]
        np.testing.assert_allclose(pixels[n, 0], np.tile([cx, cy], (8, 1)), atol=1e-4)


def _camera_looking_along_y(f=500.0, cx=320.0, cy=240.0, position=(1.0, 2.0, 1.5)):
    """lidar2img of a pinhole at ``position`` looking along lidar +y: cam x = lidar x, cam y = -lidar z,
    cam z = lidar y (an independent construction: K and the extrinsics by hand)."""
    k = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
    rot = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64)  # lidar -> camera axes
    lidar2cam = np.eye(4)
    lidar2cam[:3, :3] = rot
    lidar2cam[:3, 3] = -rot @ np.asarray(position)
    return k @ lidar2cam


def test_corners_of_a_known_box_match_a_hand_computation():
    f, cx, cy, (px, py, pz) = 500.0, 320.0, 240.0, (1.0, 2.0, 1.5)
    lidar2img = _camera_looking_along_y(f, cx, cy, (px, py, pz))
    centre, (w, length, h) = (1.0, 12.0, 1.5), (2.0, 4.0, 2.0)  # yaw 0: length along lidar x, width along y
    pixels, in_front = project_corners(_box(centre, w, length, h), lidar2img[None], (480, 640))
    # Corner order: front face (+l/2) then back face; per face (+w, +h), (-w, +h), (-w, -h), (+w, -h).
    signs = [
        (1, 1, 1),
        (1, -1, 1),
        (1, -1, -1),
        (1, 1, -1),
        (-1, 1, 1),
        (-1, -1, 1),
        (-1, -1, -1),
        (-1, 1, -1),
    ]
    expected = []
    for sx, sy, sz in signs:
        x, y, z = centre[0] + sx * length / 2, centre[1] + sy * w / 2, centre[2] + sz * h / 2
        xc, yc, zc = x - px, -(z - pz), y - py
        expected.append((f * xc / zc + cx, f * yc / zc + cy))
    np.testing.assert_allclose(pixels[0, 0], np.array(expected), rtol=0, atol=1e-9)
    assert in_front.all()
    # corner 0 explicitly: (3, 13, 2.5) -> camera (2, -1, 11)
    np.testing.assert_allclose(pixels[0, 0, 0], (f * 2 / 11 + cx, -f / 11 + cy))


def test_yaw_turns_the_corners_and_boxes_behind_are_masked():
    lidar2img = _camera_looking_along_y()
    turned, _ = project_corners(_box((1.0, 12.0, 1.5), 2.0, 4.0, 2.0, np.pi / 2), lidar2img[None], (480, 640))
    swapped, _ = project_corners(_box((1.0, 12.0, 1.5), 4.0, 2.0, 2.0, 0.0), lidar2img[None], (480, 640))
    # a quarter turn of a 2 x 4 box covers the footprint of the 4 x 2 box (the same corner set)
    np.testing.assert_allclose(np.sort(turned[0, 0], axis=0), np.sort(swapped[0, 0], axis=0), atol=1e-9)
    _, behind = project_corners(_box((1.0, -10.0, 1.5), 2.0, 4.0, 2.0), lidar2img[None], (480, 640))
    assert not behind.any()
    _, straddling = project_corners(_box((1.0, 2.0, 1.5), 2.0, 4.0, 2.0), lidar2img[None], (480, 640))
    assert straddling[0, 0].tolist() == [True, False, False, True, True, False, False, True]


def test_project_corners_agrees_with_the_dataset_rig_and_rejects_bad_shapes():
    ds = SyntheticNuScenes("val", num_samples=1, image_scale=0.14)
    sample = ds.annotations(0)
    pixels, in_front = project_corners(sample["gt_boxes"], ds.lidar2img, ds.image_size)
    k = len(sample["gt_boxes"])
    assert pixels.shape == (6, k, 8, 2) and in_front.shape == (6, k, 8)
    assert in_front.any(axis=(0, 2)).all()  # every gt box is in front of some camera
    with pytest.raises(ValueError, match="boxes"):
        project_corners(np.zeros((3, 7)), ds.lidar2img, ds.image_size)
    with pytest.raises(ValueError, match="lidar2img"):
        project_corners(np.zeros((3, 9)), np.eye(4), ds.image_size)
    with pytest.raises(ValueError, match="image_size"):
        project_corners(np.zeros((3, 9)), ds.lidar2img, (0, 10))


# ------------------------------------------------------------------------------------------------ PNGs


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = ModelConfig(depth=18, num_queries=20, num_layers=2, embed_dims=32, frozen_stages=-1, norm="batch")
    return build_model(cfg).eval(), SyntheticNuScenes("val", num_samples=2, image_scale=0.04)


def _assert_png(path, min_bytes=5_000):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > min_bytes


def test_run_sample_gives_every_layer_and_the_priors(tiny):
    model, ds = tiny
    torch.set_num_threads(1)
    view = run_sample(model, ds, 1, max_num=30)
    assert len(view["layers"]) == 2 and view["priors"].shape == (20, 3)
    np.testing.assert_allclose(view["layers"][0]["reference_points"], view["priors"], atol=1e-5)
    assert view["images"].dtype == np.uint8 and view["images"].shape[0] == 6
    assert tuple(view["image_size"]) == view["images"].shape[1:3]
    for layer in view["layers"]:
        assert layer["boxes"].shape[1] == 9 and len(layer["scores"]) == len(layer["labels"]) <= 30
    assert model.training is False


@pytest.mark.slow
def test_visualize_writes_both_pngs(tiny, tmp_path):
    model, ds = tiny
    torch.set_num_threads(1)
    paths = visualize(model, ds, 0, tmp_path, score_threshold=0.0, max_num=20, dpi=60)
    assert sorted(paths) == ["bev", "cameras"]
    for path in paths.values():
        assert path.parent == tmp_path
        _assert_png(path)
    view = run_sample(model, ds, 0)
    _assert_png(plot_bev(view, tmp_path / "b.png", score_threshold=1.0))  # nothing predicted: gt only
    _assert_png(plot_cameras(view, tmp_path / "c.png", score_threshold=0.0, layer=0, show_gt=False))
    with pytest.raises(ValueError, match="score_threshold"):
        visualize(model, ds, 0, tmp_path, score_threshold=2.0)


def test_missing_matplotlib_is_a_clear_error(tiny, tmp_path, monkeypatch):
    model, ds = tiny
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(ImportError, match=r"detr3d\[viz\]"):
        visualize(model, ds, 0, tmp_path)


@pytest.mark.slow
def test_cli_visualize(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["--num-samples", "1", "--steps", "1", "--quiet", "--threads", "1", *TINY]
    assert main(["train", "--out", str(run), *args]) == 0
    ckpt = str(run / "last.pth")
    out = tmp_path / "pictures"
    common = ["--checkpoint", ckpt, "--num-samples", "2", "--out-dir", str(out), "--threads", "1"]
    assert main(["visualize", *common, "--index", "1", "--score-threshold", "0.0", "--dpi", "50"]) == 0
    assert "camera view" in capsys.readouterr().out
    for name in ("val_1_bev.png", "val_1_cameras.png"):
        _assert_png(out / name, 2_000)
    assert main(["visualize", *common, "--index", "5"]) == 2
    assert "--index" in capsys.readouterr().err
