"""The real nuScenes dataset (any version folder) as samples of the ARCHITECTURE.md contract.

``NuScenesDataset(root, version, split)`` reads the tables with ``nuscenes.NuScenes`` (nuscenes-devkit, the
optional extra: ``pip install "detr3d[nuscenes]"``) and yields the same dict as ``SyntheticNuScenes``:

- ``images`` (6, 3, H, W) float32 in the camera order CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK,
  CAM_BACK_LEFT, CAM_BACK_RIGHT: the JPEGs, resized (bilinear) to the 1600x900 nuScenes image scaled by
  ``image_scale`` (rounded, exactly as ``SyntheticNuScenes``: 0.14 -> 224x126; None keeps the stored size,
  so an exported synthetic root, stored at 224x126, and real nuScenes take the same flag), normalised
  (``normalization``: "pytorch" = RGB ImageNet mean/std, the synthetic data's; "caffe" = BGR, mean
  (103.53, 116.28, 123.675), std 1, the published R101 weights'; or an explicit ``(mean, std, to_bgr)``),
  zero-padded at the bottom/right to a multiple of ``pad_divisor`` (1600x900 -> 1600x928);
- ``lidar2img`` (6, 4, 4) = K4 @ inv(cam2lidar), with the mmdet3d recipe
  ``cam2lidar = inv(ego2global_lidar @ lidar2ego) @ (ego2global_cam @ cam2ego)``, every sample_data with its
  own ego pose; K's rows 0 / 1 scaled by the resize factors of width / height;
- ``gt_boxes`` (M, 9) in the LIDAR_TOP frame: gravity centre, (w, l, h), yaw (the heading's azimuth in the
  lidar xy plane), velocity ``nusc.box_velocity`` (global, from neighbouring annotations) rotated into the
  lidar frame, NaN kept where the devkit has none; ``gt_labels`` (M,) via the devkit's
  ``category_to_detection_name``; ``gt_attributes`` (M,) ATTRIBUTES indices or -1. Boxes with
  ``num_lidar_pts + num_radar_pts == 0`` are dropped unless ``keep_empty_boxes`` (as mmdet3d's valid_flag);
  boxes whose centre lies outside the BEV ``pc_range`` are dropped unless ``pc_range=None`` (mmdet3d's
  ObjectRangeFilter; it never removes a box the metric counts: every class range is < 51.2 m minus the
  lidar's ~1 m offset from the ego origin);
- ``meta``: sample_token, scene_token, scene_name, timestamp, prev, next, frame_index, cam_names, lidar2ego
  and ego2global (of the LIDAR_TOP sample_data, float64 4x4), num_pts (lidar + radar points per kept box),
  num_cams_visible (cameras in which any box corner projects into the image in front of the camera, the
  devkit's ``BoxVisibility.ANY``), instance_tokens, annotation_tokens, image_files, image_size_unpadded.

Broken files: an image that is missing or cannot be decoded raises `SampleFileError` naming the file and
the sample; a table that cannot be parsed raises `SampleFileError` naming the table. With
``skip_bad_samples=True`` samples with missing images are dropped when the dataset is built, and a sample
whose image fails to decode is replaced by the next good one when it is read; either way the sample token
and the reason are recorded in ``skipped`` (per process: DataLoader workers count their own) and a warning
is issued.

Splits: the official names of ``nuscenes.utils.splits`` (train, val, test, mini_train, mini_val,
train_detect, train_track; checked against the version as the devkit does), "all" (every scene of the
version), or an explicit sequence of scene names. Samples are ordered scene by scene (table order), in time
order within a scene.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch

from detr3d.boxes import PC_RANGE, result_dict_to_box
from detr3d.classes import ATTRIBUTES, CLASSES
from detr3d.datasets.rig import CAM_NAMES, scaled_image_size
from detr3d.datasets.sample import normalize_images, resolve_normalization
from detr3d.geometry import box_corners, quaternion_to_matrix
from detr3d_ops._messages import shown

__all__ = [
    "INSTALL_HINT",
    "NuScenesDataset",
    "SampleFileError",
    "build_nuscenes_dataset",
    "open_nuscenes",
    "require_devkit",
    "split_scenes",
]

INSTALL_HINT = 'pip install "detr3d[nuscenes]"'
_ATTRIBUTE_INDEX = {name: i for i, name in enumerate(ATTRIBUTES)}
_CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}


class SampleFileError(OSError):
    """A dataset file (image or table) is missing, truncated or corrupt; the message names the file."""


def require_devkit() -> Any:
    """The ``nuscenes`` package, or ImportError with the install hint when nuscenes-devkit is missing."""
    try:
        import nuscenes
        import nuscenes.eval.detection.utils  # noqa: F401 - the category mapping
        import nuscenes.utils.splits  # noqa: F401
    except ImportError as err:
        raise ImportError(
            "the nuScenes dataset needs nuscenes-devkit (the optional nuScenes extra); install it with: "
            f"{INSTALL_HINT}"
        ) from err
    return nuscenes


@lru_cache(maxsize=4)
def _open_cached(root: str, version: str, verbose: bool) -> Any:
    return require_devkit().NuScenes(version=version, dataroot=root, verbose=verbose)


def open_nuscenes(root: str | os.PathLike, version: str = "v1.0-mini", verbose: bool = False) -> Any:
    """A ``nuscenes.NuScenes`` of ``root/version`` (cached: train and val datasets share one instance).

    Raises FileNotFoundError naming the folder when ``root/version`` has no tables.
    """
    require_devkit()
    path = Path(root).expanduser().resolve()
    if not (path / version / "sample.json").is_file():
        raise FileNotFoundError(_no_tables_message(root, path, version))
    try:
        return _open_cached(str(path), version, bool(verbose))
    except (ValueError, KeyError, TypeError) as err:  # json.JSONDecodeError is a ValueError
        broken = _first_unparsable_table(path / version)
        if broken is None:
            raise
        raise SampleFileError(f"nuScenes table {str(broken[0])!r}: cannot be parsed ({broken[1]})") from err


def _no_tables_message(root: str | os.PathLike, path: Path, version: str) -> str:
    """Why ``path / version`` holds no nuScenes tables, naming the root and what it should hold."""
    tables = path / version
    if not path.exists():
        reason = f"{str(path)!r} does not exist"
    elif not path.is_dir():
        reason = f"{str(path)!r} is a file"
    elif not tables.is_dir():
        others = sorted(p.parent.name for p in path.glob("*/sample.json"))
        reason = f"{str(path)!r} has no {version}/ folder" + (
            f"; it has tables for {', '.join(others)}" if others else ""
        )
    else:
        reason = f"{str(tables)!r} has no sample.json"
    return (
        f"root {str(root)!r}: no nuScenes tables at {str(tables)!r} ({reason}); expected the folder "
        f"holding {version}/ (sample.json, scene.json, ...), samples/ and maps/ (see docs/nuscenes.md)"
    )


def _first_unparsable_table(folder: Path) -> tuple[Path, str] | None:
    """The first table of ``folder`` that is not a JSON list of records (only run after a failed open)."""
    for table in sorted(folder.glob("*.json")):
        try:
            with open(table, encoding="utf-8") as f:
                records = json.load(f)
        except (OSError, ValueError) as err:
            return table, f"{type(err).__name__}: {err}"
        if not isinstance(records, list):
            return table, f"expected a JSON list of records, got {type(records).__name__}"
    return None


def split_scenes(nusc: Any, split: str | Sequence[str]) -> list[dict[str, Any]]:
    """The scene records of ``split`` present in ``nusc``, in table order.

    ``split``: an official split name (version-checked like the devkit), "all", or scene names.
    """
    require_devkit()
    from nuscenes.utils.splits import create_splits_scenes

    present = {rec["name"]: rec for rec in nusc.scene}
    if isinstance(split, str):
        if split == "all":
            return list(nusc.scene)
        official = create_splits_scenes()
        if split not in official:
            raise ValueError(
                f"split: expected one of {sorted(official)} or 'all' or a list of scene names, got {split!r}"
            )
        version = nusc.version
        needs = (
            "trainval"
            if split in ("train", "val", "train_detect", "train_track")
            else ("mini" if split.startswith("mini") else "test")
        )
        if not version.endswith(needs):
            raise ValueError(
                f"split: {split!r} belongs to a *{needs} version, but the version is {version!r}"
            )
        names = set(official[split])
        scenes = [rec for rec in nusc.scene if rec["name"] in names]
        if not scenes:
            raise ValueError(f"split: none of the {len(names)} scenes of {split!r} is in {version!r}")
        return scenes
    names = list(split)
    if not names or not all(isinstance(n, str) for n in names):
        raise ValueError(f"split: expected a split name or a non-empty list of scene names, got {split!r}")
    missing = [n for n in names if n not in present]
    if missing:
        raise ValueError(f"split: scenes {missing[:5]} are not in {nusc.version!r}")
    wanted = set(names)
    return [rec for rec in nusc.scene if rec["name"] in wanted]


def _transform(record: dict[str, Any]) -> np.ndarray:
    """4x4 float64 of a calibrated_sensor / ego_pose record (rotation w, x, y, z; translation)."""
    mat = np.eye(4)
    mat[:3, :3] = quaternion_to_matrix(record["rotation"])
    mat[:3, 3] = np.asarray(record["translation"], dtype=np.float64)
    return mat


class NuScenesDataset(torch.utils.data.Dataset):
    """nuScenes samples in the contract format; ``ds[i]`` is the dict of ARCHITECTURE.md (see the module doc).

    Args:
        root: the folder holding ``<version>/`` (tables), ``samples/`` and ``maps/``.
        version: the table folder, e.g. "v1.0-mini", "v1.0-trainval", "v1.0-test".
        split: official split name, "all", or a list of scene names.
        image_scale: output size = 1600x900 x image_scale, rounded (0.14 -> 224x126), whatever the stored
            size; None (default) keeps the stored size (1600x900 for real nuScenes); intrinsics follow.
        normalization: "pytorch", "caffe" or (mean, std, to_bgr) (see `resolve_normalization`).
        pad_divisor: pad H and W up to a multiple of this.
        keep_empty_boxes: keep gt boxes without lidar/radar points (meta num_pts 0; the metric drops them).
        pc_range: drop gt boxes whose centre is outside (x_min, y_min, _, x_max, y_max, _); None keeps all.
        nusc: an open ``NuScenes`` to reuse (default: `open_nuscenes`, cached per root and version).
        skip_bad_samples: drop samples with missing images and replace samples with undecodable images by
            the next good one instead of raising `SampleFileError`; ``skipped`` maps their tokens to why.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        version: str = "v1.0-mini",
        split: str | Sequence[str] = "mini_train",
        *,
        image_scale: float | None = None,
        normalization: str | tuple[Sequence[float], Sequence[float], bool] = "pytorch",
        pad_divisor: int = 32,
        keep_empty_boxes: bool = False,
        pc_range: Sequence[float] | None = PC_RANGE,
        nusc: Any = None,
        verbose: bool = False,
        skip_bad_samples: bool = False,
    ) -> None:
        require_devkit()
        if image_scale is not None:
            scaled_image_size(image_scale)  # the rig's bounds, checked before the tables are read
        if isinstance(pad_divisor, bool) or not isinstance(pad_divisor, int) or pad_divisor < 1:
            raise ValueError(f"pad_divisor: expected a positive int, got {pad_divisor!r}")
        if pc_range is not None and len(pc_range) != 6:
            raise ValueError(f"pc_range: expected 6 numbers or None, got {shown(pc_range)}")
        self.root = Path(root)
        self.version = version
        self.nusc = open_nuscenes(root, version, verbose) if nusc is None else nusc
        self.split = split if isinstance(split, str) else list(split)
        self.image_scale = None if image_scale is None else float(image_scale)
        self._target_size = None if image_scale is None else scaled_image_size(float(image_scale))
        self.normalization = resolve_normalization(normalization)
        self.pad_divisor = pad_divisor
        self.keep_empty_boxes = bool(keep_empty_boxes)
        self.pc_range = None if pc_range is None else tuple(float(v) for v in pc_range)
        self.scenes = split_scenes(self.nusc, split)
        self.sample_tokens: list[str] = []
        self._frame_index: list[int] = []
        for scene in self.scenes:
            token, frame = scene["first_sample_token"], 0
            while token:
                self.sample_tokens.append(token)
                self._frame_index.append(frame)
                token = self.nusc.get("sample", token)["next"]
                frame += 1
        self.skip_bad_samples = bool(skip_bad_samples)
        self.skipped: dict[str, str] = {}  # sample token -> reason, for skip_bad_samples
        if self.skip_bad_samples:
            self._drop_samples_with_missing_images()
        if not self.sample_tokens:
            raise ValueError(f"split: {split!r} has no samples in {version!r}")
        self.has_annotations = len(self.nusc.sample_annotation) > 0

    def _drop_samples_with_missing_images(self) -> None:
        keep = []
        for i, token in enumerate(self.sample_tokens):
            sample = self.nusc.get("sample", token)
            missing = [
                path
                for cam in CAM_NAMES
                if cam in sample["data"]
                and not (
                    path := Path(self.nusc.dataroot) / self._sample_data(sample, cam)["filename"]
                ).is_file()
            ]
            if missing:
                self._skip(token, f"missing image {str(missing[0])!r}")
            else:
                keep.append(i)
        self.sample_tokens = [self.sample_tokens[i] for i in keep]
        self._frame_index = [self._frame_index[i] for i in keep]

    def _skip(self, token: str, reason: str) -> None:
        self.skipped[token] = reason
        warnings.warn(f"skipping sample {token!r}: {reason}", RuntimeWarning, stacklevel=3)

    @property
    def num_skipped(self) -> int:
        return len(self.skipped)

    def __len__(self) -> int:
        return len(self.sample_tokens)

    @property
    def num_samples(self) -> int:
        return len(self.sample_tokens)

    def _check_index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, int | np.integer):
            raise ValueError(f"index: expected an int, got {index!r}")
        position = int(index) + (len(self) if index < 0 else 0)
        if not 0 <= position < len(self):
            raise IndexError(f"index: {index} out of range for {len(self)} samples")
        return position

    # ------------------------------------------------------------------------------------------ geometry

    def _sample_data(self, sample: dict[str, Any], channel: str) -> dict[str, Any]:
        if channel not in sample["data"]:
            raise ValueError(f"sample {sample['token']!r}: has no {channel} keyframe")
        return self.nusc.get("sample_data", sample["data"][channel])

    def _scaled_size(self, height: int, width: int) -> tuple[int, int]:
        return (height, width) if self._target_size is None else self._target_size

    def geometry(self, index: int) -> dict[str, Any]:
        """The sample's frames: ``lidar2ego``, ``ego2global`` (4, 4), ``cam2lidar``, ``intrinsics``,
        ``lidar2img`` (N, 4, 4) float64 for the resized image, ``image_size`` (h, w) before padding,
        ``image_files`` (N,) absolute paths."""
        sample = self.nusc.get("sample", self.sample_tokens[self._check_index(index)])
        lidar_sd = self._sample_data(sample, "LIDAR_TOP")
        lidar2ego = _transform(self.nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"]))
        ego2global = _transform(self.nusc.get("ego_pose", lidar_sd["ego_pose_token"]))
        global2lidar = np.linalg.inv(ego2global @ lidar2ego)
        cam2lidar, intrinsics, files, sizes = [], [], [], set()
        for cam in CAM_NAMES:
            sd = self._sample_data(sample, cam)
            calib = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            cam2ego = _transform(calib)
            cam_ego2global = _transform(self.nusc.get("ego_pose", sd["ego_pose_token"]))
            cam2lidar.append(global2lidar @ cam_ego2global @ cam2ego)
            h, w = int(sd["height"]), int(sd["width"])
            new_h, new_w = self._scaled_size(h, w)
            k4 = np.eye(4)
            k4[:3, :3] = np.asarray(calib["camera_intrinsic"], dtype=np.float64)
            k4[0] *= new_w / w
            k4[1] *= new_h / h
            intrinsics.append(k4)
            files.append(str(Path(self.nusc.dataroot) / sd["filename"]))
            sizes.add((new_h, new_w))
        if len(sizes) != 1:
            raise ValueError(
                f"sample {sample['token']!r}: cameras have different image sizes {sorted(sizes)}"
            )
        cam2lidar_arr, k_arr = np.stack(cam2lidar), np.stack(intrinsics)
        return {
            "lidar2ego": lidar2ego,
            "ego2global": ego2global,
            "cam2lidar": cam2lidar_arr,
            "intrinsics": k_arr,
            "lidar2img": k_arr @ np.linalg.inv(cam2lidar_arr),
            "image_size": sizes.pop(),
            "image_files": files,
        }

    # ------------------------------------------------------------------------------------------- boxes

    def _annotation_rows(
        self, sample: dict[str, Any], global2lidar: np.ndarray
    ) -> tuple[np.ndarray, list[int], list[int], list[int], list[str], list[str]]:
        """All detection-class annotations of the sample: boxes (K, 9), labels, attributes, num_pts, tokens."""
        from nuscenes.eval.detection.utils import category_to_detection_name

        boxes, labels, attrs, num_pts, instances, tokens = [], [], [], [], [], []
        for ann_token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or name not in _CLASS_INDEX:
                continue
            record = {
                "translation": ann["translation"],
                "size": ann["size"],
                "rotation": ann["rotation"],
                "velocity": self.nusc.box_velocity(ann_token)[:2],  # global, NaN without neighbours
            }
            boxes.append(result_dict_to_box(record, global2lidar))
            labels.append(_CLASS_INDEX[name])
            attr_names = [self.nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]]
            attrs.append(_ATTRIBUTE_INDEX.get(attr_names[0], -1) if attr_names else -1)
            num_pts.append(int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]))
            instances.append(ann["instance_token"])
            tokens.append(ann_token)
        array = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
        return array, labels, attrs, num_pts, instances, tokens

    def _keep(self, boxes: np.ndarray, num_pts: np.ndarray) -> np.ndarray:
        keep = np.ones(len(boxes), dtype=bool)
        if not self.keep_empty_boxes:
            keep &= num_pts > 0
        if self.pc_range is not None:
            r = self.pc_range
            x, y = boxes[:, 0], boxes[:, 1]
            keep &= (x > r[0]) & (y > r[1]) & (x < r[3]) & (y < r[4])
        return keep

    @staticmethod
    def cameras_visible(
        boxes: np.ndarray, lidar2img: np.ndarray, image_size: tuple[int, int], min_depth: float = 0.1
    ) -> np.ndarray:
        """(K,) cameras in which the box is visible as the devkit's ``box_in_image(..., BoxVisibility.ANY)``:
        some corner with depth > min_depth projects inside the (h, w) image."""
        if len(boxes) == 0:
            return np.zeros(0, dtype=np.int64)
        corners = box_corners(np.asarray(boxes, dtype=np.float64))  # (K, 8, 3)
        homo = np.concatenate([corners, np.ones(corners.shape[:2] + (1,))], axis=2)
        proj = np.einsum("nij,kcj->nkci", lidar2img, homo)  # (N, K, 8, 4)
        depth = proj[..., 2]
        safe = np.where(np.abs(depth) > 1e-9, depth, 1e-9)
        u, v = proj[..., 0] / safe, proj[..., 1] / safe
        h, w = image_size
        inside = (depth > min_depth) & (u > 0) & (u < w) & (v > 0) & (v < h)
        return inside.any(axis=2).sum(axis=0).astype(np.int64)

    def annotations(self, index: int) -> dict[str, Any]:
        """The sample without images: ``gt_boxes``, ``gt_labels``, ``gt_attributes``, ``lidar2img``,
        ``image_size`` (padded) and ``meta``."""
        position = self._check_index(index)
        token = self.sample_tokens[position]
        sample = self.nusc.get("sample", token)
        geo = self.geometry(position)
        global2lidar = np.linalg.inv(geo["ego2global"] @ geo["lidar2ego"])
        boxes, labels, attrs, num_pts, instances, ann_tokens = self._annotation_rows(sample, global2lidar)
        num_pts_arr = np.asarray(num_pts, dtype=np.int64)
        keep = self._keep(boxes, num_pts_arr)
        rows = np.flatnonzero(keep)
        boxes = boxes[rows]
        h, w = geo["image_size"]
        padded = (-(-h // self.pad_divisor) * self.pad_divisor, -(-w // self.pad_divisor) * self.pad_divisor)
        scene = self.nusc.get("scene", sample["scene_token"])
        meta = {
            "sample_token": token,
            "scene_token": sample["scene_token"],
            "scene_name": scene["name"],
            "prev": sample["prev"],
            "next": sample["next"],
            "timestamp": int(sample["timestamp"]),
            "frame_index": self._frame_index[position],
            "cam_names": list(CAM_NAMES),
            "lidar2ego": geo["lidar2ego"],
            "ego2global": geo["ego2global"],
            "num_pts": num_pts_arr[rows],
            "num_cams_visible": self.cameras_visible(boxes, geo["lidar2img"], geo["image_size"]),
            "instance_tokens": [instances[i] for i in rows],
            "annotation_tokens": [ann_tokens[i] for i in rows],
            "image_files": geo["image_files"],
            "image_size_unpadded": geo["image_size"],
        }
        return {
            "gt_boxes": torch.from_numpy(boxes.astype(np.float32)).reshape(-1, 9),
            "gt_labels": torch.tensor([labels[i] for i in rows], dtype=torch.int64),
            "gt_attributes": torch.tensor([attrs[i] for i in rows], dtype=torch.int64),
            "lidar2img": torch.from_numpy(geo["lidar2img"].astype(np.float32)),
            "image_size": padded,
            "meta": meta,
        }

    # ------------------------------------------------------------------------------------------ images

    def load_images(self, files: Sequence[str], size: tuple[int, int]) -> np.ndarray:
        """uint8 RGB (N, h, w, 3) of the image files, resized (bilinear) to ``size`` (h, w) when needed."""
        from PIL import Image

        out = np.empty((len(files), size[0], size[1], 3), dtype=np.uint8)
        for i, path in enumerate(files):
            try:
                with Image.open(path) as img:
                    img = img.convert("RGB")  # decodes: truncated or corrupt data fails here
                    if img.size != (size[1], size[0]):
                        img = img.resize((size[1], size[0]), Image.BILINEAR)
                    out[i] = np.asarray(img)
            except FileNotFoundError as err:
                raise SampleFileError(f"image {str(path)!r}: no such file") from err
            except Exception as err:  # PIL raises OSError, ValueError, SyntaxError, ... for broken files
                raise SampleFileError(
                    f"image {str(path)!r}: cannot be decoded ({type(err).__name__}: {err})"
                ) from err
        return out

    def normalize(self, raw: np.ndarray, padded: tuple[int, int]) -> torch.Tensor:
        """uint8 RGB (N, h, w, 3) -> float32 (N, 3, H, W) in this dataset's normalisation, zero-padded."""
        return normalize_images(raw, padded, self.normalization)

    def raw_sample(self, index: int) -> dict[str, Any]:
        """`annotations` plus ``images_uint8`` (N, h, w, 3) RGB before normalisation and padding.

        `SampleFileError` (naming the file and the sample) for a missing or undecodable image; with
        ``skip_bad_samples`` the next sample whose images load is returned instead (and the bad one recorded).
        """
        position = self._check_index(index)
        for attempt in range(len(self)):
            current = (position + attempt) % len(self)
            if self.skip_bad_samples and self.sample_tokens[current] in self.skipped:
                continue  # known bad: not decoded (nor warned about) again
            out = self.annotations(current)
            meta = out["meta"]
            try:
                out["images_uint8"] = self.load_images(meta["image_files"], meta["image_size_unpadded"])
            except SampleFileError as err:
                message = f"sample {meta['sample_token']!r} (index {current}): {err}"
                if not self.skip_bad_samples:
                    raise SampleFileError(message) from err.__cause__
                self._skip(meta["sample_token"], str(err))
                continue
            return out
        raise SampleFileError(f"no sample of the {len(self)} in split {self.split!r} has readable images")

    def __getitem__(self, index: int) -> dict[str, Any]:
        """The contract sample: images, image_size, lidar2img, gt_boxes, gt_labels, gt_attributes, meta."""
        raw = self.raw_sample(index)
        return {
            "images": self.normalize(raw["images_uint8"], raw["image_size"]),
            "image_size": raw["image_size"],
            "lidar2img": raw["lidar2img"],
            "gt_boxes": raw["gt_boxes"],
            "gt_labels": raw["gt_labels"],
            "gt_attributes": raw["gt_attributes"],
            "meta": raw["meta"],
        }


def build_nuscenes_dataset(
    root: str | os.PathLike,
    version: str = "v1.0-mini",
    split: str | Sequence[str] = "mini_train",
    **kwargs: Any,
) -> NuScenesDataset:
    """``NuScenesDataset(root, version, split, **kwargs)``; the entry point the CLI uses."""
    return NuScenesDataset(root, version, split, **kwargs)
