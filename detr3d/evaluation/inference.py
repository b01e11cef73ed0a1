"""A model on a dataset: nuScenes result dicts (`predict`, NMS-free decoding of the last decoder layer) and
their metric (`evaluate_model`), per decoder layer (DETR3D Table 2) and on the camera-overlap subset
(DETR3D Table 4) on request.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from detr3d.boxes import POST_CENTER_RANGE, boxes_to_result_dicts, decode_predictions
from detr3d.datasets.sample import collate, to_device
from detr3d.evaluation.metric import evaluate, evaluate_subset
from detr3d.geometry import lidar_to_global

__all__ = ["cameras_seeing", "evaluate_model", "ground_truth", "predict"]


def _ego_position(meta: Mapping[str, Any], frame: str) -> list[float]:
    """The ego (vehicle) origin in the result frame: what the metric measures class ranges from."""
    if frame == "global":
        return np.asarray(meta["ego2global"], dtype=np.float64)[:3, 3].tolist()
    lidar2ego = np.asarray(meta.get("lidar2ego", np.eye(4)), dtype=np.float64)
    return (-lidar2ego[:3, :3].T @ lidar2ego[:3, 3]).tolist()


def _check_frame(frame: str) -> None:
    if frame not in ("lidar", "global"):
        raise ValueError(f"frame: expected 'lidar' or 'global', got {frame!r}")


def _to_dicts(
    det: Mapping[str, torch.Tensor], meta: Mapping[str, Any], frame: str, ego_translation: bool
) -> list[dict[str, Any]]:
    token = meta["sample_token"]
    transform = lidar_to_global(meta) if frame == "global" else None
    dicts = boxes_to_result_dicts(det["boxes"], det["scores"], det["labels"], transform, sample_token=token)
    if ego_translation:
        ego = _ego_position(meta, frame)
        for d in dicts:
            d["ego_translation"] = ego
    return dicts


def _loader(dataset: Any, batch_size: int, num_workers: int) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=num_workers
    )


@torch.no_grad()
def _infer(
    model: nn.Module,
    dataset: Any,
    batch_size: int,
    max_num: int,
    all_layers: bool,
    num_workers: int,
    progress: bool,
    post_center_range: Sequence[float] | None,
) -> Iterator[tuple[dict[str, Any], list[dict[str, torch.Tensor]], dict[str, Any]]]:
    """Per sample: (meta, decoded detections per layer (last only unless all_layers), sample extras)."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    try:
        for batch in tqdm(_loader(dataset, batch_size, num_workers), disable=not progress, desc="inference"):
            inputs = to_device(batch, device)
            outputs = model(inputs["images"], inputs["lidar2img"], inputs["image_size"])
            chosen = outputs if all_layers else outputs[-1:]
            per_layer = [  # decoded on the model's device, read on the CPU
                [
                    {k: v.cpu() for k, v in det.items()}
                    for det in decode_predictions(
                        o["cls_logits"], o["box_code"], max_num, None, post_center_range
                    )
                ]
                for o in chosen
            ]
            for b, meta in enumerate(batch["meta"]):
                extras = {
                    "gt_boxes": batch["gt_boxes"][b],
                    "gt_labels": batch["gt_labels"][b],
                    "gt_attributes": batch["gt_attributes"][b],
                    "lidar2img": batch["lidar2img"][b],
                    "image_size": batch["image_size"],
                }
                yield meta, [layer[b] for layer in per_layer], extras
    finally:
        model.train(was_training)


def predict(
    model: nn.Module,
    dataset: Any,
    batch_size: int = 1,
    *,
    frame: str = "lidar",
    max_num: int = 300,
    ego_translation: bool | None = None,
    num_workers: int = 0,
    progress: bool = False,
) -> dict[str, list[dict[str, Any]]]:
    """``{sample_token: [result dict]}`` of the last decoder layer (NMS-free decode, top ``max_num``).

    ``frame="lidar"``: boxes in the LIDAR_TOP frame, with ``ego_translation`` (the ego origin in that frame)
    for `detr3d.evaluation.metric.evaluate`; ``frame="global"``: converted with meta ``ego2global @ lidar2ego`` for
    nuScenes submission files (no ``ego_translation`` unless asked: the devkit computes its own).
    """
    _check_frame(frame)
    with_ego = (frame == "lidar") if ego_translation is None else ego_translation
    results = {}
    for meta, dets, _ in _infer(
        model, dataset, batch_size, max_num, False, num_workers, progress, POST_CENTER_RANGE
    ):
        results[meta["sample_token"]] = _to_dicts(dets[-1], meta, frame, with_ego)
    return results


def _gt_dicts(
    boxes: torch.Tensor, labels: torch.Tensor, attributes: torch.Tensor, meta: Mapping[str, Any], frame: str
) -> list[dict[str, Any]]:
    """Ground-truth result dicts of one sample, with num_pts / num_cams_visible when meta has them."""
    token = meta["sample_token"]
    transform = lidar_to_global(meta) if frame == "global" else None
    dicts = boxes_to_result_dicts(
        boxes, torch.zeros(len(boxes)), labels, transform, attributes=attributes, sample_token=token
    )
    ego = _ego_position(meta, frame)
    extra = {key: np.asarray(meta[key]).tolist() for key in ("num_pts", "num_cams_visible") if key in meta}
    for i, d in enumerate(dicts):
        del d["detection_score"]
        d["ego_translation"] = ego
        for key, values in extra.items():
            d[key] = int(values[i])
    return dicts


