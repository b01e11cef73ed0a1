"""detr3d.evaluation.metric against nuscenes-devkit's own DetectionEval.evaluate (accumulate, calc_ap, calc_tp, metrics)."""

from __future__ import annotations

import copy
import math
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
import pytest

from detr3d.classes import CLASSES
from detr3d.evaluation.metric import TP_METRICS, evaluate, evaluate_subset, filter_boxes, format_table

if TYPE_CHECKING:
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionConfig


def _devkit() -> SimpleNamespace:
    """nuscenes-devkit's evaluation classes; skips the calling test (only it) when the devkit is missing."""
    pytest.importorskip("nuscenes")
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig
    from nuscenes.eval.detection.evaluate import DetectionEval

    return SimpleNamespace(
        config_factory=config_factory,
        EvalBoxes=EvalBoxes,
        DetectionBox=DetectionBox,
        DetectionConfig=DetectionConfig,
        DetectionEval=DetectionEval,
    )


TOL = 1e-9

_SIZES = {
    "car": (1.9, 4.6, 1.7),
    "truck": (2.5, 7.0, 3.0),
    "trailer": (2.9, 12.0, 3.9),
    "bus": (2.9, 11.0, 3.5),
    "construction_vehicle": (2.8, 6.4, 3.2),
    "bicycle": (0.6, 1.7, 1.3),
    "motorcycle": (0.8, 2.1, 1.5),
    "pedestrian": (0.7, 0.7, 1.8),
    "traffic_cone": (0.4, 0.4, 1.1),
    "barrier": (2.5, 0.5, 1.0),
}
_VEHICLE_ATTRS = ("vehicle.moving", "vehicle.parked", "vehicle.stopped")
_CYCLE_ATTRS = ("cycle.with_rider", "cycle.without_rider")
_VALID_ATTRS = {
    **{name: _VEHICLE_ATTRS for name in ("car", "truck", "trailer", "bus", "construction_vehicle")},
    "bicycle": _CYCLE_ATTRS,
    "motorcycle": _CYCLE_ATTRS,
    "pedestrian": ("pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"),
    "traffic_cone": ("",),
    "barrier": ("",),
}


# ----------------------------------------------------------------------------------------------------------
# Random scenes
# ----------------------------------------------------------------------------------------------------------


def _quaternion(rng: np.random.Generator, yaw: float) -> list[float]:
    """A yaw rotation composed with a small tilt about x, at a random (non-unit) scale."""
    tilt = rng.normal(0.0, 0.05)
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    qx = np.array([math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0])
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qx
    q = np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
    scale = rng.choice([1.0, rng.uniform(0.5, 2.0)])
    return (q * scale).tolist()


def _gt_box(rng: np.random.Generator, name: str, ego: np.ndarray) -> dict:
    radius, angle = rng.uniform(0.0, 60.0), rng.uniform(0.0, 2 * math.pi)
    centre = ego + np.array([radius * math.cos(angle), radius * math.sin(angle), rng.uniform(-1.0, 2.0)])
    velocity = rng.normal(0.0, 3.0, 2)
    if rng.random() < 0.15:
        velocity[:] = np.nan
    attribute = "" if rng.random() < 0.05 else str(rng.choice(_VALID_ATTRS[name]))
    box = {
        "translation": centre.tolist(),
        "size": (np.array(_SIZES[name]) * rng.uniform(0.8, 1.2, 3)).tolist(),
        "rotation": _quaternion(rng, rng.uniform(-math.pi, math.pi)),
        "velocity": velocity.tolist(),
        "detection_name": name,
        "attribute_name": attribute,
        "ego_translation": ego.tolist(),
    }
    if rng.random() < 0.7:
        box["num_pts"] = int(rng.integers(0, 20))
    return box


