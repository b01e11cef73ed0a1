"""Official nuScenes evaluation: predictions -> global-frame result dicts -> submission JSON -> DetectionEval.

- `detections_to_results`: one sample's decoded LIDAR_TOP detections (``boxes (K, 9)``, ``scores``,
  ``labels``) -> the devkit's result dicts in the GLOBAL frame, with the sample's ``lidar2global =
  ego2global @ lidar2ego`` (LIDAR_TOP sample_data pose): translation = box centre, size = (w, l, h),
  rotation = yaw quaternion (w, x, y, z) composed with lidar2global's rotation (mmdet3d's
  ``lidar_nusc_box_to_global``), velocity = lidar2global's rotation applied to (vx, vy, 0), its (x, y) kept,
  detection_name, detection_score (a Python float) and attribute_name by the usual speed rule (moving above
  0.2 m/s of global speed, else the class default; `detr3d.classes.attribute_from_speed`).
- `write_submission`: ``{"meta": {use_camera: True, ...}, "results": {token: [dict]}}``, every sample token of
  the split present (empty lists added), at most 500 boxes per sample, strict JSON.
- `read_submission`: a submission file, checked: a clear error naming the file when it is not one (not
  JSON, e.g. a checkpoint; a JSON of another shape, e.g. a config; boxes without the devkit's keys).
- `run_official_eval`: ``nuscenes.eval.detection.evaluate.DetectionEval`` with
  ``config_factory("detection_cvpr_2019")`` on a root + version + split (the devkit's eval_set names:
  mini_train, mini_val, train, val, test) and a results file; writes ``metrics_summary.json`` (and
  ``metrics_details.json``) to ``out_dir`` and returns the summary dict; `summary_to_result` turns it into
  the layout of `detr3d.evaluation.metric.evaluate` (for `detr3d.evaluation.metric.format_table`).
- `official_inputs`: the ground truth and the predictions exactly as DetectionEval loads and filters them
  (global frame, ``ego_translation`` = the LIDAR_TOP ego position, ``num_pts`` = lidar + radar points,
  bicycles / motorcycles inside a ``static_object.bicycle_rack`` removed), so ``detr3d.evaluation.metric.evaluate`` on
  them reproduces DetectionEval without its NuScenes-bound loader.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from detr3d.boxes import boxes_to_result_dicts
from detr3d.classes import ATTRIBUTES, CLASSES
from detr3d.datasets.nuscenes import open_nuscenes, require_devkit, split_scenes
from detr3d.geometry import lidar_to_global, upright_global_xy, upright_global_yaw, yaw_to_quaternion
from detr3d.io import check_output_path, read_json, write_json

__all__ = [
    "MAX_BOXES_PER_SAMPLE",
    "SUBMISSION_META",
    "detections_to_results",
    "ground_truth_to_results",
    "official_inputs",
    "read_submission",
    "run_official_eval",
    "split_sample_tokens",
    "summary_to_result",
    "write_submission",
]

SUBMISSION_META: dict[str, bool] = {
    "use_camera": True,
    "use_lidar": False,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}
MAX_BOXES_PER_SAMPLE = 500
_RESULT_KEYS = (
    "translation",
    "size",
    "rotation",
    "velocity",
    "detection_name",
    "detection_score",
    "attribute_name",
)
_TP_SHORT = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}


def detections_to_results(detections: Mapping[str, Any], meta: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Decoded detections of one sample (``boxes (K, 9)`` lidar frame, ``scores (K,)``, ``labels (K,)``)
    -> nuScenes result dicts in the global frame, each with ``sample_token`` (see the module doc)."""
    return boxes_to_result_dicts(
        detections["boxes"],
        detections["scores"],
        detections["labels"],
        lidar_to_global(meta),
        sample_token=meta["sample_token"],
    )


