"""The nuScenes detection metric (mAP, TP errors, NDS), re-implemented in vectorised numpy.

The numbers agree with nuscenes-devkit 1.2.0 (``detection_cvpr_2019`` config) to floating-point rounding,
without needing a ``NuScenes`` object, so the metric runs on synthetic data, in training loops and in tests.

Inputs are ``{sample_token: [box, ...]}`` dicts of nuScenes result-format boxes:

- ``translation`` (x, y, z), ``size`` (w, l, h) > 0, ``rotation`` quaternion (w, x, y, z),
  ``velocity`` (vx, vy) (NaN allowed), ``detection_name`` (one of ``CLASSES``),
  ``attribute_name`` (one of ``ATTRIBUTES`` or ``""``), ``detection_score`` (predictions only);
- optional ``ego_translation`` (x, y, z): the ego position class ranges are measured from (default the
  origin, i.e. boxes already in the ego/lidar frame). NOTE: the devkit's ``DetectionBox.ego_translation``
  is the *box minus ego* offset; here it is the ego position itself. For numbers identical to the official
  evaluation pass global-frame boxes with ``ego_translation`` = the LIDAR_TOP ego pose translation;
- optional ``num_pts`` (ground truth only): boxes with 0 lidar+radar points are dropped, missing = keep;
- optional ``sample_token``: if present it must equal the dict key.

Differences from ``DetectionEval``: the devkit also drops bicycles/motorcycles that lie inside a
``static_object.bicycle_rack`` annotation; that needs the map database, so it is NOT done here (callers with
the annotations can pre-filter, see ``filter_boxes``). The devkit requires the prediction and ground-truth
sample sets to be equal; here prediction tokens must be ground-truth tokens, and a ground-truth token
missing from the predictions counts as a sample with no predictions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import NoReturn

import numpy as np

from detr3d.classes import ATTRIBUTES, CLASSES

#: detection_cvpr_2019 evaluation ranges in metres (xy distance from the ego position).
DEFAULT_CLASS_RANGE: dict[str, float] = {
    "car": 50.0,
    "truck": 50.0,
    "bus": 50.0,
    "trailer": 50.0,
    "construction_vehicle": 50.0,
    "pedestrian": 40.0,
    "motorcycle": 40.0,
    "bicycle": 40.0,
    "traffic_cone": 30.0,
    "barrier": 30.0,
}

#: The devkit's TP metric names and the short names used in the result dict.
TP_METRICS: dict[str, str] = {
    "trans_err": "ATE",
    "scale_err": "ASE",
    "orient_err": "AOE",
    "vel_err": "AVE",
    "attr_err": "AAE",
}

#: TP metrics the devkit does not define for a class (reported as NaN, ignored in the class mean).
UNDEFINED_TP: dict[str, tuple[str, ...]] = {
    "traffic_cone": ("orient_err", "vel_err", "attr_err"),
    "barrier": ("vel_err", "attr_err"),
}

MEAN_AP_WEIGHT = 5
N_RECALL = 101  # recall sampling points 0, 0.01, ..., 1

_CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}
_ATTRIBUTE_INDEX = {"": -1, **{name: i for i, name in enumerate(ATTRIBUTES)}}

BoxesBySample = Mapping[str, Sequence[Mapping]]


# ----------------------------------------------------------------------------------------------------------
# Parsing and validation: dicts -> flat columns
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _BoxTable:
    """Flat columns of K boxes, rows grouped by sample in input order (the order breaks score ties)."""

    sample: np.ndarray  # (K,) int, index of the sample token
    label: np.ndarray  # (K,) int, index into CLASSES
    xy: np.ndarray  # (K, 2) box centre
    size: np.ndarray  # (K, 3) w, l, h
    yaw: np.ndarray  # (K,) radians
    velocity: np.ndarray  # (K, 2), may hold NaN
    attribute: np.ndarray  # (K,) int, index into ATTRIBUTES, -1 = none
    score: np.ndarray  # (K,) detection score (0 for ground truth)
    ego_dist: np.ndarray  # (K,) xy distance from the ego position
    num_pts: np.ndarray  # (K,) int, -1 = unknown

    def select(self, keep: np.ndarray) -> _BoxTable:
        """The rows where ``keep`` (bool (K,)) is true, order preserved."""
        return _BoxTable(**{name: value[keep] for name, value in self.__dict__.items()})


@dataclass(frozen=True)
class _Records:
    """The boxes of one argument, flattened in input order, with their origin for error messages."""

    kind: str  # "ground truth" or "prediction"
    boxes: list  # (K,) the box dicts
    sample: np.ndarray  # (K,) int, sample id (index of the token among the ground-truth tokens)
    position: np.ndarray  # (K,) int, index of the box within its sample's list
    tokens: list[str]  # sample id -> token

    def where(self, j: int) -> str:
        """Where box ``j`` came from, for error messages."""
        return f"{self.kind} sample {self.tokens[self.sample[j]]!r}, box {self.position[j]}"

    def fail(self, j: int, key: str, problem: str) -> NoReturn:
        """Raise ValueError naming the sample token, the box and the key of box ``j``."""
        raise ValueError(f"{self.where(j)}: key {key!r} {problem}")

    def require(self, ok: np.ndarray, key: str, problem: str) -> None:
        """Raise for the first box where ``ok`` (bool (K,)) is false."""
        if not ok.all():
            self.fail(int(np.flatnonzero(~ok)[0]), key, problem)


def _collect(
    boxes_by_sample: BoxesBySample, token_ids: dict[str, int], kind: str, max_boxes: int | None
) -> _Records:
    """Flatten ``{token: [box]}``; checks the tokens, the per-sample box limit and any box ``sample_token``."""
    if not isinstance(boxes_by_sample, Mapping):
        raise ValueError(f"{kind}: expected a dict {{sample_token: [box, ...]}}, got {type(boxes_by_sample)}")
    boxes: list = []
    sample: list[int] = []
    position: list[int] = []
    for token, sample_boxes in boxes_by_sample.items():
        if token not in token_ids:
            raise ValueError(f"{kind} sample {token!r}: not a ground-truth sample token")
        if isinstance(sample_boxes, Mapping) or not isinstance(sample_boxes, Sequence):
            raise ValueError(f"{kind} sample {token!r}: expected a list of boxes, got {type(sample_boxes)}")
        if max_boxes is not None and len(sample_boxes) > max_boxes:
            raise ValueError(
                f"{kind} sample {token!r}: {len(sample_boxes)} boxes, at most {max_boxes} allowed"
            )
        boxes.extend(sample_boxes)
        sample.extend([token_ids[token]] * len(sample_boxes))
        position.extend(range(len(sample_boxes)))
    records = _Records(kind, boxes, np.asarray(sample, dtype=np.int64), np.asarray(position), list(token_ids))
    for j, box in enumerate(boxes):
        if not isinstance(box, dict) and not isinstance(box, Mapping):
            raise ValueError(f"{records.where(j)}: expected a dict, got {type(box).__name__}")
        if "sample_token" in box and box["sample_token"] != records.tokens[records.sample[j]]:
            records.fail(
                j, "sample_token", f"is {box['sample_token']!r}, but the box is listed under another"
            )
    return records


def _vector_problem(box: Mapping, key: str, width: int | None, default: object) -> str | None:
    """Why ``box[key]`` is not a length-``width`` real vector (a number if width is None), or None if it is."""
    if key not in box and default is None:
        return "is missing"
    try:
        value = np.asarray(box.get(key, default), dtype=float)
    except (TypeError, ValueError):
        return "is not numeric"
    if width is None and value.shape != ():
        return f"must be a single number, got shape {value.shape}"
    if width is not None and value.shape != (width,):
        return f"must have {width} numbers, got shape {value.shape}"
    return None


def _column(records: _Records, key: str, width: int | None, default: object = None) -> np.ndarray:
    """(K, width) float array of ``box[key]`` ((K,) if width is None; ``default`` when missing, if given).

    Fast path: one ``np.array`` call; only on failure scan the boxes to name the first bad one.
    """
    boxes = records.boxes
    shape = (len(boxes),) if width is None else (len(boxes), width)
    if not boxes:
        return np.zeros(shape)
    try:
        if default is None:
            values = np.array([box[key] for box in boxes], dtype=float)
        else:
            values = np.array([box.get(key, default) for box in boxes], dtype=float)
    except (KeyError, TypeError, ValueError):
        values = None
    if values is None or values.shape != shape:
        for j, box in enumerate(boxes):
            problem = _vector_problem(box, key, width, default)
            if problem:
                records.fail(j, key, problem)
        raise ValueError(f"{records.kind}: key {key!r} has inconsistent values")  # pragma: no cover
    return values


def _lookup(records: _Records, key: str, table: dict[str, int]) -> np.ndarray:
    """(K,) int array of ``table[box[key]]``; ValueError for a missing key or a name outside ``table``."""
    try:
        return np.array([table[box[key]] for box in records.boxes], dtype=np.int64)
    except (KeyError, TypeError):
        pass
    for j, box in enumerate(records.boxes):
        if key not in box:
            records.fail(j, key, "is missing")
        name = box[key]
        if not isinstance(name, str) or name not in table:
            records.fail(j, key, f"has unknown value {name!r}; expected one of {sorted(table)}")
    raise ValueError(f"{records.kind}: key {key!r} has unusable values")  # pragma: no cover


def _yaw(quaternion: np.ndarray) -> np.ndarray:
    """Yaw about +z of (K, 4) quaternions (w, x, y, z): the heading of the rotated +x axis, scale-free."""
    w, x, y, z = quaternion.T
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def _parse(
    boxes_by_sample: BoxesBySample, token_ids: dict[str, int], *, kind: str, max_boxes: int | None = None
) -> _BoxTable:
    """Validate a ``{token: [box]}`` dict and turn it into columns. ``kind`` is "ground truth"/"prediction"."""
    records = _collect(boxes_by_sample, token_ids, kind, max_boxes)
    translation = _column(records, "translation", 3)
    size = _column(records, "size", 3)
    rotation = _column(records, "rotation", 4)
    velocity = _column(records, "velocity", 2)
    ego = _column(records, "ego_translation", 3, default=(0.0, 0.0, 0.0))
    for key, values in (("translation", translation), ("rotation", rotation), ("ego_translation", ego)):
        records.require(np.isfinite(values).all(axis=1), key, "must be finite")
    records.require((size > 0).all(axis=1) & np.isfinite(size).all(axis=1), "size", "must be finite and > 0")
    label = _lookup(records, "detection_name", _CLASS_INDEX)
    attribute = _lookup(records, "attribute_name", _ATTRIBUTE_INDEX)
    if kind == "prediction":
        score = _column(records, "detection_score", None)
        records.require(np.isfinite(score), "detection_score", "must be finite")
        num_pts = np.full(len(score), -1, dtype=np.int64)
    else:
        score = np.zeros(len(records.boxes))
        num_pts = _column(records, "num_pts", None, default=-1)
        records.require(np.isfinite(num_pts), "num_pts", "must be a finite integer")
        num_pts = num_pts.astype(np.int64)
    offset = translation[:, :2] - ego[:, :2]
    return _BoxTable(
        sample=records.sample,
        label=label,
        xy=translation[:, :2],
        size=size,
        yaw=_yaw(rotation),
        velocity=velocity,
        attribute=attribute,
        score=score,
        ego_dist=np.sqrt((offset**2).sum(axis=1)),
        num_pts=num_pts,
    )


def _in_range(boxes: _BoxTable, class_range: np.ndarray) -> _BoxTable:
    """The devkit's distance and point filter: ego_dist < range of the class, and num_pts != 0."""
    return boxes.select((boxes.ego_dist < class_range[boxes.label]) & (boxes.num_pts != 0))