def _noisy_copy(rng: np.random.Generator, gt: dict, noise: float) -> dict:
    """A detection of ``gt`` with position/size/yaw/velocity/attribute noise and a score that tracks quality."""
    sigma = noise * rng.uniform(0.05, 1.5)
    yaw_gt = math.atan2(
        2 * (gt["rotation"][0] * gt["rotation"][3] + gt["rotation"][1] * gt["rotation"][2]),
        gt["rotation"][0] ** 2 + gt["rotation"][1] ** 2 - gt["rotation"][2] ** 2 - gt["rotation"][3] ** 2,
    )
    yaw = yaw_gt + rng.normal(0.0, 0.3) + (math.pi if rng.random() < 0.1 else 0.0)
    velocity = np.nan_to_num(np.array(gt["velocity"]), nan=0.0) + rng.normal(0.0, 1.0, 2)
    if rng.random() < 0.05:
        velocity[:] = np.nan
    name = gt["detection_name"]
    attribute = gt["attribute_name"] if rng.random() < 0.8 else str(rng.choice(_VALID_ATTRS[name]))
    score = float(np.clip(0.9 - 0.3 * sigma + rng.normal(0.0, 0.15), 0.01, 1.0))
    return {
        "translation": (np.array(gt["translation"]) + rng.normal(0.0, sigma, 3) * [1, 1, 0.3]).tolist(),
        "size": (np.array(gt["size"]) * np.exp(rng.normal(0.0, 0.1, 3))).tolist(),
        "rotation": _quaternion(rng, yaw),
        "velocity": velocity.tolist(),
        "detection_name": name,
        "attribute_name": attribute,
        "detection_score": round(score, 2),  # two decimals: many score ties
        "ego_translation": gt["ego_translation"],
    }


def _false_positive(rng: np.random.Generator, ego: np.ndarray) -> dict:
    name = str(rng.choice(CLASSES))
    box = _noisy_copy(rng, _gt_box(rng, name, ego), 1.0)
    box["detection_score"] = round(float(rng.uniform(0.01, 0.6)), 2)
    return box


def make_scene(seed: int, n_samples: int = 6, noise: float = 1.0, max_per_class: int = 5):
    """Random (ground_truth, predictions) over all classes, with duplicates, misses and false positives."""
    rng = np.random.default_rng(seed)
    gt, pred = {}, {}
    for s in range(n_samples):
        token = f"sample-{seed}-{s}"
        ego = np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0])
        gt_boxes, pred_boxes = [], []
        for name in CLASSES:
            for _ in range(int(rng.integers(0, max_per_class + 1))):
                box = _gt_box(rng, name, ego)
                gt_boxes.append(box)
                if rng.random() < 0.8:
                    pred_boxes.append(_noisy_copy(rng, box, noise))
                if rng.random() < 0.1:
                    pred_boxes.append(_noisy_copy(rng, box, noise))  # duplicate detection
        pred_boxes += [_false_positive(rng, ego) for _ in range(int(rng.integers(0, 8)))]
        rng.shuffle(pred_boxes)
        gt[token], pred[token] = gt_boxes, pred_boxes
    return gt, pred


# ----------------------------------------------------------------------------------------------------------
# The devkit reference
# ----------------------------------------------------------------------------------------------------------


def _to_devkit(boxes_by_sample: dict, tokens) -> EvalBoxes:
    """EvalBoxes of DetectionBox, ego_translation as the devkit's add_center_dist sets it (box - ego)."""
    eval_boxes = _devkit().EvalBoxes()
    for token in tokens:
        devkit_boxes = []
        for box in boxes_by_sample.get(token, []):
            ego = box.get("ego_translation", (0.0, 0.0, 0.0))
            devkit_boxes.append(
                _devkit().DetectionBox(
                    sample_token=token,
                    translation=tuple(float(v) for v in box["translation"]),
                    size=tuple(float(v) for v in box["size"]),
                    rotation=tuple(float(v) for v in box["rotation"]),
                    velocity=tuple(float(v) for v in box["velocity"]),
                    ego_translation=tuple(
                        float(t) - float(e) for t, e in zip(box["translation"], ego, strict=True)
                    ),
                    num_pts=int(box.get("num_pts", -1)),
                    detection_name=box["detection_name"],
                    detection_score=float(box.get("detection_score", -1.0)),
                    attribute_name=box["attribute_name"],
                )
            )
        eval_boxes.add_boxes(token, devkit_boxes)
    return eval_boxes