def ground_truth_to_results(
    boxes: Any, labels: Any, attributes: Any, meta: Mapping[str, Any], *, ego_translation: bool = True
) -> list[dict[str, Any]]:
    """The loader's LIDAR_TOP ground truth of one sample -> nuScenes box dicts as the devkit stores them.

    The exact inverse of `detr3d.datasets.nuscenes` for upright global boxes: centre by ``lidar2global``, the
    rotation the yaw quaternion of the horizontal heading (`detr3d.geometry.upright_global_yaw`), the
    velocity the horizontal global vector with the lidar-frame (vx, vy) (`upright_global_xy`; NaN stays
    NaN). (`detections_to_results` instead rotates the box with the full lidar2global rotation, mmdet3d's
    convention for predictions; with the ~1.4 degree tilt of LIDAR_TOP the two differ at second order.)
    Adds ``sample_token``, ``num_pts`` (from meta, when present) and ``ego_translation`` (the LIDAR_TOP ego
    position, `detr3d.evaluation.metric`'s meaning) when asked.
    """
    b = np.asarray(boxes.detach().cpu() if hasattr(boxes, "detach") else boxes, dtype=np.float64).reshape(
        -1, 9
    )
    labels = np.asarray(labels).reshape(-1).tolist()
    attributes = np.asarray(attributes).reshape(-1).tolist()
    transform = lidar_to_global(meta)
    rot, trans = transform[:3, :3], transform[:3, 3]
    centres = b[:, :3] @ rot.T + trans
    yaws = upright_global_yaw(b[:, 6], rot)
    velocity = upright_global_xy(b[:, 7:9], rot)[:, :2]
    num_pts = np.asarray(meta["num_pts"]).tolist() if "num_pts" in meta else None
    ego = np.asarray(meta["ego2global"], dtype=np.float64)[:3, 3].tolist()
    out = []
    for i in range(len(b)):
        d = {
            "sample_token": meta["sample_token"],
            "translation": centres[i].tolist(),
            "size": b[i, 3:6].tolist(),
            "rotation": yaw_to_quaternion(float(yaws[i])).tolist(),
            "velocity": velocity[i].tolist(),
            "detection_name": CLASSES[int(labels[i])],
            "attribute_name": "" if int(attributes[i]) < 0 else ATTRIBUTES[int(attributes[i])],
        }
        if num_pts is not None:
            d["num_pts"] = int(num_pts[i])
        if ego_translation:
            d["ego_translation"] = ego
        out.append(d)
    return out


def _check_box(token: str, i: int, box: Mapping[str, Any]) -> dict[str, Any]:
    """A clean copy of one result dict with plain floats; ValueError naming the sample and box."""
    where = f"results[{token!r}][{i}]"
    missing = [k for k in _RESULT_KEYS if k not in box]
    if missing:
        raise ValueError(f"{where}: missing keys {missing}")
    out: dict[str, Any] = {"sample_token": token}
    for key, width in (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2)):
        values = np.asarray(box[key], dtype=np.float64).reshape(-1)
        if values.shape != (width,) or not np.isfinite(values).all():
            raise ValueError(f"{where}: {key!r} must be {width} finite numbers, got {box[key]!r}")
        out[key] = [float(v) for v in values]
    if min(out["size"]) <= 0:
        raise ValueError(f"{where}: 'size' must be positive, got {out['size']}")
    if box["detection_name"] not in CLASSES:
        raise ValueError(f"{where}: unknown detection_name {box['detection_name']!r}")
    score = float(box["detection_score"])
    if not math.isfinite(score):
        raise ValueError(f"{where}: detection_score must be finite, got {box['detection_score']!r}")
    if box["attribute_name"] not in ("", *ATTRIBUTES):
        raise ValueError(f"{where}: unknown attribute_name {box['attribute_name']!r}")
    out.update(
        detection_name=str(box["detection_name"]),
        detection_score=score,
        attribute_name=str(box["attribute_name"]),
    )
    if "sample_token" in box and box["sample_token"] != token:
        raise ValueError(f"{where}: sample_token {box['sample_token']!r} differs from its key")
    return out


