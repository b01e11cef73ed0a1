"""The embedded procedural dataset and the camera rig: contract, determinism, geometry, motion, labels."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from functools import cache
from importlib import resources

import numpy as np
import pytest
import torch
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from detr3d.classes import ATTRIBUTES, CLASSES, attribute_from_speed
from detr3d.datasets import rig as rig_mod
from detr3d.datasets.sample import NORMALIZATIONS, collate
from detr3d.datasets.synthetic import (
    PC_RANGE,
    SyntheticNuScenes,
)
from detr3d.geometry import lidar_to_global, quaternion_to_matrix

CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
MEAN_SIZE = {  # nuScenes mean (w, l, h)
    "car": (1.95, 4.62, 1.73),
    "truck": (2.51, 6.93, 2.84),
    "trailer": (2.90, 12.29, 3.87),
    "bus": (2.94, 11.19, 3.47),
    "construction_vehicle": (2.73, 6.37, 3.19),
    "bicycle": (0.60, 1.70, 1.28),
    "motorcycle": (0.77, 2.11, 1.47),
    "pedestrian": (0.67, 0.73, 1.77),
    "traffic_cone": (0.41, 0.41, 1.07),
    "barrier": (2.53, 0.50, 0.98),
}


@cache
def dataset(split: str = "train", scale: float = 0.14) -> SyntheticNuScenes:
    return SyntheticNuScenes(split, num_samples=60, image_scale=scale)


@cache
def rendered(index: int, split: str = "train") -> dict:
    return dataset(split).render_sample(index)


def json_rig() -> dict:
    text = resources.files("detr3d.datasets").joinpath("nuscenes_rig_n015.json").read_text()
    return json.loads(text)


def independent_lidar2img(scale: float) -> np.ndarray:
    """K4 @ inv(cam2lidar) from the JSON with scipy rotations; (6, 4, 4) float64."""
    sensors = json_rig()["sensors"]

    def pose(entry: dict) -> np.ndarray:
        w, x, y, z = entry["rotation"]
        mat = np.eye(4)
        mat[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        mat[:3, 3] = entry["translation"]
        return mat

    h, w = round(900 * scale), round(1600 * scale)
    out = []
    for name in CAMS:
        k4 = np.eye(4)
        k4[:3, :3] = np.array(sensors[name]["camera_intrinsic"]) * np.array([[w / 1600], [h / 900], [1.0]])
        cam2lidar = np.linalg.inv(pose(sensors["LIDAR_TOP"])) @ pose(sensors[name])
        out.append(k4 @ np.linalg.inv(cam2lidar))
    return np.stack(out)


def box_corners(box: np.ndarray, grow: float = 0.0) -> np.ndarray:
    """(8, 3) corners of a contract box (cx, cy, cz, w, l, h, yaw, ...): l along yaw, w across."""
    cx, cy, cz, width, length, height, yaw = box[:7]
    xs, ys, zs = (
        (length / 2 + grow) * np.array([-1, 1]),
        (width / 2 + grow) * np.array([-1, 1]),
        (height / 2 + grow) * np.array([-1, 1]),
    )
    local = np.array([[x, y, z] for x in xs for y in ys for z in zs])
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ rot.T + np.array([cx, cy, cz])


def project(lidar2img: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (u, v) (P, 2) and depth (P,) of lidar points (P, 3) through one camera's lidar2img."""
    hom = np.c_[points, np.ones(len(points))] @ lidar2img.T
    return hom[:, :2] / hom[:, 2:3], hom[:, 2]


# ------------------------------------------------------------------------------------------------ rig


