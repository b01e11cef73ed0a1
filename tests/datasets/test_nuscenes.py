"""The nuScenes path on a small dataset in the exact nuScenes schema, written by ``export_nuscenes``.

export -> ``nuscenes.NuScenes`` opens it; the loader's sample contract; round trip against the synthetic
dataset (boxes, velocities, lidar2img, images); submission writing; the official ``DetectionEval`` against
``detr3d.evaluation.metric.evaluate``; the missing-devkit message; the CLI commands.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from detr3d.classes import ATTRIBUTES, CLASSES
from detr3d.datasets.export import DETECTION_CATEGORY, EXPORT_INFO_FILE, export_nuscenes
from detr3d.datasets.nuscenes import NuScenesDataset, open_nuscenes
from detr3d.datasets.rig import CAM_NAMES
from detr3d.datasets.sample import collate, normalize_images
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.evaluation.devkit import (
    SUBMISSION_META,
    detections_to_results,
    ground_truth_to_results,
    official_inputs,
    run_official_eval,
    summary_to_result,
    write_submission,
)
from detr3d.evaluation.metric import evaluate

SAMPLES_PER_SCENE = 4
SCALE = 0.14


def _needs_devkit() -> None:
    """Skip the calling test without nuscenes-devkit (in the test extra: these tests run in CI)."""
    pytest.importorskip("nuscenes")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    _needs_devkit()
    path = tmp_path_factory.mktemp("nuscenes")
    export_nuscenes(path, "v1.0-mini", train_scenes=2, val_scenes=2, samples_per_scene=SAMPLES_PER_SCENE)
    return path


@pytest.fixture(scope="module")
def nusc(root):
    from nuscenes import NuScenes

    return NuScenes("v1.0-mini", str(root), verbose=False)


@pytest.fixture(scope="module")
def synthetic():
    return {
        split: SyntheticNuScenes(
            split, num_samples=2 * SAMPLES_PER_SCENE, samples_per_scene=SAMPLES_PER_SCENE
        )
        for split in ("train", "val")
    }


# --------------------------------------------------------------------------------------------- export


def test_export_is_a_nuscenes_root(root, nusc):
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.utils import splits
    from nuscenes.utils.data_classes import LidarPointCloud

    assert len(nusc.scene) == 4 and len(nusc.sample) == 4 * SAMPLES_PER_SCENE
    names = [s["name"] for s in nusc.scene]
    assert names == splits.mini_train[:2] + splits.mini_val[:2]
    assert len(nusc.map) == 1 and len(nusc.log) == 4 and len(nusc.category) == 23
    info = json.loads((root / EXPORT_INFO_FILE).read_text())
    assert info["samples_per_scene"] == SAMPLES_PER_SCENE and info["scenes_per_split"] == {
        "train": 2,
        "val": 2,
    }
    for scene in nusc.scene:
        tokens, token = [], scene["first_sample_token"]
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
        assert len(tokens) == scene["nbr_samples"] and tokens[-1] == scene["last_sample_token"]
    for sample in nusc.sample:
        assert set(sample["data"]) == {*CAM_NAMES, "LIDAR_TOP"}
        for channel, sd_token in sample["data"].items():
            sd = nusc.get("sample_data", sd_token)
            assert (root / sd["filename"]).is_file()
            if sd["prev"]:
                assert nusc.get("sample_data", sd["prev"])["next"] == sd_token
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            assert pose["timestamp"] == sample["timestamp"] and pose["translation"][2] == 0.0
            if channel != "LIDAR_TOP":
                calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                assert np.asarray(calib["camera_intrinsic"]).shape == (3, 3)
                assert (sd["height"], sd["width"]) == (126, 224)
        points = LidarPointCloud.from_file(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]))
        assert points.points.shape[0] == 4 and points.points.shape[1] >= 4
    for ann in nusc.sample_annotation:
        assert category_to_detection_name(ann["category_name"]) in CLASSES
        if ann["next"]:
            nxt = nusc.get("sample_annotation", ann["next"])
            assert nxt["prev"] == ann["token"] and nxt["instance_token"] == ann["instance_token"]
        assert ann["num_radar_pts"] == 0 and len(ann["attribute_tokens"]) <= 1
        # the GLOBAL-frame box is upright (yaw-only quaternion), as nuScenes annotations
        w, x, y, z = ann["rotation"]
        assert abs(x) < 1e-12 and abs(y) < 1e-12 and abs(w * w + z * z - 1) < 1e-12
    for inst in nusc.instance:
        first = nusc.get("sample_annotation", inst["first_annotation_token"])
        assert first["prev"] == "" and first["instance_token"] == inst["token"]
    assert set(DETECTION_CATEGORY.values()) <= {c["name"] for c in nusc.category}
    with pytest.raises(FileExistsError, match="overwrite"):
        export_nuscenes(root, "v1.0-mini", train_scenes=1, val_scenes=0, samples_per_scene=1)


def test_export_test_version_has_no_annotations(tmp_path):
    _needs_devkit()
    from nuscenes import NuScenes
    from nuscenes.utils import splits

    export_nuscenes(tmp_path, "v1.0-test", val_scenes=1, samples_per_scene=2)
    nusc = NuScenes("v1.0-test", str(tmp_path), verbose=False)
    assert [s["name"] for s in nusc.scene] == splits.test[:1] and nusc.sample_annotation == []
    ds = NuScenesDataset(tmp_path, "v1.0-test", "test", nusc=nusc)
    sample = ds.annotations(1)
    assert sample["gt_boxes"].shape == (0, 9) and sample["meta"]["num_pts"].shape == (0,)
    with pytest.raises(ValueError, match="version"):
        export_nuscenes(tmp_path / "x", "v9-custom")


# --------------------------------------------------------------------------------------------- loader


def test_sample_contract(root, nusc, synthetic):
    from nuscenes.utils import splits

    ds = NuScenesDataset(root, "v1.0-mini", "mini_val", nusc=nusc)
    assert len(ds) == 2 * SAMPLES_PER_SCENE
    s = ds[0]
    assert set(s) == {"images", "image_size", "lidar2img", "gt_boxes", "gt_labels", "gt_attributes", "meta"}
    assert s["images"].dtype == torch.float32 and s["images"].shape == (6, 3, 128, 224)
    assert s["image_size"] == (128, 224) == synthetic["val"].image_size
    assert s["images"][:, :, 126:].abs().max() == 0  # zero padding at the bottom
    assert s["lidar2img"].dtype == torch.float32 and s["lidar2img"].shape == (6, 4, 4)
    m = len(s["gt_boxes"])
    assert s["gt_boxes"].dtype == torch.float32 and s["gt_boxes"].shape == (m, 9) and m > 0
    assert s["gt_labels"].dtype == torch.int64 and s["gt_attributes"].dtype == torch.int64
    assert s["gt_labels"].shape == (m,) and int(s["gt_attributes"].min()) >= -1
    meta = s["meta"]
    assert meta["cam_names"] == list(CAM_NAMES) and meta["sample_token"] == ds.sample_tokens[0]
    assert meta["lidar2ego"].shape == (4, 4) and meta["ego2global"].shape == (4, 4)
    assert meta["num_pts"].shape == (m,) and (meta["num_pts"] > 0).all()  # empty boxes dropped by default
    assert meta["num_cams_visible"].shape == (m,)
    assert {"scene_token", "timestamp", "instance_tokens", "image_size_unpadded"} <= set(meta)
    assert meta["scene_name"] == splits.mini_val[0] and meta["frame_index"] == 0
    batch = collate([ds[0], ds[1]])
    assert batch["images"].shape == (2, 6, 3, 128, 224)
    # the same contract as the synthetic dataset
    syn = synthetic["val"][0]
    assert set(syn) == set(s) and syn["meta"]["sample_token"] == meta["sample_token"]


@pytest.mark.slow
def test_round_trip_against_the_synthetic_dataset(root, nusc, synthetic):
    """export -> load: the same boxes, velocities, lidar2img and (up to JPEG loss) images."""
    worst = {"centre": 0.0, "size": 0.0, "yaw": 0.0, "velocity": 0.0, "lidar2img": 0.0}
    undefined = 0
    for split, official in (("train", "mini_train"), ("val", "mini_val")):
        scale = SCALE if split == "val" else None  # 0.14 is the stored size: no resize either way
        ds = NuScenesDataset(
            root, "v1.0-mini", official, nusc=nusc, keep_empty_boxes=True, pc_range=None, image_scale=scale
        )
        syn = synthetic[split]
        assert len(ds) == len(syn)
        for i in range(len(ds)):
            got, want = ds.raw_sample(i), syn.render_sample(i)
            assert got["meta"]["sample_token"] == want["meta"]["sample_token"]
            assert got["meta"]["timestamp"] == want["meta"]["timestamp"]
            b, w = got["gt_boxes"].double(), want["gt_boxes"].double()
            assert b.shape == w.shape
            assert torch.equal(got["gt_labels"], want["gt_labels"])
            assert torch.equal(got["gt_attributes"], want["gt_attributes"])
            np.testing.assert_array_equal(got["meta"]["num_pts"], want["meta"]["num_pts"])
            worst["centre"] = max(worst["centre"], (b[:, :3] - w[:, :3]).abs().max().item())
            worst["size"] = max(worst["size"], (b[:, 3:6] - w[:, 3:6]).abs().max().item())
            dyaw = torch.remainder(b[:, 6] - w[:, 6] + math.pi, 2 * math.pi) - math.pi
            worst["yaw"] = max(worst["yaw"], dyaw.abs().max().item())
            defined = torch.isfinite(b[:, 7:9]).all(dim=1)
            undefined += int((~defined).sum())
            worst["velocity"] = max(worst["velocity"], (b[defined, 7:9] - w[defined, 7:9]).abs().max().item())
            rel = (got["lidar2img"].double() - want["lidar2img"].double()).abs() / want[
                "lidar2img"
            ].abs().max()
            worst["lidar2img"] = max(worst["lidar2img"], rel.max().item())
            np.testing.assert_allclose(got["meta"]["ego2global"], want["meta"]["ego2global"], atol=1e-9)
            np.testing.assert_allclose(got["meta"]["lidar2ego"], want["meta"]["lidar2ego"], atol=1e-12)
            diff = np.abs(got["images_uint8"].astype(np.int16) - want["images_uint8"].astype(np.int16))
            assert diff.mean() < 4.0 and np.percentile(diff, 99) < 20  # JPEG q95 on noisy renderings
            # the normalised images are the synthetic normalisation of the decoded JPEGs
            full = ds[i]["images"] if i == 0 else None
            if full is not None:
                torch.testing.assert_close(full, normalize_images(got["images_uint8"], (128, 224)))
    assert worst["centre"] < 1e-5 and worst["size"] < 1e-6 and worst["yaw"] < 1e-6, worst
    assert worst["velocity"] < 1e-4 and worst["lidar2img"] < 1e-6, worst
    # the devkit has no velocity only for single annotations (no prev / next); the export has none
    assert undefined == sum(1 for a in nusc.sample_annotation if not a["prev"] and not a["next"])


def test_velocity_nan_only_without_neighbours(root, nusc):
    ds = NuScenesDataset(root, "v1.0-mini", "all", nusc=nusc, keep_empty_boxes=True, pc_range=None)
    for i in range(len(ds)):
        s = ds.annotations(i)
        for box, token in zip(s["gt_boxes"], s["meta"]["annotation_tokens"], strict=True):
            ann = nusc.get("sample_annotation", token)
            assert bool(torch.isnan(box[7:9]).all()) == (not ann["prev"] and not ann["next"])


def test_filters_resize_normalisation_and_splits(root, nusc):
    from nuscenes.utils import splits

    full = NuScenesDataset(root, "v1.0-mini", "mini_train", nusc=nusc, keep_empty_boxes=True, pc_range=None)
    kept = NuScenesDataset(root, "v1.0-mini", "mini_train", nusc=nusc)
    n_full = n_kept = 0
    for i in range(len(full)):
        a, b = full.annotations(i), kept.annotations(i)
        n_full, n_kept = n_full + len(a["gt_boxes"]), n_kept + len(b["gt_boxes"])
        inside = (a["gt_boxes"][:, :2].abs() < 51.2).all(dim=1).numpy()
        assert len(b["gt_boxes"]) == int(((a["meta"]["num_pts"] > 0) & inside).sum())
    assert n_kept < n_full  # some synthetic boxes have no visible pixel
    small = NuScenesDataset(
        root, "v1.0-mini", "mini_train", nusc=nusc, image_scale=0.07, normalization="caffe"
    )
    s = small[0]
    assert s["images"].shape == (6, 3, 64, 128) and s["meta"]["image_size_unpadded"] == (63, 112)
    scale = torch.diag(torch.tensor([112 / 224, 63 / 126, 1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(
        s["lidar2img"].double(), scale @ full[0]["lidar2img"].double(), rtol=1e-6, atol=1e-4
    )
    raw = small.raw_sample(0)["images_uint8"].astype(np.float32)
    want = raw[..., ::-1] - np.array([103.53, 116.28, 123.675], dtype=np.float32)  # BGR, std 1
    torch.testing.assert_close(
        s["images"][:, :, :63, :112], torch.from_numpy(want.transpose(0, 3, 1, 2).copy())
    )
    # split selection
    assert len(NuScenesDataset(root, "v1.0-mini", [splits.mini_val[1]], nusc=nusc)) == SAMPLES_PER_SCENE
    assert len(NuScenesDataset(root, "v1.0-mini", "all", nusc=nusc)) == 4 * SAMPLES_PER_SCENE
    with pytest.raises(ValueError, match="trainval"):
        NuScenesDataset(root, "v1.0-mini", "train", nusc=nusc)
    with pytest.raises(ValueError, match="not in"):
        NuScenesDataset(root, "v1.0-mini", ["scene-9999"], nusc=nusc)
    with pytest.raises(FileNotFoundError, match="no nuScenes tables"):
        NuScenesDataset(root, "v1.0-trainval", "val")


def test_missing_tables_message_names_an_existing_page(tmp_path):
    """A root without tables: the error names the docs page showing the expected folder, and that page shows it."""
    _needs_devkit()
    with pytest.raises(FileNotFoundError, match="no nuScenes tables") as info:
        open_nuscenes(tmp_path / "nowhere", "v1.0-mini")
    pages = re.findall(r"see (\S+\.md)\b", str(info.value))
    assert pages, f"the message names no page: {info.value}"
    for page in pages:
        path = Path(__file__).resolve().parents[2] / page
        assert path.is_file(), f"the message names {page}, which does not exist"
        assert "data/nuscenes/\n  maps/" in path.read_text(encoding="utf-8"), (
            f"{page} does not show the folder"
        )


# ----------------------------------------------------------------------------------- official evaluation


def _perturbed_predictions(ds: NuScenesDataset, seed: int, random_boxes: bool) -> dict[str, list[dict]]:
    """Lidar-frame detections -> global result dicts (detections_to_results): perturbed gt with misses and
    false positives, or random boxes near the ego."""
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(len(ds)):
        sample = ds.annotations(i)
        gt = sample["gt_boxes"].double().numpy()
        if random_boxes:  # loosely placed near half of the gt, often the wrong class, plus random boxes
            near = rng.random(len(gt)) < 0.5
            k = int(near.sum())
            fp = int(rng.integers(5, 30))
            boxes = np.zeros((k + fp, 9))
            boxes[:k, :3] = gt[near, :3] + rng.normal(0, 1.5, (k, 3))
            boxes[k:, :2] = rng.uniform(-45, 45, (fp, 2))
            boxes[k:, 2] = rng.uniform(-2, 0.5, fp)
            boxes[:, 3:6] = rng.uniform(0.4, 5.0, (k + fp, 3))
            boxes[:, 6] = rng.uniform(-np.pi, np.pi, k + fp)
            boxes[:, 7:9] = rng.normal(0, 3, (k + fp, 2))
            labels = rng.integers(0, len(CLASSES), k + fp)
            right = rng.random(k) < 0.7
            labels[:k][right] = sample["gt_labels"].numpy()[near][right]
        else:
            keep = rng.random(len(gt)) < 0.85
            boxes, labels = gt[keep].copy(), sample["gt_labels"].numpy()[keep]
            boxes[:, :2] += rng.normal(0, 0.6, (len(boxes), 2))
            boxes[:, 2] += rng.normal(0, 0.2, len(boxes))
            boxes[:, 3:6] *= np.exp(rng.normal(0, 0.15, (len(boxes), 3)))
            boxes[:, 6] += rng.normal(0, 0.4, len(boxes))
            boxes[:, 7:9] = np.nan_to_num(boxes[:, 7:9]) + rng.normal(0, 0.7, (len(boxes), 2))
            fp = int(rng.integers(2, 8))
            extra = np.concatenate(
                [rng.uniform(-40, 40, (fp, 2)), rng.uniform(-2, 0, (fp, 1)), rng.uniform(0.5, 4, (fp, 3)),
                 rng.uniform(-3, 3, (fp, 3))], axis=1)  # fmt: skip
            boxes = np.concatenate([boxes, extra])
            labels = np.concatenate([labels, rng.integers(0, len(CLASSES), fp)])
        det = {
            "boxes": torch.from_numpy(boxes).float(),
            "scores": torch.from_numpy(rng.random(len(boxes))).float(),
            "labels": torch.from_numpy(np.asarray(labels, dtype=np.int64)),
        }
        out[sample["meta"]["sample_token"]] = detections_to_results(det, sample["meta"])
    return out


def _loader_ground_truth(ds: NuScenesDataset) -> dict[str, list[dict]]:
    """Ground truth from our loader (lidar frame) mapped back to upright global boxes, with ego position."""
    gt = {}
    for i in range(len(ds)):
        s = ds.annotations(i)
        gt[s["meta"]["sample_token"]] = ground_truth_to_results(
            s["gt_boxes"], s["gt_labels"], s["gt_attributes"], s["meta"]
        )
    return gt


@pytest.mark.parametrize("random_boxes", [False, True], ids=["perturbed_gt", "random"])
def test_official_eval_equals_own_metric(root, nusc, tmp_path, random_boxes):
    ds = NuScenesDataset(root, "v1.0-mini", "mini_val", nusc=nusc, keep_empty_boxes=True, pc_range=None)
    preds = _perturbed_predictions(ds, seed=1 + random_boxes, random_boxes=random_boxes)
    first = next(iter(preds))
    preds.pop(first)  # a sample without predictions still appears in the submission
    path = write_submission(preds, tmp_path / "results.json", sample_tokens=ds.sample_tokens)
    summary = run_official_eval(root, "v1.0-mini", "mini_val", path, tmp_path / "eval", nusc=nusc)
    assert (tmp_path / "eval" / "metrics_summary.json").is_file()
    official = summary_to_result(summary)
    gt, pred = official_inputs(nusc, "mini_val", path)
    own = evaluate(gt, pred)
    own_loader = evaluate(_loader_ground_truth(ds), pred)
    if not random_boxes:
        assert official["mAP"] > 0.3 and official["NDS"] > 0.3  # a meaningful, non-degenerate comparison
    for result in (own, own_loader):
        assert abs(result["mAP"] - official["mAP"]) < 1e-6
        assert abs(result["NDS"] - official["NDS"]) < 1e-6
        for name in CLASSES:
            for key in ("AP", "ATE", "ASE", "AOE", "AVE", "AAE"):
                a, b = result["per_class"][name][key], official["per_class"][name][key]
                assert (math.isnan(a) and math.isnan(b)) or abs(a - b) < 1e-6, (name, key, a, b)


def test_submission_file(root, nusc, tmp_path):
    ds = NuScenesDataset(root, "v1.0-mini", "mini_val", nusc=nusc)
    preds = _perturbed_predictions(ds, seed=3, random_boxes=False)
    token = ds.sample_tokens[0]
    path = write_submission({token: preds[token]}, tmp_path / "r.json", sample_tokens=ds.sample_tokens)
    data = json.loads(path.read_text())
    assert data["meta"] == SUBMISSION_META and data["meta"]["use_camera"] is True
    assert list(data["results"]) == ds.sample_tokens
    box = data["results"][token][0]
    assert set(box) == {
        "sample_token", "translation", "size", "rotation", "velocity", "detection_name", "detection_score",
        "attribute_name",
    }  # fmt: skip
    assert isinstance(box["detection_score"], float) and box["sample_token"] == token
    assert box["attribute_name"] in ("", *ATTRIBUTES)
    with pytest.raises(ValueError, match="not in the split"):
        write_submission({"f" * 32: []}, tmp_path / "bad.json", sample_tokens=ds.sample_tokens)
    with pytest.raises(ValueError, match="at most 500"):
        write_submission({token: preds[token] * 500}, tmp_path / "bad.json")
    bad = dict(preds[token][0], velocity=[math.nan, 0.0])
    with pytest.raises(ValueError, match="velocity"):
        write_submission({token: [bad]}, tmp_path / "bad.json")


# ---------------------------------------------------------------------------------------- devkit missing


def test_missing_devkit_message(monkeypatch, tmp_path):
    """Runs with or without the devkit: every entry point names the extra before touching any file."""
    for name in list(sys.modules):
        if name == "nuscenes" or name.startswith("nuscenes."):
            monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "nuscenes", None)
    hint = 'pip install "detr3d[nuscenes]"'
    with pytest.raises(ImportError, match=r'pip install "detr3d\[nuscenes\]"') as info:
        NuScenesDataset(tmp_path, "v1.0-mini", "mini_val")
    assert "nuscenes-devkit" in str(info.value)
    with pytest.raises(ImportError, match=hint.replace("[", r"\[").replace("]", r"\]")):
        run_official_eval(tmp_path, "v1.0-mini", "mini_val", tmp_path / "r.json", tmp_path)
    with pytest.raises(ImportError, match=r"detr3d\[nuscenes\]"):
        export_nuscenes(tmp_path / "x")


# ------------------------------------------------------------------------------------------------- CLI


def test_cli_prepare_and_official_eval(root, nusc, tmp_path, capsys):
    from nuscenes import NuScenes

    from detr3d.cli import main

    out = tmp_path / "nus"
    prepare = ["prepare-synthetic-nuscenes", "--root", str(out), "--train-scenes", "1", "--val-scenes", "1",
               "--samples-per-scene", "2"]  # fmt: skip
    assert main(prepare) == 0
    assert len(NuScenes("v1.0-mini", str(out), verbose=False).sample) == 4
    assert main(prepare) == 2  # exists: refused without --overwrite
    assert "overwrite" in capsys.readouterr().err

    ds = NuScenesDataset(root, "v1.0-mini", "mini_val", nusc=nusc)
    path = write_submission(
        _perturbed_predictions(ds, 4, False), tmp_path / "res.json", sample_tokens=ds.sample_tokens
    )
    assert main(
        ["nuscenes-eval", "--root", str(root), "--split", "mini_val", "--results", str(path),
         "--out-dir", str(tmp_path / "ev")]
    ) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "NDS" in text and (tmp_path / "ev" / "metrics_summary.json").is_file()


@pytest.mark.slow
def test_model_predictions_make_a_valid_submission(root, nusc, tmp_path):
    """predict(frame="global") on the nuScenes loader -> write_submission -> the devkit's loader."""
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.utils import splits

    from detr3d.config import load_config
    from detr3d.evaluation.inference import predict
    from detr3d.models.detector import build_model

    ds = NuScenesDataset(root, "v1.0-mini", [splits.mini_val[0]], nusc=nusc)
    torch.manual_seed(0)
    config = dataclasses.replace(load_config("demo").model, num_queries=20, num_layers=1, embed_dims=32)
    model = build_model(config).eval()
    results = predict(model, ds, frame="global", max_num=30)
    path = write_submission(results, tmp_path / "results.json", sample_tokens=ds.sample_tokens)
    boxes, meta = load_prediction(str(path), 500, DetectionBox)
    assert meta["use_camera"] is True and set(boxes.sample_tokens) == set(ds.sample_tokens)
    assert sum(len(boxes[t]) for t in ds.sample_tokens) == sum(len(v) for v in results.values()) > 0