def write_submission(
    predictions: Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | os.PathLike,
    *,
    sample_tokens: Iterable[str] | None = None,
    meta: Mapping[str, bool] | None = None,
) -> Path:
    """Write ``{"meta": ..., "results": ...}`` for the devkit; returns the path.

    ``predictions``: ``{sample_token: [result dict]}`` in the global frame. ``sample_tokens``: every sample of
    the split; missing ones get an empty list, a prediction for a token outside it is an error (DetectionEval
    requires the two sets to be equal). ``meta`` defaults to `SUBMISSION_META` (camera only). Only the
    devkit's keys are written (extras such as ``ego_translation`` are dropped); values are checked (finite,
    positive size, known names, at most 500 boxes per sample).
    """
    if not isinstance(predictions, Mapping):
        raise ValueError(
            f"predictions: expected a dict {{sample_token: [box, ...]}}, got {type(predictions)}"
        )
    results: dict[str, list[dict[str, Any]]] = {}
    for token, boxes in predictions.items():
        if len(boxes) > MAX_BOXES_PER_SAMPLE:
            raise ValueError(
                f"results[{token!r}]: {len(boxes)} boxes, at most {MAX_BOXES_PER_SAMPLE} allowed"
            )
        results[str(token)] = [_check_box(str(token), i, b) for i, b in enumerate(boxes)]
    if sample_tokens is not None:
        tokens = list(sample_tokens)
        extra = sorted(set(results) - set(tokens))
        if extra:
            raise ValueError(
                f"predictions: {len(extra)} sample tokens are not in the split, e.g. {extra[0]!r}"
            )
        results = {token: results.get(token, []) for token in tokens}
    meta = dict(SUBMISSION_META if meta is None else meta)
    return write_json(path, {"meta": meta, "results": results}, indent=None)


_EXPECTED_SUBMISSION = (
    'a nuScenes submission JSON {"meta": {...}, "results": {sample_token: [box, ...]}} (detr3d predict '
    "writes one)"
)


def read_submission(path: str | os.PathLike) -> dict[str, Any]:
    """The submission file ``path`` (`write_submission`'s format) as a dict; a ValueError (OSError when it
    is missing or a folder) naming the file and what was expected when it is not JSON, not of that shape,
    or a box lacks one of the devkit's keys. Values are left to the devkit."""
    data = read_json(path, "results", _EXPECTED_SUBMISSION)
    label = f"results {str(path)!r}"
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        keys = f"keys {sorted(data)[:6]}" if isinstance(data, dict) else f"a JSON {type(data).__name__}"
        raise ValueError(f"{label}: holds {keys}; expected {_EXPECTED_SUBMISSION}")
    if not isinstance(data.get("meta"), dict):
        raise ValueError(f'{label}: has no "meta" object; expected {_EXPECTED_SUBMISSION}')
    for token, boxes in data["results"].items():
        if not isinstance(boxes, list):
            raise ValueError(f"{label}: results[{token!r}] is not a list of boxes")
        for i, box in enumerate(boxes):
            missing = [k for k in _RESULT_KEYS if k not in box] if isinstance(box, dict) else _RESULT_KEYS
            if missing:
                raise ValueError(
                    f"{label}: results[{token!r}][{i}] lacks {list(missing)}; expected a box object with "
                    f"the keys {list(_RESULT_KEYS)}"
                )
    return data


def split_sample_tokens(nusc: Any, split: str | Sequence[str]) -> list[str]:
    """Sample tokens of the split's scenes (scene table order, time order within a scene)."""
    tokens = []
    for scene in split_scenes(nusc, split):
        token = scene["first_sample_token"]
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
    return tokens


def run_official_eval(
    root: str | os.PathLike,
    version: str,
    split: str,
    results_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    nusc: Any = None,
    config: str = "detection_cvpr_2019",
    verbose: bool = False,
    render_curves: bool = False,
    plot_examples: int = 0,
) -> dict[str, Any]:
    """The devkit's ``DetectionEval(...).main()`` on ``results_path``; returns ``metrics_summary`` (also
    written to ``out_dir/metrics_summary.json``): mean_ap, nd_score, tp_errors, label_aps, ...

    ``split`` is the devkit's eval_set (mini_val, val, ...; a custom name needs ``<version>/splits.json``).
    ``nusc``: an open NuScenes to reuse (default: `detr3d.datasets.nuscenes.open_nuscenes`).
    """
    require_devkit()
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    results_path = Path(results_path)
    read_submission(results_path)  # clear errors first: the devkit's loader asserts or raises KeyError
    out_dir = check_output_path(out_dir, "out_dir", folder=True)
    nusc = open_nuscenes(root, version) if nusc is None else nusc
    out_dir.mkdir(parents=True, exist_ok=True)

    def run() -> dict[str, Any]:
        evaluator = DetectionEval(
            nusc,
            config_factory(config),
            str(results_path),
            eval_set=split,
            output_dir=str(out_dir),
            verbose=verbose,
        )
        return evaluator.main(plot_examples=plot_examples, render_curves=render_curves)

    if verbose:
        return run()
    import contextlib
    import io

    # main() prints its table unconditionally and the loaders draw tqdm bars on stderr.
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return run()