# ----------------------------------------------------------------------------------------------------------
# Matching and curves
# ----------------------------------------------------------------------------------------------------------


def _rank_in_group(group: np.ndarray) -> np.ndarray:
    """(P,) position of each element among the elements of its group, in array order."""
    order = np.argsort(group, kind="stable")
    sorted_group = group[order]
    rank = np.empty(len(group), dtype=np.int64)
    rank[order] = np.arange(len(group)) - np.searchsorted(sorted_group, sorted_group, side="left")
    return rank


def _greedy_match(
    pred_sample: np.ndarray,
    pred_xy: np.ndarray,
    gt_sample: np.ndarray,
    gt_xy: np.ndarray,
    dist_th: float,
    n_samples: int,
) -> np.ndarray:
    """Devkit matching: in score order each prediction takes the nearest untaken gt of its sample (first on
    ties) if the centre distance is < ``dist_th``.

    Predictions (P,) must be in score order, ground truth (G,) grouped by sample. Samples never interact, so
    step k handles the k-th prediction of every sample at once. Returns (P,) gt row or -1 (false positive).
    """
    match = np.full(len(pred_sample), -1, dtype=np.int64)
    gt_count = np.bincount(gt_sample, minlength=n_samples)
    gt_start = np.cumsum(gt_count) - gt_count
    taken = np.zeros(len(gt_sample), dtype=bool)
    candidates = np.flatnonzero(gt_count[pred_sample] > 0)
    if len(candidates) == 0:
        return match
    rank = _rank_in_group(pred_sample[candidates])
    by_rank = np.argsort(rank, kind="stable")
    steps = np.split(candidates[by_rank], np.flatnonzero(np.diff(rank[by_rank])) + 1)
    for active in steps:
        counts = gt_count[pred_sample[active]]
        offsets = np.cumsum(counts) - counts
        segment = np.repeat(np.arange(len(active)), counts)
        gt_row = gt_start[pred_sample[active]][segment] + np.arange(counts.sum()) - offsets[segment]
        dist = np.sqrt(((pred_xy[active][segment] - gt_xy[gt_row]) ** 2).sum(axis=1))
        dist[taken[gt_row]] = np.inf
        seg_min = np.minimum.reduceat(dist, offsets)
        at_min = np.flatnonzero(dist == seg_min[segment])
        first = at_min[np.r_[True, segment[at_min[1:]] != segment[at_min[:-1]]]]
        hit = seg_min < dist_th
        chosen = gt_row[first[hit]]
        taken[chosen] = True
        match[active[hit]] = chosen
    return match