def ground_truth(dataset: Any, frame: str = "lidar") -> dict[str, list[dict[str, Any]]]:
    """``{sample_token: [result dict]}`` of the dataset's gt boxes, with ``num_pts`` (the metric drops boxes
    with 0), ``num_cams_visible`` when the sample's meta has them, and ``ego_translation`` in ``frame``.

    Iterates the full samples (the pixel counts come from rendering); use the gt that `evaluate_model`
    collects on its inference pass to avoid a second pass.
    """
    _check_frame(frame)
    out = {}
    for i in range(len(dataset)):
        s = dataset[i]
        out[s["meta"]["sample_token"]] = _gt_dicts(
            s["gt_boxes"], s["gt_labels"], s["gt_attributes"], s["meta"], frame
        )
    return out


def cameras_seeing(
    centres: np.ndarray | torch.Tensor,
    lidar2img: np.ndarray | torch.Tensor,
    image_size: Sequence[int],
    eps: float = 1e-5,
) -> np.ndarray:
    """(K,) how many cameras see each lidar-frame centre ``(K, 3)``: depth > eps and the projection inside
    the ``image_size`` (h, w) picture of ``lidar2img`` ``(N, 4, 4)``."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    mats = np.asarray(lidar2img, dtype=np.float64)
    homo = np.concatenate([c, np.ones((len(c), 1))], axis=1)
    proj = np.einsum("nij,kj->nki", mats, homo)  # (N, K, 4)
    depth = proj[..., 2]
    safe = np.where(depth > eps, depth, 1.0)
    u, v = proj[..., 0] / safe, proj[..., 1] / safe
    h, w = image_size
    inside = (depth > eps) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return inside.sum(axis=0)


def evaluate_model(
    model: nn.Module,
    dataset: Any,
    batch_size: int = 1,
    *,
    per_layer: bool = False,
    overlap: bool = False,
    overlap_gt: str = "auto",
    max_num: int = 300,
    num_workers: int = 0,
    progress: bool = False,
    eval_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The nuScenes metric (`detr3d.evaluation.metric.evaluate`, lidar frame) of the last decoder layer on ``dataset``.

    One inference pass; the ground truth comes from the same samples. Extra keys:
    ``per_layer`` (when asked): a list of metric dicts, one per decoder layer (DETR3D Table 2);
    ``overlap`` (when asked): the metric on boxes whose centres at least 2 cameras see (DETR3D Table 4).
    Predictions qualify by projecting their centres with the sample's lidar2img into the unpadded image;
    ground truth by meta ``num_cams_visible >= 2`` (cameras with visible pixels of the box) when
    ``overlap_gt="auto"`` and the meta has it, else (or with ``overlap_gt="centre"``) by the same
    projection. Also ``num_samples``.
    """
    if overlap_gt not in ("auto", "centre"):
        raise ValueError(f"overlap_gt: expected 'auto' or 'centre', got {overlap_gt!r}")
    kwargs = dict(eval_kwargs or {})
    gt: dict[str, list] = {}
    layers: list[dict[str, list]] = []
    for meta, dets, extras in _infer(
        model, dataset, batch_size, max_num, per_layer, num_workers, progress, POST_CENTER_RANGE
    ):
        token = meta["sample_token"]
        gt[token] = _gt_dicts(extras["gt_boxes"], extras["gt_labels"], extras["gt_attributes"], meta, "lidar")
        if not layers:
            layers = [{} for _ in dets]
        for i, det in enumerate(dets):
            layers[i][token] = _to_dicts(det, meta, "lidar", True)
        if overlap:  # centre visibility, vectorised per sample, kept on the dicts for the subset filter
            size = tuple(meta.get("image_size_unpadded", extras["image_size"]))
            for dicts, boxes in ((gt[token], extras["gt_boxes"]), (layers[-1][token], dets[-1]["boxes"])):
                counts = cameras_seeing(np.asarray(boxes)[:, :3], extras["lidar2img"], size)
                for d, count in zip(dicts, counts.tolist(), strict=True):
                    d["num_cams_centre"] = count
    result = evaluate(gt, layers[-1], **kwargs)
    result["num_samples"] = len(gt)
    if per_layer:
        result["per_layer"] = [evaluate(gt, preds, **kwargs) for preds in layers]
    if overlap:

        def gt_keep(token: str, box: Mapping) -> bool:
            if overlap_gt == "auto" and "num_cams_visible" in box:
                return box["num_cams_visible"] >= 2
            return box["num_cams_centre"] >= 2

        def pred_keep(token: str, box: Mapping) -> bool:
            return box["num_cams_centre"] >= 2

        result["overlap"] = evaluate_subset(gt, layers[-1], gt_keep, pred_keep, **kwargs)
    return result