def summary_to_result(summary: Mapping[str, Any]) -> dict[str, Any]:
    """A devkit ``metrics_summary`` dict -> the layout of `detr3d.evaluation.metric.evaluate` (mAP, NDS, mATE, ...,
    per_class {AP, AP@0.5, ..., ATE, ...}); NaN where the devkit has NaN / null."""

    def num(x: Any) -> float:
        return math.nan if x is None else float(x)

    out: dict[str, Any] = {"mAP": num(summary["mean_ap"]), "NDS": num(summary["nd_score"])}
    for metric, short in _TP_SHORT.items():
        out[f"m{short}"] = num(summary["tp_errors"][metric])
    per_class = {}
    for name in CLASSES:
        entry = {"AP": num(summary["mean_dist_aps"][name])}
        for dist, ap in summary["label_aps"][name].items():
            entry[f"AP@{float(dist)!r}"] = num(ap)
        for metric, short in _TP_SHORT.items():
            entry[short] = num(summary["label_tp_errors"][name][metric])
        per_class[name] = entry
    out["per_class"] = per_class
    return out


def _bike_racks(nusc: Any, sample: Mapping[str, Any]) -> list[Any]:
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    racks = []
    for ann_token in sample["anns"]:
        ann = nusc.get("sample_annotation", ann_token)
        if ann["category_name"] == "static_object.bicycle_rack":
            racks.append(Box(ann["translation"], ann["size"], Quaternion(ann["rotation"])))
    return racks


def _in_rack(box: Mapping[str, Any], racks: list[Any]) -> bool:
    if box["detection_name"] not in ("bicycle", "motorcycle") or not racks:
        return False
    from nuscenes.utils.geometry_utils import points_in_box

    point = np.asarray(box["translation"], dtype=np.float64).reshape(3, 1)
    return any(bool(points_in_box(rack, point).any()) for rack in racks)


def official_inputs(
    nusc: Any,
    split: str | Sequence[str],
    predictions: Mapping[str, Sequence[Mapping[str, Any]]] | str | os.PathLike,
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, list[dict[str, Any]]]]:
    """(ground truth, predictions) for `detr3d.evaluation.metric.evaluate`, as DetectionEval sees them.

    Ground truth: every annotation of the split's samples with a detection class (translation, size,
    rotation, velocity = ``box_velocity[:2]``, attribute, ``num_pts`` = lidar + radar points);
    ``predictions``: a dict or a submission file. Both get ``ego_translation`` = the LIDAR_TOP ego pose
    translation of their sample (`detr3d.evaluation.metric`'s meaning: the ego position) and lose bicycles / motorcycles
    whose centre is inside a bicycle-rack annotation. Distance and point filters stay `evaluate`'s job.
    """
    require_devkit()
    from nuscenes.eval.detection.utils import category_to_detection_name

    if not isinstance(predictions, Mapping):
        predictions = read_submission(predictions)["results"]
    attribute_names = {rec["token"]: rec["name"] for rec in nusc.attribute}
    gt: dict[str, list[dict[str, Any]]] = {}
    pred: dict[str, list[dict[str, Any]]] = {}
    for token in split_sample_tokens(nusc, split):
        sample = nusc.get("sample", token)
        lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        ego = [float(v) for v in nusc.get("ego_pose", lidar_sd["ego_pose_token"])["translation"]]
        racks = _bike_racks(nusc, sample)
        boxes = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            attrs = ann["attribute_tokens"]
            if len(attrs) > 1:
                raise ValueError(f"annotation {ann_token!r}: more than one attribute")
            box = {
                "sample_token": token,
                "translation": list(ann["translation"]),
                "size": list(ann["size"]),
                "rotation": list(ann["rotation"]),
                "velocity": [float(v) for v in nusc.box_velocity(ann_token)[:2]],
                "detection_name": name,
                "attribute_name": attribute_names[attrs[0]] if attrs else "",
                "num_pts": int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]),
                "ego_translation": ego,
            }
            if not _in_rack(box, racks):
                boxes.append(box)
        gt[token] = boxes
        pred[token] = [
            {**dict(b), "ego_translation": ego} for b in predictions.get(token, []) if not _in_rack(b, racks)
        ]
    extra = sorted(set(predictions) - set(gt))
    if extra:
        raise ValueError(f"predictions: {len(extra)} sample tokens are not in the split, e.g. {extra[0]!r}")
    return gt, pred