@dataclass(frozen=True)
class _Curves:
    """The devkit's DetectionMetricData: everything sampled at the 101 recall points."""

    precision: np.ndarray  # (101,)
    confidence: np.ndarray  # (101,) descending; 0 beyond the maximum recall reached
    errors: dict[str, np.ndarray]  # TP metric name -> (101,) cumulative-mean error

    @classmethod
    def no_predictions(cls) -> _Curves:
        return cls(np.zeros(N_RECALL), np.zeros(N_RECALL), {name: np.ones(N_RECALL) for name in TP_METRICS})

    @property
    def max_recall_index(self) -> int:
        """Index of the last recall point with non-zero confidence (0 if none)."""
        nonzero = np.flatnonzero(self.confidence)
        return int(nonzero[-1]) if len(nonzero) else 0


def _cummean(x: np.ndarray) -> np.ndarray:
    """NaN-ignoring running mean; all ones if every value is NaN (an undefined error counts as 1)."""
    valid = ~np.isnan(x)
    if not valid.any():
        return np.ones(len(x))
    total = np.nancumsum(x)
    count = np.cumsum(valid)
    return np.divide(total, count, out=np.zeros_like(total), where=count != 0)


def _angle_diff(a: np.ndarray, b: np.ndarray, period: float) -> np.ndarray:
    """Smallest signed angle from b to a for angles defined modulo ``period``, in (-pi, pi]."""
    diff = np.mod(a - b + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def _match_errors(gt: _BoxTable, pred: _BoxTable, class_name: str) -> dict[str, np.ndarray]:
    """Per-pair TP errors for row-aligned matched pairs (gt[i], pred[i])."""
    small = np.minimum(gt.size, pred.size).prod(axis=1)
    union = gt.size.prod(axis=1) + pred.size.prod(axis=1) - small
    period = np.pi if class_name == "barrier" else 2 * np.pi
    attr_err = np.where(gt.attribute < 0, np.nan, (gt.attribute != pred.attribute).astype(float))
    return {
        "trans_err": np.sqrt(((pred.xy - gt.xy) ** 2).sum(axis=1)),
        "scale_err": 1 - small / union,
        "orient_err": np.abs(_angle_diff(gt.yaw, pred.yaw, period)),
        "vel_err": np.sqrt(((pred.velocity - gt.velocity) ** 2).sum(axis=1)),
        "attr_err": attr_err,
    }


def _accumulate(gt: _BoxTable, pred: _BoxTable, label: int, dist_th: float, n_samples: int) -> _Curves:
    """The devkit's ``accumulate`` for one class and matching threshold."""
    gt_rows = np.flatnonzero(gt.label == label)
    if len(gt_rows) == 0:
        return _Curves.no_predictions()
    gt_rows = gt_rows[np.argsort(gt.sample[gt_rows], kind="stable")]
    pred_rows = np.flatnonzero(pred.label == label)
    # Descending (score, position): the devkit reverses an ascending sort of (score, index) pairs.
    pred_rows = pred_rows[np.lexsort((np.arange(len(pred_rows)), pred.score[pred_rows]))[::-1]]
    match = _greedy_match(
        pred.sample[pred_rows], pred.xy[pred_rows], gt.sample[gt_rows], gt.xy[gt_rows], dist_th, n_samples
    )
    is_tp = match >= 0
    if not is_tp.any():
        return _Curves.no_predictions()

    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    score = pred.score[pred_rows]
    recall = tp / float(len(gt_rows))
    grid = np.linspace(0, 1, N_RECALL)
    precision = np.interp(grid, recall, tp / (fp + tp), right=0)
    confidence = np.interp(grid, recall, score, right=0)

    pairs = _match_errors(gt.select(gt_rows[match[is_tp]]), pred.select(pred_rows[is_tp]), CLASSES[label])
    match_score = score[is_tp][::-1]
    errors = {
        name: np.interp(confidence[::-1], match_score, _cummean(err)[::-1])[::-1]
        for name, err in pairs.items()
    }
    return _Curves(precision, confidence, errors)


# ----------------------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------------------


def _average_precision(curves: _Curves, min_recall: float, min_precision: float) -> float:
    """The devkit's ``calc_ap``: mean precision above min_recall, floored at min_precision and rescaled."""
    precision = curves.precision[round(100 * min_recall) + 1 :] - min_precision
    precision[precision < 0] = 0
    return float(np.mean(precision)) / (1.0 - min_precision)


def _tp_error(curves: _Curves, metric: str, min_recall: float) -> float:
    """The devkit's ``calc_tp``: mean error from just above min_recall to the maximum recall reached (1 if none)."""
    first = round(100 * min_recall) + 1
    last = curves.max_recall_index
    if last < first:
        return 1.0
    return float(np.mean(curves.errors[metric][first : last + 1]))


def _nanmean(values: Sequence[float]) -> float:
    """Mean ignoring NaN (the devkit's ``np.nanmean``), NaN if nothing is left, without a warning."""
    array = np.asarray(values, dtype=float)
    array = array[~np.isnan(array)]
    return float(np.mean(array)) if len(array) else math.nan


def _resolve_ranges(class_range: Mapping[str, float] | None) -> np.ndarray:
    """(10,) ranges in CLASSES order: the defaults, overridden by ``class_range`` entries."""
    ranges = dict(DEFAULT_CLASS_RANGE)
    for name, value in (class_range or {}).items():
        if name not in ranges:
            raise ValueError(f"class_range: unknown class {name!r}; expected one of {CLASSES}")
        ranges[name] = float(value)
    return np.array([ranges[name] for name in CLASSES])


def _check_settings(
    dist_ths: Sequence[float], dist_th_tp: float, min_recall: float, min_precision: float
) -> None:
    if len(dist_ths) == 0:
        raise ValueError("dist_ths: need at least one matching threshold")
    if dist_th_tp not in dist_ths:
        raise ValueError(f"dist_th_tp: {dist_th_tp} must be one of dist_ths {tuple(dist_ths)}")
    if not 0 <= min_recall <= 1:
        raise ValueError(f"min_recall: must be in [0, 1], got {min_recall}")
    if not 0 <= min_precision < 1:
        raise ValueError(f"min_precision: must be in [0, 1), got {min_precision}")


def _class_metrics(
    gt: _BoxTable,
    pred: _BoxTable,
    label: int,
    n_samples: int,
    dist_ths: Sequence[float],
    dist_th_tp: float,
    min_recall: float,
    min_precision: float,
) -> dict[str, float]:
    """AP per threshold, their mean, and the TP errors at ``dist_th_tp`` for one class."""
    name = CLASSES[label]
    result: dict[str, float] = {}
    aps = []
    tp_curves = None
    for dist_th in dist_ths:
        curves = _accumulate(gt, pred, label, float(dist_th), n_samples)
        aps.append(_average_precision(curves, min_recall, min_precision))
        result[f"AP@{float(dist_th)!r}"] = aps[-1]
        if dist_th == dist_th_tp:
            tp_curves = curves
    result = {"AP": float(np.mean(aps)), **result}
    for metric, short in TP_METRICS.items():
        undefined = metric in UNDEFINED_TP.get(name, ())
        result[short] = math.nan if undefined else _tp_error(tp_curves, metric, min_recall)
    return result


def evaluate(
    ground_truth: BoxesBySample,
    predictions: BoxesBySample,
    *,
    class_range: Mapping[str, float] | None = None,
    dist_ths: Sequence[float] = (0.5, 1.0, 2.0, 4.0),
    dist_th_tp: float = 2.0,
    min_recall: float = 0.1,
    min_precision: float = 0.1,
    max_boxes_per_sample: int = 500,
) -> dict:
    """The nuScenes detection metric of ``predictions`` against ``ground_truth`` (both ``{token: [box]}``).

    Boxes outside their class range (and gt with ``num_pts == 0``) are dropped first, as the devkit does;
    bike-rack filtering is not done (see the module docstring). ``class_range`` overrides the default range
    of the classes it names. Returns ``mAP``, ``NDS``, ``mATE``, ``mASE``, ``mAOE``, ``mAVE``, ``mAAE`` and
    ``per_class`` = ``{class: {"AP", "AP@0.5", ..., "ATE", "ASE", "AOE", "AVE", "AAE"}}``. A class without gt
    or without matches gets AP 0 and TP errors 1; undefined errors (cone orientation, ...) are NaN.
    Raises ValueError for malformed boxes, naming the sample token and the key.
    """
    _check_settings(dist_ths, dist_th_tp, min_recall, min_precision)
    ranges = _resolve_ranges(class_range)
    if not isinstance(ground_truth, Mapping):
        raise ValueError(
            f"ground truth: expected a dict {{sample_token: [box, ...]}}, got {type(ground_truth)}"
        )
    token_ids = {token: i for i, token in enumerate(ground_truth)}
    gt = _in_range(_parse(ground_truth, token_ids, kind="ground truth"), ranges)
    pred = _in_range(
        _parse(predictions, token_ids, kind="prediction", max_boxes=max_boxes_per_sample), ranges
    )

    per_class = {
        name: _class_metrics(gt, pred, label, len(token_ids), dist_ths, dist_th_tp, min_recall, min_precision)
        for label, name in enumerate(CLASSES)
    }
    mean_ap = float(np.mean([per_class[name]["AP"] for name in CLASSES]))
    mean_tp = {
        f"m{short}": _nanmean([per_class[name][short] for name in CLASSES]) for short in TP_METRICS.values()
    }
    # A TP error becomes a score 1 - error, clipped at 0 (max(0.0, nan) is 0.0, as in the devkit).
    tp_scores = [max(0.0, 1.0 - error) for error in mean_tp.values()]
    nds = (MEAN_AP_WEIGHT * mean_ap + float(np.sum(tp_scores))) / (MEAN_AP_WEIGHT + len(TP_METRICS))
    return {"mAP": mean_ap, "NDS": float(nds), **mean_tp, "per_class": per_class}


# ----------------------------------------------------------------------------------------------------------
# Subsets and reporting
# ----------------------------------------------------------------------------------------------------------


def filter_boxes(boxes_by_sample: BoxesBySample, keep: Callable[[str, Mapping], bool]) -> dict[str, list]:
    """A copy of ``{token: [box]}`` with only the boxes where ``keep(token, box)`` is true; every token stays.

    The token is passed because useful criteria depend on the sample (e.g. "seen by >= 2 cameras" needs that
    sample's calibration). Use it to pre-filter either argument of ``evaluate``.
    """
    return {token: [box for box in boxes if keep(token, box)] for token, boxes in boxes_by_sample.items()}


def evaluate_subset(
    ground_truth: BoxesBySample,
    predictions: BoxesBySample,
    gt_keep: Callable[[str, Mapping], bool],
    pred_keep: Callable[[str, Mapping], bool] | None = None,
    **kwargs,
) -> dict:
    """``evaluate`` restricted to a subset of boxes, e.g. those seen by >= 2 cameras (DETR3D Table 4).

    Ground truth is kept where ``gt_keep(token, box)``; predictions where ``pred_keep(token, box)``
    (default: the same criterion, evaluated on the prediction's centre), so that predictions of excluded
    objects are not counted as false positives. ``kwargs`` go to ``evaluate``.
    """
    pred_keep = gt_keep if pred_keep is None else pred_keep
    return evaluate(filter_boxes(ground_truth, gt_keep), filter_boxes(predictions, pred_keep), **kwargs)


def format_table(result: Mapping) -> str:
    """The summary and per-class table of an ``evaluate`` result, laid out like the devkit's printout."""
    lines = [f"mAP: {result['mAP']:.4f}"]
    lines += [f"m{short}: {result['m' + short]:.4f}" for short in TP_METRICS.values()]
    lines += [f"NDS: {result['NDS']:.4f}", "", "Per-class results:"]
    columns = ["AP", *TP_METRICS.values()]
    lines.append("\t".join([f"{'Object Class':<20}", *(f"{c:<6}" for c in columns)]))
    for name, metrics in result["per_class"].items():
        lines.append("\t".join([f"{name:<20}", *(f"{metrics[c]:<6.3f}" for c in columns)]))
    return "\n".join(lines)
