"""Tests for detr3d.boxes: the code, the NMS-free decoder and result dicts (geometry: tests/test_geometry.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from random_geometry import random_boxes, random_rotation, rigid  # tests/ is on sys.path

from detr3d.boxes import (
    POST_CENTER_RANGE,
    boxes_to_result_dicts,
    decode_code,
    decode_predictions,
    encode_boxes,
    result_dict_to_box,
)
from detr3d.classes import ATTRIBUTES, CLASSES
from detr3d.geometry import quaternion_to_matrix, yaw_to_quaternion

# ------------------------------------------------------------------------------------------- code


def test_encode_layout_matches_original_order():
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5, 7.0, 8.0]])
    code = encode_boxes(box)[0]
    expected = [1.0, 2.0, math.log(4), math.log(5), 3.0, math.log(6), math.sin(0.5), math.cos(0.5), 7.0, 8.0]
    assert torch.allclose(code, torch.tensor(expected))


def test_code_round_trip():
    gen = torch.Generator().manual_seed(0)
    boxes = random_boxes(gen, 50).reshape(5, 10, 9)
    assert torch.allclose(decode_code(encode_boxes(boxes)), boxes, atol=1e-10)


def test_code_shape_errors_name_argument():
    with pytest.raises(ValueError, match="boxes"):
        encode_boxes(torch.zeros(3, 7))
    with pytest.raises(ValueError, match="code"):
        decode_code(torch.zeros(3, 9))


# ---------------------------------------------------------------------------------------- decoder


def _brute_force_decode(logits, code, max_num, score_threshold, rng):
    """Plain loops over every (query, class) pair."""
    q_count, c_count = logits.shape
    entries = []
    for q in range(q_count):
        for c in range(c_count):
            entries.append((1.0 / (1.0 + math.exp(-logits[q, c])), q, c))
    entries.sort(key=lambda e: -e[0])
    out_boxes, out_scores, out_labels = [], [], []
    for score, q, c in entries[:max_num]:
        cx, cy, lw, ll, cz, lh, s, co, vx, vy = code[q]
        box = [cx, cy, cz, math.exp(lw), math.exp(ll), math.exp(lh), math.atan2(s, co), vx, vy]
        if score_threshold is not None and not score > score_threshold:
            continue
        if rng is not None and not all(rng[i] <= box[i] <= rng[i + 3] for i in range(3)):
            continue
        out_boxes.append(box)
        out_scores.append(score)
        out_labels.append(c)
    return np.array(out_boxes).reshape(-1, 9), np.array(out_scores), np.array(out_labels)


@pytest.mark.parametrize(("max_num", "threshold"), [(300, None), (7, None), (40, 0.5), (1000, 0.3)])
def test_decode_predictions_against_brute_force(max_num, threshold):
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 12, 10, generator=gen, dtype=torch.float64)
    code = torch.randn(2, 12, 10, generator=gen, dtype=torch.float64)
    code[..., [0, 1, 4]] *= 50  # push some centres outside the post-centre range
    results = decode_predictions(logits, code, max_num=max_num, score_threshold=threshold)
    assert len(results) == 2
    for b, res in enumerate(results):
        boxes, scores, labels = _brute_force_decode(
            logits[b].numpy(), code[b].numpy(), max_num, threshold, POST_CENTER_RANGE
        )
        assert res["labels"].dtype == torch.int64
        assert res["boxes"].shape == (len(scores), 9)
        np.testing.assert_allclose(res["scores"].numpy(), scores, rtol=1e-12)
        np.testing.assert_array_equal(res["labels"].numpy(), labels)
        np.testing.assert_allclose(res["boxes"].numpy(), boxes, rtol=1e-12, atol=1e-12)
        assert (np.diff(res["scores"].numpy()) <= 0).all()


def test_decode_predictions_range_is_inclusive_and_optional():
    logits = torch.zeros(1, 2, 10)
    code = torch.zeros(1, 2, 10)
    code[0, 0, 0] = 61.2  # exactly on the bound: kept
    code[0, 1, 0] = 61.3  # outside: dropped
    code[..., 7] = 1.0
    res = decode_predictions(logits, code)[0]
    assert len(res["scores"]) == 10
    assert torch.allclose(res["boxes"][:, 0], torch.tensor(61.2))
    assert len(decode_predictions(logits, code, post_center_range=None)[0]["scores"]) == 20


def test_decode_predictions_validates():
    with pytest.raises(ValueError, match="box_code"):
        decode_predictions(torch.zeros(1, 3, 10), torch.zeros(1, 4, 10))
    with pytest.raises(ValueError, match="cls_logits"):
        decode_predictions(torch.zeros(3, 10), torch.zeros(3, 10))
    with pytest.raises(ValueError, match="post_center_range"):
        decode_predictions(torch.zeros(1, 3, 10), torch.zeros(1, 3, 10), post_center_range=(1, 2))


# ------------------------------------------------------------------------------------ result dicts


def test_result_dict_round_trip_general_rotation():
    rng = np.random.default_rng(4)
    boxes = random_boxes(torch.Generator().manual_seed(4), 20).numpy()
    scores = rng.uniform(size=20).astype(np.float32)
    labels = rng.integers(0, 10, size=20)
    lidar2global = rigid(random_rotation(rng), rng.normal(size=3) * 100)
    dicts = boxes_to_result_dicts(boxes, scores, labels, lidar2global, sample_token="tok")
    global2lidar = np.linalg.inv(lidar2global)
    for d, box, score, label in zip(dicts, boxes, scores, labels, strict=True):
        assert set(d) == {
            "sample_token",
            "translation",
            "size",
            "rotation",
            "velocity",
            "detection_name",
            "detection_score",
            "attribute_name",
        }
        assert d["sample_token"] == "tok"
        assert type(d["detection_score"]) is float and d["detection_score"] == pytest.approx(float(score))
        assert d["detection_name"] == CLASSES[label]
        assert abs(np.linalg.norm(d["rotation"]) - 1) < 1e-12
        assert len(d["translation"]) == 3 and len(d["size"]) == 3 and len(d["velocity"]) == 2
        back = result_dict_to_box(d, global2lidar)
        np.testing.assert_allclose(back[:6], box[:6], atol=1e-9)
        assert math.isclose(math.remainder(back[6] - box[6], 2 * math.pi), 0, abs_tol=1e-9)


def test_result_dict_velocity_round_trip_upright_frame():
    """nuScenes keeps only (vx, vy) of the rotated velocity, so velocity round-trips for z-preserving frames."""
    rng = np.random.default_rng(5)
    boxes = random_boxes(torch.Generator().manual_seed(5), 10).numpy()
    rot = quaternion_to_matrix(yaw_to_quaternion(1.3))
    lidar2global = rigid(rot, np.array([300.0, 1200.0, 1.5]))
    dicts = boxes_to_result_dicts(boxes, np.ones(10), rng.integers(0, 10, 10), lidar2global)
    for d, box in zip(dicts, boxes, strict=True):
        # the global yaw is the lidar yaw plus the frame's
        q_yaw = quaternion_to_matrix(d["rotation"])
        assert math.isclose(
            math.remainder(math.atan2(q_yaw[1, 0], q_yaw[0, 0]) - box[6] - 1.3, 2 * math.pi), 0, abs_tol=1e-9
        )
        np.testing.assert_allclose(d["velocity"], rot[:2, :2] @ box[7:9], atol=1e-12)
        np.testing.assert_allclose(result_dict_to_box(d, np.linalg.inv(lidar2global)), box, atol=1e-9)


def test_result_dicts_identity_and_attributes():
    boxes = np.zeros((3, 9))
    boxes[:, 3:6] = 1.0
    boxes[:, 6] = [0.0, math.pi / 2, -1.0]
    boxes[0, 7] = 5.0  # a moving car
    labels = np.array([0, 7, 8])
    dicts = boxes_to_result_dicts(torch.tensor(boxes), torch.tensor([0.9, 0.8, 0.7]), torch.tensor(labels))
    assert [d["attribute_name"] for d in dicts] == ["vehicle.moving", "pedestrian.standing", ""]
    np.testing.assert_allclose(dicts[1]["rotation"], [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    assert "sample_token" not in dicts[0]
    given = boxes_to_result_dicts(
        boxes, np.ones(3), labels, attributes=[6, "pedestrian.sitting_lying_down", -1]
    )
    assert [d["attribute_name"] for d in given] == [ATTRIBUTES[6], "pedestrian.sitting_lying_down", ""]


def test_result_dict_missing_velocity_is_nan():
    d = {"translation": [1, 2, 3], "size": [1, 2, 3], "rotation": [1, 0, 0, 0]}
    box = result_dict_to_box(d)
    np.testing.assert_allclose(box[:7], [1, 2, 3, 1, 2, 3, 0])
    assert np.isnan(box[7:]).all()


def test_result_dicts_validate():
    boxes, ones = np.ones((2, 9)), np.ones(2)
    with pytest.raises(ValueError, match="labels"):
        boxes_to_result_dicts(boxes, ones, np.array([0, 10]))
    with pytest.raises(ValueError, match="lidar2global"):
        boxes_to_result_dicts(boxes, ones, np.zeros(2, int), lidar2global=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match="attributes"):
        boxes_to_result_dicts(boxes, ones, np.zeros(2, int), attributes=["vehicle.flying", -1])
    with pytest.raises(ValueError, match="boxes"):
        boxes_to_result_dicts(np.ones((2, 7)), ones, np.zeros(2, int))
    with pytest.raises(ValueError, match="rotation"):
        result_dict_to_box({"translation": [0, 0, 0], "size": [1, 1, 1]})