def _devkit_filter(eval_boxes: EvalBoxes, class_range: dict) -> EvalBoxes:
    """filter_eval_boxes without the bike-rack step (which needs the NuScenes database)."""
    for token in eval_boxes.sample_tokens:
        boxes = [b for b in eval_boxes[token] if b.ego_dist < class_range[b.detection_name]]
        eval_boxes.boxes[token] = [b for b in boxes if b.num_pts != 0]
    return eval_boxes


def devkit_metrics(gt: dict, pred: dict, cfg: DetectionConfig):
    """The devkit's DetectionEval.evaluate on our dicts (the object is built without a NuScenes instance)."""
    tokens = list(gt)
    evaluator = _devkit().DetectionEval.__new__(_devkit().DetectionEval)
    evaluator.cfg = cfg
    evaluator.verbose = False
    evaluator.gt_boxes = _devkit_filter(_to_devkit(gt, tokens), cfg.class_range)
    evaluator.pred_boxes = _devkit_filter(_to_devkit(pred, tokens), cfg.class_range)
    metrics, _ = evaluator.evaluate()
    return metrics


def _cvpr_config() -> DetectionConfig:
    return _devkit().config_factory("detection_cvpr_2019")


def _differences(ours: dict, metrics) -> dict[str, float]:
    """|ours - devkit| for every summary, per-class AP and per-class TP number; NaN must match NaN."""
    cfg = metrics.cfg
    pairs = {"mAP": (ours["mAP"], metrics.mean_ap), "NDS": (ours["NDS"], metrics.nd_score)}
    for metric, short in TP_METRICS.items():
        pairs[f"m{short}"] = (ours[f"m{short}"], metrics.tp_errors[metric])
    for name in CLASSES:
        mine = ours["per_class"][name]
        pairs[f"{name}/AP"] = (mine["AP"], metrics.mean_dist_aps[name])
        for th in cfg.dist_ths:
            pairs[f"{name}/AP@{th}"] = (mine[f"AP@{float(th)!r}"], metrics.get_label_ap(name, th))
        for metric, short in TP_METRICS.items():
            pairs[f"{name}/{short}"] = (mine[short], metrics.get_label_tp(name, metric))
    out = {}
    for key, (a, b) in pairs.items():
        if math.isnan(a) or math.isnan(b):
            assert math.isnan(a) and math.isnan(b), f"{key}: ours {a}, devkit {b}"
            out[key] = 0.0
        else:
            out[key] = abs(a - b)
    return out


def assert_matches_devkit(gt: dict, pred: dict, cfg: DetectionConfig | None = None, **kwargs) -> dict:
    cfg = cfg or _cvpr_config()
    ours = evaluate(gt, pred, **kwargs)
    diffs = _differences(ours, devkit_metrics(gt, pred, cfg))
    worst = max(diffs, key=diffs.get)
    assert diffs[worst] <= TOL, f"{worst} differs by {diffs[worst]}"
    return ours


# ----------------------------------------------------------------------------------------------------------
# Agreement with the devkit
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5, 6, 7])
def test_random_scenes_match_devkit(seed):
    gt, pred = make_scene(seed)
    ours = assert_matches_devkit(gt, pred)
    aps = [ours["per_class"][name]["AP"] for name in CLASSES]
    assert 0.0 < ours["mAP"] < 1.0 and sum(0.0 < ap < 1.0 for ap in aps) >= 5


@pytest.mark.parametrize("seed", [10, 11])
def test_crowded_scenes_match_devkit(seed):
    """Many boxes per sample and class, loose detections: exercises the greedy matching order."""
    gt, pred = make_scene(seed, n_samples=4, noise=2.5, max_per_class=14)
    assert_matches_devkit(gt, pred)


