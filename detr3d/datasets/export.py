"""Write the embedded synthetic scenes as a dataset in the exact nuScenes schema (``export_nuscenes``).

Why: the nuScenes code path (``detr3d.datasets.nuscenes``, the submission writer, the official ``DetectionEval``)
must be exercised without downloading nuScenes. The export is a real nuScenes root that
``nuscenes.NuScenes(version, dataroot)`` opens:

- ``<root>/<version>/*.json``: all 13 tables the devkit loads (attribute, calibrated_sensor, category,
  ego_pose, instance, log, map, sample, sample_annotation, sample_data, scene, sensor, visibility);
- ``<root>/samples/CAM_*/*.jpg``: the six rendered camera images per sample (Pillow, JPEG quality 95, no
  chroma subsampling), at the synthetic image size; ``camera_intrinsic`` is the rig's K scaled to that size,
  so the loader's ``lidar2img`` (image_scale 1) equals the synthetic dataset's;
- ``<root>/samples/LIDAR_TOP/*.pcd.bin``: a tiny valid point cloud (x, y, z, intensity, ring float32: one
  point at each box centre plus four ground points) so devkit functions that read it work;
- ``<root>/maps/<token>.png``: a minimal (8x8, empty) semantic-prior map, one record for all logs;
- ``<root>/detr3d_synthetic_export.json``: the synthetic parameters, to rebuild the source dataset.

Scene names are official ones, so ``DetectionEval``'s predefined splits accept the export: for
``v1.0-mini`` the synthetic "train" scenes take the ``mini_train`` names and the "val" scenes the
``mini_val`` names; ``v1.0-trainval`` uses ``train`` / ``val``; ``v1.0-test`` writes the synthetic "val"
scenes under ``test`` names without annotations (as the real test set).

Contents: sample tokens and scene tokens are the synthetic dataset's own; each scene has its log, its seven
calibrated sensors and one ego pose per sample_data; sample, sample_data (per channel) and sample_annotation
(per instance) carry prev/next links, so ``NuScenes.box_velocity`` is defined; annotation translation and
rotation are in the GLOBAL frame (converted from the LIDAR_TOP boxes with ``ego2global @ lidar2ego``), size is
(w, l, h), ``num_lidar_pts`` the synthetic visible-pixel count ``num_pts`` (``num_radar_pts`` 0), instance
tokens come from the synthetic instance ids, visibility token "4" (80-100 %) for boxes with visible pixels
and "1" otherwise, one category per detection class that ``category_to_detection_name`` maps back.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from detr3d.classes import ATTRIBUTES, CLASSES
from detr3d.datasets.rig import CAM_NAMES, load_rig, scaled_image_size
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.geometry import lidar_to_global, matrix_to_quaternion, upright_global_yaw, yaw_to_quaternion
from detr3d.io import write_json

__all__ = [
    "ATTRIBUTE_DESCRIPTIONS",
    "CATEGORIES",
    "DETECTION_CATEGORY",
    "EXPORT_INFO_FILE",
    "export_nuscenes",
    "split_scene_names",
]

EXPORT_INFO_FILE = "detr3d_synthetic_export.json"
_INSTALL_HINT = 'pip install "detr3d[nuscenes]"'
_LOG_VEHICLE = "n015"
_LOG_LOCATION = "singapore-onenorth"

#: The 23 nuScenes categories (v1.0), in the table's order.
CATEGORIES: tuple[str, ...] = (
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.wheelchair",
    "human.pedestrian.stroller",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker",
    "animal",
    "vehicle.car",
    "vehicle.motorcycle",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.truck",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.trailer",
    "movable_object.barrier",
    "movable_object.trafficcone",
    "movable_object.pushable_pullable",
    "movable_object.debris",
    "static_object.bicycle_rack",
)

#: The category the export writes for each detection class (the devkit maps it back).
DETECTION_CATEGORY: dict[str, str] = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "trailer": "vehicle.trailer",
    "bus": "vehicle.bus.rigid",
    "construction_vehicle": "vehicle.construction",
    "bicycle": "vehicle.bicycle",
    "motorcycle": "vehicle.motorcycle",
    "pedestrian": "human.pedestrian.adult",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
}

ATTRIBUTE_DESCRIPTIONS: dict[str, str] = {
    "cycle.with_rider": "There is someone on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO one on the bicycle or motorcycle.",
    "pedestrian.moving": "The human is moving.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
}

_VISIBILITY = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)

_TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)


def _require(module: str) -> Any:
    """Import an optional dependency or raise ImportError with the install hint."""
    try:
        return __import__(module, fromlist=["_"])
    except ImportError as err:
        raise ImportError(
            f"exporting a nuScenes dataset needs {module.split('.')[0]!r} (the optional nuScenes extra): "
            f"{_INSTALL_HINT}"
        ) from err


def split_scene_names(version: str) -> dict[str, tuple[str, list[str]]]:
    """Synthetic split -> (official split name, official scene names) used for ``version``.

    ``*-mini``: train -> mini_train, val -> mini_val; ``*-trainval``: train -> train, val -> val;
    ``*-test``: val -> test. Other versions raise ValueError (the devkit's splits would not accept them).
    """
    _require("nuscenes")
    from nuscenes.utils import splits

    if version.endswith("mini"):
        return {"train": ("mini_train", list(splits.mini_train)), "val": ("mini_val", list(splits.mini_val))}
    if version.endswith("trainval"):
        return {"train": ("train", list(splits.train)), "val": ("val", list(splits.val))}
    if version.endswith("test"):
        return {"val": ("test", list(splits.test))}
    raise ValueError(
        f"version: expected a name ending in 'mini', 'trainval' or 'test' (e.g. 'v1.0-mini'), got {version!r}"
    )


class _Tokens:
    """Deterministic 32-hex tokens for the records the synthetic dataset has no token for."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def __call__(self, *parts: Any) -> str:
        text = "/".join(str(p) for p in ("detr3d-nuscenes-export", self.seed, *parts))
        return hashlib.md5(text.encode()).hexdigest()


def _pose_record(token: str, timestamp: int, transform: np.ndarray) -> dict[str, Any]:
    return {
        "token": token,
        "timestamp": int(timestamp),
        "rotation": matrix_to_quaternion(transform[:3, :3]).tolist(),
        "translation": transform[:3, 3].tolist(),
    }


def _lidar_points(boxes: np.ndarray) -> np.ndarray:
    """(P, 5) float32 x, y, z, intensity, ring: the box centres and four ground points (lidar frame)."""
    ground = np.array([[5.0, 0.0, -1.8], [-5.0, 0.0, -1.8], [0.0, 5.0, -1.8], [0.0, -5.0, -1.8]])
    xyz = np.concatenate([boxes[:, :3].astype(np.float64), ground])
    out = np.zeros((len(xyz), 5), dtype=np.float32)
    out[:, :3] = xyz
    out[:, 3] = 50.0
    out[:, 4] = np.arange(len(xyz)) % 32
    return out


def _global_annotations(
    boxes: np.ndarray, labels: list[int], attributes: list[int], lidar2global: np.ndarray
) -> list[dict[str, Any]]:
    """nuScenes annotation geometry of LIDAR_TOP boxes (K, 9): global centre, (w, l, h), upright rotation."""
    boxes = boxes.astype(np.float64)
    rot, trans = lidar2global[:3, :3], lidar2global[:3, 3]
    centres = boxes[:, :3] @ rot.T + trans
    yaws = upright_global_yaw(boxes[:, 6], rot)
    return [
        {
            "translation": centres[i].tolist(),
            "size": boxes[i, 3:6].tolist(),
            "rotation": yaw_to_quaternion(float(yaws[i])).tolist(),
            "detection_name": CLASSES[labels[i]],
            "attribute_name": "" if attributes[i] < 0 else ATTRIBUTES[attributes[i]],
        }
        for i in range(len(boxes))
    ]


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return int(value)


def export_nuscenes(
    root: str | os.PathLike,
    version: str = "v1.0-mini",
    *,
    train_scenes: int | None = None,
    val_scenes: int | None = None,
    samples_per_scene: int = 10,
    image_scale: float = 0.14,
    seed: int = 0,
    jpeg_quality: int = 95,
    overwrite: bool = False,
    progress: Callable[[str], Any] | None = None,
) -> Path:
    """Render synthetic scenes and write them as the nuScenes ``version`` under ``root``; returns ``root``.

    ``train_scenes`` / ``val_scenes``: how many scenes of the synthetic "train" / "val" splits to write
    (default: all names of the official split for mini (8 / 2), 8 / 2 for trainval, val_scenes 2 for test),
    at most the number of official names. Each scene has ``samples_per_scene`` keyframes 0.5 s apart,
    rendered by ``SyntheticNuScenes(split, num_samples=scenes * samples_per_scene, image_scale=image_scale,
    seed=seed, samples_per_scene=samples_per_scene)``, so scene ``k`` of the export is scene ``k`` of that
    dataset and the sample tokens are equal. ``overwrite=False`` refuses a root whose version folder exists.
    ``progress`` (e.g. ``print``) gets one line per scene. Needs Pillow and nuscenes-devkit (the extra).
    """
    image_module = _require("PIL.Image")
    if not isinstance(version, str) or not version or os.sep in version or version.startswith("."):
        raise ValueError(f"version: expected a folder name such as 'v1.0-mini', got {version!r}")
    names = split_scene_names(version)
    samples_per_scene = _check_int("samples_per_scene", samples_per_scene, 1)
    seed = _check_int("seed", seed, 0)
    jpeg_quality = _check_int("jpeg_quality", jpeg_quality, 1)
    scaled_image_size(image_scale)  # the rig's bounds, before any folder is made
    counts: dict[str, int] = {}
    for split, requested in (("train", train_scenes), ("val", val_scenes)):
        if split not in names:
            if requested:
                raise ValueError(f"{split}_scenes: version {version!r} has no synthetic {split!r} scenes")
            continue
        available = len(names[split][1])
        n = min(available, 8 if split == "train" else 2) if requested is None else requested
        n = _check_int(f"{split}_scenes", n, 0)
        if n > available:
            raise ValueError(f"{split}_scenes: at most {available} for {version!r}, got {n}")
        counts[split] = n
    if sum(counts.values()) == 0:
        raise ValueError("train_scenes, val_scenes: nothing to export (both 0)")

    root = Path(root)
    table_dir = root / version
    if table_dir.exists() and not overwrite:
        raise FileExistsError(f"root: {str(table_dir)!r} exists; pass overwrite=True to replace its tables")
    table_dir.mkdir(parents=True, exist_ok=True)
    for channel in (*CAM_NAMES, "LIDAR_TOP"):
        (root / "samples" / channel).mkdir(parents=True, exist_ok=True)
    (root / "maps").mkdir(parents=True, exist_ok=True)

    token = _Tokens(seed)
    with_annotations = not version.endswith("test")
    rig_sensors = load_rig()["sensors"]
    tables: dict[str, list[dict[str, Any]]] = {name: [] for name in _TABLES}
    tables["category"] = [
        {"token": token("category", name), "name": name, "description": name.replace(".", " ")}
        for name in CATEGORIES
    ]
    category_token = {rec["name"]: rec["token"] for rec in tables["category"]}
    tables["attribute"] = [
        {"token": token("attribute", name), "name": name, "description": ATTRIBUTE_DESCRIPTIONS[name]}
        for name in ATTRIBUTES
    ]
    attribute_token = [rec["token"] for rec in tables["attribute"]]
    tables["visibility"] = [{"token": t, "level": lv, "description": d} for t, lv, d in _VISIBILITY]
    channels = (*CAM_NAMES, "LIDAR_TOP")
    tables["sensor"] = [
        {"token": token("sensor", ch), "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "camera"}
        for ch in channels
    ]
    sensor_token = {rec["channel"]: rec["token"] for rec in tables["sensor"]}
    map_token = token("map")
    scene_info = []

    for split, n_scenes in counts.items():
        if n_scenes == 0:
            continue
        official_split, official_names = names[split]
        ds = SyntheticNuScenes(
            split,
            num_samples=n_scenes * samples_per_scene,
            image_scale=image_scale,
            seed=seed,
            samples_per_scene=samples_per_scene,
        )
        intrinsics = ds.rig.intrinsics
        image_h, image_w = ds.rig.image_size
        for k in range(n_scenes):
            scene_name = official_names[k]
            log_token = token("log", split, k)
            log_name = f"{_LOG_VEHICLE}-synthetic-{version}-{split}-{k:04d}"  # file names per version
            tables["log"].append(
                {
                    "token": log_token,
                    "logfile": log_name,
                    "vehicle": _LOG_VEHICLE,
                    "date_captured": "2018-08-01",
                    "location": _LOG_LOCATION,
                }
            )
            calib = {}
            for i, ch in enumerate(channels):
                entry = rig_sensors[ch]
                calib[ch] = token("calibrated_sensor", split, k, ch)
                tables["calibrated_sensor"].append(
                    {
                        "token": calib[ch],
                        "sensor_token": sensor_token[ch],
                        "translation": [float(v) for v in entry["translation"]],
                        "rotation": [float(v) for v in entry["rotation"]],
                        "camera_intrinsic": [] if ch == "LIDAR_TOP" else intrinsics[i, :3, :3].tolist(),
                    }
                )
            samples, data_by_channel = [], {ch: [] for ch in channels}
            instances: dict[int, list[dict[str, Any]]] = {}
            for frame in range(samples_per_scene):
                index = k * samples_per_scene + frame
                rendered = ds.render_sample(index)
                meta = rendered["meta"]
                timestamp = int(meta["timestamp"])
                ego2global = np.asarray(meta["ego2global"], dtype=np.float64)
                lidar2global = lidar_to_global(meta)
                sample_token = meta["sample_token"]
                samples.append(
                    {
                        "token": sample_token,
                        "timestamp": timestamp,
                        "prev": meta["prev"],
                        "next": meta["next"],
                        "scene_token": meta["scene_token"],
                    }
                )
                for i, ch in enumerate(channels):
                    sd_token = token("sample_data", sample_token, ch)
                    pose_token = token("ego_pose", sample_token, ch)
                    tables["ego_pose"].append(_pose_record(pose_token, timestamp, ego2global))
                    stem = f"{log_name}__{ch}__{timestamp}"
                    if ch == "LIDAR_TOP":
                        filename = f"samples/{ch}/{stem}.pcd.bin"
                        _lidar_points(rendered["gt_boxes"].numpy()).tofile(root / filename)
                        fileformat, height, width = "pcd", 0, 0
                    else:
                        filename = f"samples/{ch}/{stem}.jpg"
                        picture = image_module.fromarray(rendered["images_uint8"][i])
                        picture.save(root / filename, quality=jpeg_quality, subsampling=0)
                        fileformat, height, width = "jpg", image_h, image_w
                    data_by_channel[ch].append(
                        {
                            "token": sd_token,
                            "sample_token": sample_token,
                            "ego_pose_token": pose_token,
                            "calibrated_sensor_token": calib[ch],
                            "timestamp": timestamp,
                            "fileformat": fileformat,
                            "is_key_frame": True,
                            "height": height,
                            "width": width,
                            "filename": filename,
                            "prev": "",
                            "next": "",
                        }
                    )
                if not with_annotations:
                    continue
                dicts = _global_annotations(
                    rendered["gt_boxes"].numpy(),
                    rendered["gt_labels"].tolist(),
                    rendered["gt_attributes"].tolist(),
                    lidar2global,
                )
                num_pts = np.asarray(meta["num_pts"]).tolist()
                for row, (d, instance_id) in enumerate(
                    zip(dicts, meta["instance_ids"].tolist(), strict=True)
                ):
                    instances.setdefault(instance_id, []).append(
                        {
                            "token": token("sample_annotation", sample_token, instance_id),
                            "sample_token": sample_token,
                            "instance_token": token("instance", split, k, instance_id),
                            "visibility_token": "4" if num_pts[row] > 0 else "1",
                            "attribute_tokens": []
                            if d["attribute_name"] == ""
                            else [attribute_token[ATTRIBUTES.index(d["attribute_name"])]],
                            "translation": d["translation"],
                            "size": d["size"],
                            "rotation": d["rotation"],
                            "prev": "",
                            "next": "",
                            "num_lidar_pts": int(num_pts[row]),
                            "num_radar_pts": 0,
                            "_category": DETECTION_CATEGORY[d["detection_name"]],
                            "_row": (frame, row),
                        }
                    )
            for records in data_by_channel.values():
                for prev, nxt in zip(records[:-1], records[1:], strict=True):
                    prev["next"], nxt["prev"] = nxt["token"], prev["token"]
                tables["sample_data"].extend(records)
            tables["sample"].extend(samples)
            scene_annotations = []
            for records in instances.values():  # records of an instance are in frame order
                for prev, nxt in zip(records[:-1], records[1:], strict=True):
                    prev["next"], nxt["prev"] = nxt["token"], prev["token"]
                category = records[0]["_category"]
                tables["instance"].append(
                    {
                        "token": records[0]["instance_token"],
                        "category_token": category_token[category],
                        "nbr_annotations": len(records),
                        "first_annotation_token": records[0]["token"],
                        "last_annotation_token": records[-1]["token"],
                    }
                )
                scene_annotations.extend(records)
            # Table order = (frame, synthetic row): the devkit lists sample["anns"] in table order, so the loader
            # returns the boxes of a sample in the synthetic dataset's row order.
            scene_annotations.sort(key=lambda rec: rec["_row"])
            for rec in scene_annotations:
                del rec["_category"], rec["_row"]
            tables["sample_annotation"].extend(scene_annotations)
            scene_token = samples[0]["scene_token"]
            tables["scene"].append(
                {
                    "token": scene_token,
                    "log_token": log_token,
                    "nbr_samples": len(samples),
                    "first_sample_token": samples[0]["token"],
                    "last_sample_token": samples[-1]["token"],
                    "name": scene_name,
                    "description": f"detr3d synthetic {split} scene {k}",
                }
            )
            scene_info.append(
                {
                    "name": scene_name,
                    "token": scene_token,
                    "official_split": official_split,
                    "synthetic_split": split,
                    "scene_index": k,
                }
            )
            if progress is not None:
                progress(f"{scene_name}: {len(samples)} samples, {len(scene_annotations)} annotations")

    map_file = f"maps/{map_token}.png"
    image_module.fromarray(np.zeros((8, 8), dtype=np.uint8)).save(root / map_file)
    tables["map"] = [
        {
            "token": map_token,
            "log_tokens": [rec["token"] for rec in tables["log"]],
            "category": "semantic_prior",
            "filename": map_file,
        }
    ]
    for name in _TABLES:
        write_json(table_dir / f"{name}.json", tables[name], indent=0)
    write_json(
        root / EXPORT_INFO_FILE,
        {
            "version": version,
            "seed": seed,
            "image_scale": float(image_scale),
            "samples_per_scene": samples_per_scene,
            "scenes_per_split": counts,
            "scenes": scene_info,
        },
        indent=0,
    )
    return root