def test_rig_loads_from_package_and_quaternions_match_scipy() -> None:
    rig = rig_mod.load_rig()
    assert tuple(rig["camera_order"]) == CAMS == rig_mod.CAM_NAMES
    for name, entry in rig["sensors"].items():
        w, x, y, z = entry["rotation"]
        expected = Rotation.from_quat([x, y, z, w]).as_matrix()
        mat = quaternion_to_matrix(entry["rotation"])
        np.testing.assert_allclose(mat, expected, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(mat @ mat.T, np.eye(3), atol=1e-12)
        pose = rig_mod.sensor_to_ego(name)
        np.testing.assert_allclose(pose[:3, 3], entry["translation"])
    with pytest.raises(ValueError, match="q: expected a finite non-zero quaternion"):
        rig_mod.sensor_to_ego({"rotation": [0.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="sensor"):
        rig_mod.sensor_to_ego("CAM_NOWHERE")


def test_rig_frames_follow_nuscenes() -> None:
    """LIDAR_TOP x points right and y forward; the front camera looks along ego +x."""
    lidar2ego = rig_mod.sensor_to_ego("LIDAR_TOP")
    np.testing.assert_allclose(lidar2ego[:3, 0], [0, -1, 0], atol=0.03)
    np.testing.assert_allclose(lidar2ego[:3, 1], [1, 0, 0], atol=0.03)
    assert lidar2ego[2, 3] == pytest.approx(1.84, abs=0.01)
    front = rig_mod.sensor_to_ego("CAM_FRONT")
    np.testing.assert_allclose(front[:3, 2], [1, 0, 0], atol=0.02)


@pytest.mark.parametrize("scale", [0.14, 0.1, 0.25])
def test_lidar2img_matches_independent_computation(scale: float) -> None:
    rig = rig_mod.camera_rig(scale)
    h, w = round(900 * scale), round(1600 * scale)
    assert rig.image_size == (h, w)
    assert rig.padded_size == (-(-h // 32) * 32, -(-w // 32) * 32)
    expected = independent_lidar2img(scale)
    np.testing.assert_allclose(rig.lidar2img, expected, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(rig.intrinsics @ np.linalg.inv(rig.cam2lidar), expected, rtol=1e-9, atol=1e-7)


def test_rig_validates_scale() -> None:
    for bad in (0.0, -0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="image_scale"):
            rig_mod.camera_rig(bad)


# ------------------------------------------------------------------------------------------- contract


def test_sample_matches_the_contract() -> None:
    ds = dataset()
    sample = ds[0]
    assert set(sample) == {
        "images",
        "image_size",
        "lidar2img",
        "gt_boxes",
        "gt_labels",
        "gt_attributes",
        "meta",
    }
    assert sample["image_size"] == (128, 224) and all(type(v) is int for v in sample["image_size"])
    assert sample["images"].dtype == torch.float32 and sample["images"].shape == (6, 3, 128, 224)
    assert torch.all(sample["images"][:, :, 126:] == 0)  # padding at the bottom
    assert sample["lidar2img"].dtype == torch.float32 and sample["lidar2img"].shape == (6, 4, 4)
    np.testing.assert_allclose(sample["lidar2img"].numpy(), independent_lidar2img(0.14), rtol=1e-5, atol=1e-3)
    m = sample["gt_boxes"].shape[0]
    assert sample["gt_boxes"].dtype == torch.float32 and sample["gt_boxes"].shape == (m, 9)
    assert sample["gt_labels"].dtype == torch.int64 and sample["gt_labels"].shape == (m,)
    assert sample["gt_attributes"].dtype == torch.int64 and sample["gt_attributes"].shape == (m,)
    assert torch.isfinite(sample["gt_boxes"]).all()
    meta = sample["meta"]
    assert meta["cam_names"] == list(CAMS)
    assert isinstance(meta["sample_token"], str) and len(meta["sample_token"]) == 32
    assert isinstance(meta["scene_token"], str) and isinstance(meta["timestamp"], int)
    for key in ("lidar2ego", "ego2global"):
        mat = meta[key]
        assert mat.dtype == np.float64 and mat.shape == (4, 4)
        np.testing.assert_allclose(mat[:3, :3] @ mat[:3, :3].T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(mat[3], [0, 0, 0, 1])
    assert np.linalg.norm(meta["ego2global"][:2, 3]) > 100  # a real global pose, not the identity
    assert meta["num_pts"].shape == (m,) and meta["num_pts"].dtype == np.int64
    assert meta["num_cams_visible"].shape == (m,) and meta["num_cams_visible"].dtype == np.int64
    assert ds.image_size == (128, 224) and len(ds) == 60


def test_images_are_normalised_raw_pixels() -> None:
    ds = dataset()
    sample, raw = ds[3], rendered(3)["images_uint8"]
    assert raw.dtype == np.uint8 and raw.shape == (6, 126, 224, 3)
    mean = torch.tensor(NORMALIZATIONS["pytorch"].mean).view(1, 3, 1, 1)
    std = torch.tensor(NORMALIZATIONS["pytorch"].std).view(1, 3, 1, 1)
    back = sample["images"][:, :, :126] * std + mean
    np.testing.assert_allclose(back.permute(0, 2, 3, 1).numpy(), raw, atol=1e-3)
    assert raw.std() > 20  # not a flat picture


def test_default_sizes_and_scale() -> None:
    assert len(SyntheticNuScenes("train")) == 700 and len(SyntheticNuScenes("val")) == 150
    small = SyntheticNuScenes("val", num_samples=2, image_scale=0.1)
    sample = small[1]
    assert sample["images"].shape == (6, 3, 96, 160) and sample["image_size"] == (96, 160)
    np.testing.assert_allclose(sample["lidar2img"].numpy(), independent_lidar2img(0.1), rtol=1e-5, atol=1e-3)


def test_collate_batches_samples() -> None:
    ds = dataset()
    batch = collate([ds[0], ds[1]])
    assert batch["images"].shape == (2, 6, 3, 128, 224)
    assert batch["lidar2img"].shape == (2, 6, 4, 4)
    assert batch["image_size"] == (128, 224)
    for key in ("gt_boxes", "gt_labels", "gt_attributes", "meta"):
        assert isinstance(batch[key], list) and len(batch[key]) == 2
    assert torch.equal(batch["gt_boxes"][1], ds[1]["gt_boxes"])
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    first = next(iter(loader))
    assert torch.equal(first["images"], batch["images"])
    with pytest.raises(ValueError, match="samples"):
        collate([])


def test_validation_names_the_argument() -> None:
    with pytest.raises(ValueError, match="split"):
        SyntheticNuScenes("test")
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="image_scale"):
            SyntheticNuScenes(image_scale=bad)
    with pytest.raises(ValueError, match="num_samples"):
        SyntheticNuScenes(num_samples=0)
    with pytest.raises(ValueError, match="seed"):
        SyntheticNuScenes(seed=-1)
    with pytest.raises(ValueError, match="samples_per_scene"):
        SyntheticNuScenes(samples_per_scene=0)
    ds = dataset()
    for bad in (60, -61, 10**6):
        with pytest.raises(ValueError, match="index"):
            ds[bad]
    with pytest.raises(IndexError):  # also an IndexError, so the sequence protocol stops iterating
        ds.render_sample(60)
    assert len(list(SyntheticNuScenes(num_samples=2, image_scale=0.05))) == 2


@pytest.mark.slow
def test_the_dataset_does_not_import_the_export() -> None:
    """No import cycle: export builds on the dataset, never the reverse (each imports cleanly first)."""
    code = (
        "import sys, detr3d.datasets.synthetic as s; "
        "assert 'detr3d.datasets.export' not in sys.modules and not hasattr(s, 'export_nuscenes'); "
        "import detr3d.datasets.export"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    subprocess.run([sys.executable, "-c", "import detr3d.datasets.export"], check=True)


# ---------------------------------------------------------------------------------------- determinism


def test_same_index_is_bit_identical() -> None:
    a = dataset()[7]
    b = SyntheticNuScenes("train", num_samples=60)[7]  # a fresh instance: no hidden state
    c = dataset()[7]
    for other in (b, c):
        for key in ("images", "lidar2img", "gt_boxes", "gt_labels", "gt_attributes"):
            assert torch.equal(a[key], other[key]), key
        assert a["meta"]["sample_token"] == other["meta"]["sample_token"]
        np.testing.assert_array_equal(a["meta"]["ego2global"], other["meta"]["ego2global"])
        np.testing.assert_array_equal(a["meta"]["num_pts"], other["meta"]["num_pts"])


@pytest.mark.slow
def test_splits_and_seeds_differ() -> None:
    train, val = dataset("train")[0], dataset("val")[0]
    other_seed = SyntheticNuScenes("train", num_samples=2, seed=1)[0]
    for other in (val, other_seed):
        assert other["meta"]["sample_token"] != train["meta"]["sample_token"]
        assert not torch.equal(other["images"], train["images"])
        assert other["gt_boxes"].shape != train["gt_boxes"].shape or not torch.equal(
            other["gt_boxes"], train["gt_boxes"]
        )
    tokens = {dataset("train").annotations(i)["meta"]["sample_token"] for i in range(60)}
    tokens |= {dataset("val").annotations(i)["meta"]["sample_token"] for i in range(60)}
    assert len(tokens) == 120


# ------------------------------------------------------------------------------------------- geometry


RENDER_INDICES = (0, 5, 11, 23, 38, 52)


def test_projected_centre_lands_on_the_rendered_box() -> None:
    """The pixel under each box centre shows that box, unless something nearer occludes it."""
    on_box = 0
    focal = rig_mod.camera_rig(0.14).intrinsics[:, 0, 0]
    for index in RENDER_INDICES:
        r = rendered(index)
        boxes, l2i = r["gt_boxes"].numpy().astype(np.float64), r["lidar2img"].numpy().astype(np.float64)
        ids, depth = r["ids"], r["depth"]
        h, w = ids.shape[1:]
        for cam in range(6):
            uv, z = project(l2i[cam], boxes[:, :3])
            for k, box in enumerate(boxes):
                u, v = uv[k]
                if z[k] < 1.0 or not (1 <= u < w - 1 and 1 <= v < h - 1):
                    continue
                if focal[cam] * min(box[3:6]) / z[k] < 4.0:  # thinner than 4 px: a ray may slip by
                    continue
                hit = ids[cam, int(v), int(u)]
                assert hit == k or depth[cam, int(v), int(u)] < z[k], (index, cam, k, hit)
                on_box += hit == k
    assert on_box >= 20


def test_rendered_pixels_lie_inside_the_projected_gt_box() -> None:
    """Every pixel labelled with box k falls in the 2D hull of k's corners (w across, l along yaw)."""
    checked = 0
    for index in RENDER_INDICES:
        r = rendered(index)
        boxes, l2i = r["gt_boxes"].numpy().astype(np.float64), r["lidar2img"].numpy().astype(np.float64)
        for cam in range(6):
            for k, box in enumerate(boxes):
                vs, us = np.nonzero(r["ids"][cam] == k)
                if len(us) == 0:
                    continue
                uv, z = project(l2i[cam], box_corners(box, grow=0.15))
                assert z.min() > 0.1
                centres_u, centres_v = us + 0.5, vs + 0.5
                assert centres_u.min() >= uv[:, 0].min() - 0.5 and centres_u.max() <= uv[:, 0].max() + 0.5
                assert centres_v.min() >= uv[:, 1].min() - 0.5 and centres_v.max() <= uv[:, 1].max() + 0.5
                checked += 1
    assert checked >= 30


def upright_in_ego(box: np.ndarray, lidar2ego: np.ndarray, grow: float) -> np.ndarray:
    """(8, 3) lidar-frame corners of the box as rendered: upright on the ego ground, heading = gt yaw."""
    centre = lidar2ego[:3, :3] @ box[:3] + lidar2ego[:3, 3]
    heading = lidar2ego[:3, :3] @ np.array([math.cos(box[6]), math.sin(box[6]), 0.0])
    ego_box = np.r_[centre, box[3:6], math.atan2(heading[1], heading[0])]
    corners = box_corners(ego_box, grow)
    return (corners - lidar2ego[:3, 3]) @ lidar2ego[:3, :3]  # ego -> lidar


def test_rendered_pixels_are_exact_ray_casts() -> None:
    """A pixel shows box k only if the ray through its centre (u + 0.5, v + 0.5) crosses k's silhouette."""
    checked = 0
    for index in RENDER_INDICES:
        r = rendered(index)
        boxes, l2i = r["gt_boxes"].numpy().astype(np.float64), r["lidar2img"].numpy().astype(np.float64)
        for cam in range(6):
            for k, box in enumerate(boxes):
                vs, us = np.nonzero(r["ids"][cam] == k)
                if len(us) < 3:
                    continue
                uv, _ = project(l2i[cam], upright_in_ego(box, r["meta"]["lidar2ego"], grow=0.003))
                hull = Delaunay(uv)
                assert np.all(hull.find_simplex(np.c_[us + 0.5, vs + 0.5]) >= 0), (index, cam, k)
                checked += 1
    assert checked >= 30


def test_pixel_counts_and_camera_counts_match_the_id_buffer() -> None:
    multi = 0
    for index in RENDER_INDICES:
        r = rendered(index)
        ids, meta = r["ids"], r["meta"]
        m = len(r["gt_labels"])
        per_cam = np.stack([np.bincount(c[c >= 0].ravel(), minlength=m) for c in ids])
        np.testing.assert_array_equal(meta["num_pts"], per_cam.sum(0))
        np.testing.assert_array_equal(meta["num_cams_visible"], (per_cam > 0).sum(0))
        assert ids.min() >= -1 and ids.max() < m
        multi += int((meta["num_cams_visible"] >= 2).sum())
    assert multi >= 3  # objects sit in the overlaps between adjacent cameras


def test_front_face_is_lighter_than_back_face() -> None:
    """Heading is visible: the pixel at the middle of a visible front face is brighter than a back face."""
    brightness = {1.0: [], -1.0: []}
    for index in RENDER_INDICES:
        r = rendered(index)
        boxes, l2i = r["gt_boxes"].numpy().astype(np.float64), r["lidar2img"].numpy().astype(np.float64)
        cam_centres = np.linalg.inv(l2i)  # lidar position of each camera: inv(lidar2img) @ (0, 0, 0, 1)
        for cam in range(6):
            origin = cam_centres[cam][:3, 3] / cam_centres[cam][3, 3]
            for k, box in enumerate(boxes):
                heading = np.array([math.cos(box[6]), math.sin(box[6]), 0.0])
                for side in (1.0, -1.0):
                    point = box[:3] + side * 0.5 * box[4] * heading
                    if np.dot(origin - point, side * heading) < 0.5:  # the face looks away from the camera
                        continue
                    (u, v), z = (a[0] for a in project(l2i[cam], point[None]))
                    if z < 1.0 or not (0 <= u < r["ids"].shape[2] and 0 <= v < r["ids"].shape[1]):
                        continue
                    if r["ids"][cam, int(v), int(u)] == k:
                        brightness[side].append(r["images_uint8"][cam, int(v), int(u)].astype(float).sum())
    assert len(brightness[1.0]) >= 5 and len(brightness[-1.0]) >= 5
    assert np.mean(brightness[1.0]) > np.mean(brightness[-1.0]) + 100


# ----------------------------------------------------------------------------------------- motion, labels


def test_velocity_matches_displacement_in_the_global_frame() -> None:
    ds = dataset()
    moving = static = 0
    for first in (0, 3, 14, 27, 48):
        a, b = ds.annotations(first), ds.annotations(first + 1)
        assert a["meta"]["scene_token"] == b["meta"]["scene_token"]
        assert b["meta"]["timestamp"] - a["meta"]["timestamp"] == 500_000
        ida, idb = list(a["meta"]["instance_ids"]), list(b["meta"]["instance_ids"])
        ta, tb = lidar_to_global(a["meta"]), lidar_to_global(b["meta"])
        for row_a, inst in enumerate(ida):
            if inst not in idb:
                continue
            box_a, box_b = (
                a["gt_boxes"][row_a].double().numpy(),
                b["gt_boxes"][idb.index(inst)].double().numpy(),
            )
            ga, gb = ta[:3, :3] @ box_a[:3] + ta[:3, 3], tb[:3, :3] @ box_b[:3] + tb[:3, 3]
            v_global = ta[:3, :3] @ np.array([box_a[7], box_a[8], 0.0])
            np.testing.assert_allclose((gb - ga)[:2] / 0.5, v_global[:2], atol=0.05)
            np.testing.assert_allclose(box_a[3:6], box_b[3:6], atol=1e-5)  # same object, same size
            if np.hypot(box_a[7], box_a[8]) > 0:
                moving += 1
                # a moving object heads where it goes
                assert abs(math.remainder(math.atan2(box_a[8], box_a[7]) - box_a[6], 2 * math.pi)) < 1e-3
            else:
                static += 1
                np.testing.assert_allclose(ga[:2], gb[:2], atol=1e-3)
    assert moving >= 5 and static >= 20


def test_ego_moves_so_the_global_frame_matters() -> None:
    ds = dataset()
    poses = [ds.annotations(i)["meta"]["ego2global"] for i in range(10)]  # one scene
    travelled = [np.linalg.norm(p[:2, 3] - poses[0][:2, 3]) for p in poses]
    scenes = [ds.annotations(10 * s)["meta"] for s in range(6)]
    assert max(travelled) > 0 or any(m["ego2global"][0, 1] != 0 for m in scenes)
    assert len({m["scene_token"] for m in scenes}) == 6
    steps = [
        np.linalg.norm(ds.annotations(10 * s + 9)["meta"]["ego2global"][:2, 3] - m["ego2global"][:2, 3])
        for s, m in enumerate(scenes)
    ]
    assert max(steps) > 5.0  # at least one scene drives a real distance


def test_boxes_are_in_range_on_the_ground_and_apart() -> None:
    ds = dataset()
    for index in range(0, 60, 3):
        ann = ds.annotations(index)
        boxes, labels = ann["gt_boxes"].double().numpy(), ann["gt_labels"].numpy()
        assert 10 <= len(boxes) <= 30
        assert np.all(np.abs(boxes[:, :2]) < PC_RANGE[3])
        assert np.all((boxes[:, 2] > PC_RANGE[2]) & (boxes[:, 2] < PC_RANGE[5]))
        assert np.all((labels >= 0) & (labels < len(CLASSES)))
        ego = boxes[:, :3] @ ann["meta"]["lidar2ego"][:3, :3].T + ann["meta"]["lidar2ego"][:3, 3]
        np.testing.assert_allclose(ego[:, 2], boxes[:, 5] / 2, atol=1e-4)  # standing on the ego z = 0 ground
        radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
        gap = np.linalg.norm(boxes[:, None, :2] - boxes[None, :, :2], axis=2) - radius[:, None] - radius[None]
        assert np.all(gap[~np.eye(len(boxes), dtype=bool)] > 0)  # no BEV overlap
        assert np.all(np.abs(boxes[:, 6]) <= math.pi)
        for box, label in zip(boxes, labels, strict=True):
            mean = np.array(MEAN_SIZE[CLASSES[label]])
            assert np.all(np.abs(box[3:6] / mean - 1) < 0.45), (CLASSES[label], box[3:6])


def test_attributes_follow_class_and_speed() -> None:
    ds = dataset()
    for index in range(0, 60, 2):
        ann = ds.annotations(index)
        for box, label, attr in zip(
            ann["gt_boxes"].numpy(), ann["gt_labels"].tolist(), ann["gt_attributes"].tolist(), strict=True
        ):
            name = CLASSES[label]
            expected = attribute_from_speed(name, float(box[7]), float(box[8]))
            assert attr == (ATTRIBUTES.index(expected) if expected else -1)
            if name in ("traffic_cone", "barrier"):
                assert attr == -1 and box[7] == 0 and box[8] == 0
            else:
                family = {"bicycle": "cycle", "motorcycle": "cycle", "pedestrian": "pedestrian"}.get(
                    name, "vehicle"
                )
                assert ATTRIBUTES[attr].startswith(family + ".")


@pytest.mark.slow
def test_class_frequencies_are_nuscenes_like() -> None:
    ds = SyntheticNuScenes("train", num_samples=300)
    counts = np.zeros(len(CLASSES), dtype=int)
    for index in range(0, 300, 2):
        counts += np.bincount(ds.annotations(index)["gt_labels"].numpy(), minlength=len(CLASSES))
    order = [CLASSES[i] for i in np.argsort(-counts)]
    assert order[:2] == ["car", "pedestrian"]
    assert set(order[2:5]) == {"barrier", "traffic_cone", "truck"}
    assert counts.min() > 0