def test_custom_settings_match_devkit():
    gt, pred = make_scene(20)
    ranges = dict(_cvpr_config().class_range, car=25, pedestrian=20)
    cfg = _devkit().DetectionConfig(ranges, "center_distance", [0.25, 1.0, 3.0], 1.0, 0.2, 0.05, 500, 5)
    kwargs = dict(class_range={"car": 25, "pedestrian": 20}, dist_ths=(0.25, 1.0, 3.0), dist_th_tp=1.0)
    ours = assert_matches_devkit(gt, pred, cfg, min_recall=0.2, min_precision=0.05, **kwargs)
    expected = {"AP", "AP@0.25", "AP@1.0", "AP@3.0", *TP_METRICS.values()}
    assert set(ours["per_class"]["car"]) == expected


def test_class_without_predictions_matches_devkit():
    gt, pred = make_scene(30)
    pred = {t: [b for b in boxes if b["detection_name"] != "bus"] for t, boxes in pred.items()}
    ours = assert_matches_devkit(gt, pred)
    bus = ours["per_class"]["bus"]
    assert bus["AP"] == 0.0 and all(bus[short] == 1.0 for short in TP_METRICS.values())


def test_class_without_ground_truth_matches_devkit():
    gt, pred = make_scene(31)
    gt = {
        t: [b for b in boxes if b["detection_name"] not in ("trailer", "traffic_cone")]
        for t, boxes in gt.items()
    }
    ours = assert_matches_devkit(gt, pred)
    assert ours["per_class"]["trailer"]["AP"] == 0.0 and ours["per_class"]["trailer"]["ATE"] == 1.0
    cone = ours["per_class"]["traffic_cone"]
    assert cone["AP"] == 0.0 and cone["ATE"] == 1.0 and math.isnan(cone["AOE"]) and math.isnan(cone["AAE"])


def test_empty_predictions_match_devkit():
    gt, _ = make_scene(32)
    ours = assert_matches_devkit(gt, {})
    assert ours["mAP"] == 0.0 and ours["NDS"] == 0.0 and ours["mATE"] == 1.0


def test_missing_prediction_samples_match_devkit():
    gt, pred = make_scene(33)
    pred = dict(list(pred.items())[::2])
    assert_matches_devkit(gt, pred)


def test_perfect_predictions():
    gt, _ = make_scene(34, noise=0.0)
    for boxes in gt.values():
        for box in boxes:
            box["num_pts"] = 5
            box["velocity"] = [0.5, -1.0]
            box["attribute_name"] = _VALID_ATTRS[box["detection_name"]][0]
    pred = {
        t: [dict(copy.deepcopy(b), detection_score=0.9 - 0.01 * i) for i, b in enumerate(bs)]
        for t, bs in gt.items()
    }
    ours = assert_matches_devkit(gt, pred)
    for name in CLASSES:
        assert ours["per_class"][name]["AP"] == pytest.approx(1.0, abs=1e-12)
    for short in TP_METRICS.values():
        assert ours[f"m{short}"] == pytest.approx(0.0, abs=1e-12)
    assert ours["NDS"] == pytest.approx(1.0, abs=1e-12)


def test_all_scores_tied_match_devkit():
    gt, pred = make_scene(35)
    for boxes in pred.values():
        for box in boxes:
            box["detection_score"] = 0.5
    assert_matches_devkit(gt, pred)


def test_tie_order_and_equidistant_gt_match_devkit():
    """Equal scores: the later box in the list is matched first; equidistant gts: the first gt is taken."""

    def box(x, y, name="car", **extra):
        return {"translation": [x, y, 0.0], "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0],
                "velocity": [0.0, 0.0], "detection_name": name, "attribute_name": "vehicle.parked", **extra}  # fmt: skip

    gt = {"a": [box(10.0, 0.0), box(10.0, 1.0)], "b": [box(20.0, 0.0), box(20.0, 1.0, size=[1.0, 2.0, 1.0])]}
    pred = {"a": [box(10.3, 0.0, detection_score=0.5), box(10.45, 0.0, detection_score=0.5)],
            "b": [box(20.0, 0.5, detection_score=0.7)]}  # fmt: skip
    ours = assert_matches_devkit(gt, pred)
    # (20, 0.5) took the first of its two equidistant gts, the one of the same size.
    assert ours["per_class"]["car"]["ASE"] == pytest.approx(0.0, abs=1e-12)


def test_all_undefined_errors_count_as_one_like_devkit():
    """A class whose matched gts all lack velocity / attribute gets error 1 (the devkit's cummean rule)."""
    gt, pred = make_scene(36)
    for boxes in gt.values():
        for box in boxes:
            if box["detection_name"] == "pedestrian":
                box["velocity"] = [float("nan")] * 2
                box["attribute_name"] = ""
    ours = assert_matches_devkit(gt, pred)
    assert ours["per_class"]["pedestrian"]["AVE"] == 1.0 and ours["per_class"]["pedestrian"]["AAE"] == 1.0


# ----------------------------------------------------------------------------------------------------------
# Subsets, table, validation
# ----------------------------------------------------------------------------------------------------------


def test_evaluate_subset_filters_both_sides():
    gt, pred = make_scene(40)

    def front(token, box):
        return box["translation"][0] > box["ego_translation"][0]

    subset = evaluate_subset(gt, pred, front)
    assert subset == evaluate(filter_boxes(gt, front), filter_boxes(pred, front))
    assert set(filter_boxes(gt, front)) == set(gt)
    assert subset != evaluate(filter_boxes(gt, front), pred)


def test_format_table_lists_every_class():
    gt, pred = make_scene(41)
    table = format_table(evaluate(gt, pred))
    for name in CLASSES:
        assert name in table
    for label in ("mAP", "NDS", "mATE", "mAAE", "Per-class results"):
        assert label in table


def _mutations():
    def drop(key):
        return lambda b: b.pop(key)

    def set_(key, value):
        return lambda b: b.__setitem__(key, value)

    return [
        ("gt", "translation", drop("translation")),
        ("gt", "size", set_("size", [1.0, 2.0])),
        ("gt", "size", set_("size", [1.0, 0.0, 1.0])),
        ("gt", "rotation", set_("rotation", [1.0, 0.0, 0.0])),
        ("gt", "velocity", drop("velocity")),
        ("gt", "detection_name", set_("detection_name", "dog")),
        ("gt", "attribute_name", set_("attribute_name", "vehicle.flying")),
        ("gt", "num_pts", set_("num_pts", [1, 2])),
        ("pred", "detection_score", drop("detection_score")),
        ("pred", "detection_score", set_("detection_score", float("nan"))),
        ("pred", "translation", set_("translation", [0.0, float("nan"), 0.0])),
        ("pred", "ego_translation", set_("ego_translation", [0.0, 0.0])),
        ("pred", "sample_token", set_("sample_token", "elsewhere")),
    ]


@pytest.mark.parametrize(("side", "key", "mutate"), _mutations())
def test_malformed_boxes_name_token_and_key(side, key, mutate):
    gt, pred = make_scene(50, n_samples=2)
    target = gt if side == "gt" else pred
    token = list(target)[1]
    mutate(target[token][0])
    with pytest.raises(ValueError, match=rf"'{token}'.*'{key}'"):
        evaluate(gt, pred)


def test_bad_samples_and_settings_raise():
    gt, pred = make_scene(51, n_samples=2)
    with pytest.raises(ValueError, match="'ghost'"):
        evaluate(gt, {**pred, "ghost": []})
    token = list(pred)[0]
    with pytest.raises(ValueError, match=rf"'{token}'.*at most 3"):
        evaluate(gt, {token: pred[token] * 10}, max_boxes_per_sample=3)
    with pytest.raises(ValueError, match="dist_th_tp"):
        evaluate(gt, pred, dist_th_tp=3.0)
    with pytest.raises(ValueError, match="class_range"):
        evaluate(gt, pred, class_range={"dog": 10})
