"""Pictures of one sample: the bird's-eye view per decoder layer and the six cameras with projected boxes.

- `project_corners`: box corners -> pixels of every camera (a pure function, the projection math).
- `run_sample`: one forward pass of a model on one dataset sample -> a plain "view" dict (raw images,
  matrices, ground truth, the decoded boxes of every decoder layer, the reference points each layer sampled
  at and the learned query priors, in metres).
- `plot_bev`: DETR3D Figure 3 -- the query priors, then predicted and ground-truth boxes (with heading) after
  each decoder layer, in the LIDAR_TOP frame (x right, y forward).
- `plot_cameras`: DETR3D Figure 4 -- the six images with the projected 3D boxes of one layer and the ground
  truth.
- `visualize`: both PNGs of one sample.

Predictions are drawn solid, ground truth dashed, both in the class colour (`CLASS_COLOURS`); the front face
(the heading side) of a box is marked (BEV: a line from the centre to the front; images: the front face's
diagonals). matplotlib (the ``viz`` extra) is imported lazily and only through its Agg canvas, so nothing
here changes the process-wide pyplot backend.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from detr3d.boxes import BOX_DIM, POST_CENTER_RANGE, decode_predictions, range_to_metres
from detr3d.classes import CLASSES
from detr3d.geometry import box_corners

__all__ = [
    "CAMERA_LAYOUT",
    "CLASS_COLOURS",
    "plot_bev",
    "plot_cameras",
    "project_corners",
    "run_sample",
    "visualize",
]

#: One colour per class (matplotlib's tab10), indexed like `detr3d.classes.CLASSES`.
CLASS_COLOURS: tuple[str, ...] = (
    "#1f77b4",  # car
    "#ff7f0e",  # truck
    "#8c564b",  # trailer
    "#d62728",  # bus
    "#bcbd22",  # construction_vehicle
    "#2ca02c",  # bicycle
    "#9467bd",  # motorcycle
    "#e377c2",  # pedestrian
    "#ff9896",  # traffic_cone
    "#7f7f7f",  # barrier
)

#: The 2 x 3 picture grid of `plot_cameras` (the nuScenes / DETR3D Figure 4 arrangement).
CAMERA_LAYOUT: tuple[tuple[str, ...], ...] = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)

#: Box edges as corner index pairs (the `detr3d.geometry.box_corners` order: 0-3 front face, 4-7 back face).
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
_FRONT_DIAGONALS = ((0, 2), (1, 3))
_NEAR = 0.1  # metres: edges are clipped at this camera depth before the perspective division
_EPS = 1e-5


def _matplotlib() -> tuple[Any, Any]:
    """(Figure, FigureCanvasAgg), or an ImportError that says how to get matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(
            "detr3d visualize needs matplotlib: pip install 'detr3d[viz]' (or pip install matplotlib)"
        ) from err
    return Figure, FigureCanvasAgg


# ------------------------------------------------------------------------------------------- projection


def _as_float64(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from err


def _homogeneous_corners(boxes: Any, lidar2img: Any) -> np.ndarray:
    """(N, K, 8, 4) ``lidar2img @ (corner, 1)``: (u z, v z, z, 1) per camera, box and corner."""
    b = _as_float64(boxes, "boxes")
    if b.ndim != 2 or b.shape[1] != BOX_DIM:
        raise ValueError(f"boxes: expected (K, {BOX_DIM}), got shape {b.shape}")
    mats = _as_float64(lidar2img, "lidar2img")
    if mats.ndim != 3 or mats.shape[1:] != (4, 4):
        raise ValueError(f"lidar2img: expected (N, 4, 4), got shape {mats.shape}")
    corners = box_corners(b)  # (K, 8, 3)
    homo = np.concatenate([corners, np.ones((*corners.shape[:2], 1))], axis=-1)
    return np.einsum("nij,kcj->nkci", mats, homo)


def project_corners(boxes: Any, lidar2img: Any, image_size: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Project the 8 corners of LIDAR_TOP boxes ``(K, 9)`` into N cameras.

    ``lidar2img`` (N, 4, 4) maps homogeneous LIDAR_TOP points to (u z, v z, z, 1) in the pixel frame of an
    ``image_size`` (H, W) picture (continuous coordinates: pixel i spans [i, i + 1)). Returns ``pixels``
    (N, K, 8, 2) float64 (u, v) and ``in_front`` (N, K, 8) bool: camera depth z > 1e-5. Pixels of corners
    behind a camera are the formal division (meaningless; mask them) and are not clipped to the picture:
    whether a corner lies inside the H x W picture is ``(0 <= u < W) & (0 <= v < H)`` on top of the mask.
    """
    if len(image_size) != 2 or not all(int(s) > 0 for s in image_size):
        raise ValueError(f"image_size: expected positive (H, W), got {image_size!r}")
    proj = _homogeneous_corners(boxes, lidar2img)
    depth = proj[..., 2]
    in_front = depth > _EPS
    safe = np.where(in_front, depth, 1.0)
    pixels = proj[..., :2] / safe[..., None]
    return pixels, in_front


def _clipped_segments(proj: np.ndarray, pairs: Sequence[tuple[int, int]]) -> list[np.ndarray]:
    """Pixel segments ``(2, 2)`` of one camera and box: corner pairs of ``proj`` (8, 4) clipped at depth
    ``_NEAR`` (homogeneous projections are linear in the point, so the clip interpolates them exactly)."""
    out = []
    for a, b in pairs:
        pa, pb = proj[a], proj[b]
        za, zb = pa[2], pb[2]
        if za < _NEAR and zb < _NEAR:
            continue
        if za < _NEAR:
            pa = pa + (pb - pa) * ((_NEAR - za) / (zb - za))
        elif zb < _NEAR:
            pb = pb + (pa - pb) * ((_NEAR - zb) / (za - zb))
        out.append(np.stack([pa[:2] / pa[2], pb[:2] / pb[2]]))
    return out


# ------------------------------------------------------------------------------------------- inference


def _raw_sample(dataset: Any, index: int) -> tuple[dict[str, Any], torch.Tensor]:
    """(the sample with ``images_uint8``, the normalised padded model input (N, 3, H, W))."""
    if hasattr(dataset, "render_sample"):  # SyntheticNuScenes
        raw = dataset.render_sample(index)
    elif hasattr(dataset, "raw_sample"):  # NuScenesDataset
        raw = dataset.raw_sample(index)
    else:
        raise ValueError(
            f"dataset: {type(dataset).__name__} has neither render_sample nor raw_sample (no raw images)"
        )
    return raw, dataset.normalize(raw["images_uint8"], raw["image_size"])


def _metres(points: torch.Tensor, pc_range: Sequence[float]) -> np.ndarray:
    return range_to_metres(points, pc_range).detach().cpu().double().numpy()


@torch.no_grad()
def run_sample(model: torch.nn.Module, dataset: Any, index: int, max_num: int = 300) -> dict[str, Any]:
    """One forward pass (eval mode) of ``model`` (a `detr3d.models.detector.Detr3D`) on ``dataset[index]``.

    Returns the view dict the plots take: ``images`` (N, h, w, 3) uint8 RGB before padding, ``image_size``
    (h, w) of those, ``lidar2img`` (N, 4, 4), ``cam_names``, ``sample_token``, ``gt_boxes`` (G, 9),
    ``gt_labels`` (G,), ``priors`` (Q, 3) the learned query priors in metres, and ``layers``: one dict per
    decoder layer with ``boxes`` (K, 9), ``scores`` (K,), ``labels`` (K,) (the NMS-free decode, top
    ``max_num``, no score threshold) and ``reference_points`` (Q, 3) in metres (where the layer sampled).
    """
    raw, images = _raw_sample(dataset, index)
    lidar2img = torch.as_tensor(raw["lidar2img"], dtype=torch.float32)
    was_training = model.training
    model.eval()
    try:
        outputs = model(images[None], lidar2img[None], tuple(raw["image_size"]))
        pc_range = model.head.pc_range
        priors = _metres(model.head.initial_reference_points(), pc_range)
    finally:
        model.train(was_training)
    layers = []
    for out in outputs:
        det = decode_predictions(out["cls_logits"], out["box_code"], max_num, None, POST_CENTER_RANGE)[0]
        layers.append(
            {
                "boxes": det["boxes"].double().numpy(),
                "scores": det["scores"].double().numpy(),
                "labels": det["labels"].numpy(),
                "reference_points": _metres(out["reference_points"][0], pc_range),
            }
        )
    meta = raw["meta"]
    images_uint8 = np.asarray(raw["images_uint8"])
    return {
        "images": images_uint8,
        "image_size": tuple(int(s) for s in images_uint8.shape[1:3]),
        "lidar2img": lidar2img.double().numpy(),
        "cam_names": list(meta.get("cam_names", [f"CAM_{i}" for i in range(len(images_uint8))])),
        "sample_token": meta.get("sample_token", str(index)),
        "gt_boxes": np.asarray(raw["gt_boxes"], dtype=np.float64).reshape(-1, BOX_DIM),
        "gt_labels": np.asarray(raw["gt_labels"], dtype=np.int64),
        "priors": priors,
        "layers": layers,
    }


def _above(layer: Mapping[str, Any], score_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    keep = np.asarray(layer["scores"]) >= score_threshold
    return np.asarray(layer["boxes"])[keep].reshape(-1, BOX_DIM), np.asarray(layer["labels"])[keep]


# ---------------------------------------------------------------------------------------------- legend


def _legend(fig: Any, labels_seen: set[int], ncol: int) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="black", lw=1.5, label="prediction")]
    handles.append(Line2D([], [], color="black", lw=1.2, ls="--", label="ground truth"))
    handles += [Line2D([], [], color=CLASS_COLOURS[i], lw=3, label=CLASSES[i]) for i in sorted(labels_seen)]
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7, frameon=False)


def _save(fig: Any, canvas_cls: Any, path: str | os.PathLike, dpi: float) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas_cls(fig)
    fig.savefig(path, dpi=dpi, format="png")
    return path


# ------------------------------------------------------------------------------------------------- BEV


def _bev_boxes(ax: Any, boxes: np.ndarray, labels: np.ndarray, dashed: bool) -> None:
    from matplotlib.collections import LineCollection

    if len(boxes) == 0:
        return
    corners = box_corners(boxes)[:, [0, 1, 5, 4, 0], :2]  # top face outline (front edge 0-1)
    front = (corners[:, 0] + corners[:, 1]) / 2
    heading = np.stack([boxes[:, :2], front], axis=1)
    colours = [CLASS_COLOURS[int(i) % len(CLASS_COLOURS)] for i in labels]
    style = "--" if dashed else "-"
    width = 0.9 if dashed else 1.2
    ax.add_collection(LineCollection(corners, colors=colours, linewidths=width, linestyles=style))
    ax.add_collection(LineCollection(heading, colors=colours, linewidths=width))


def plot_bev(
    view: Mapping[str, Any],
    path: str | os.PathLike,
    score_threshold: float = 0.3,
    bev_range: float = 51.2,
    dpi: float = 80,
) -> Path:
    """DETR3D Figure 3 as a PNG: panel 0 the learned query priors (points) with the ground truth, then one
    panel per decoder layer with its boxes scoring >= ``score_threshold``, the ground truth and the reference
    points the layer sampled at (grey). LIDAR_TOP frame, x right, y forward, +-``bev_range`` metres."""
    Figure, Canvas = _matplotlib()
    layers = view["layers"]
    panels = 1 + len(layers)
    ncols = min(4, panels)
    nrows = math.ceil(panels / ncols)
    fig = Figure(figsize=(3.2 * ncols, 3.2 * nrows + 0.6))
    gt_boxes, gt_labels = np.asarray(view["gt_boxes"]), np.asarray(view["gt_labels"])
    seen = {int(i) for i in gt_labels}
    for p in range(nrows * ncols):
        ax = fig.add_subplot(nrows, ncols, p + 1)
        if p >= panels:
            ax.axis("off")
            continue
        if p == 0:
            pts = np.asarray(view["priors"])
            ax.scatter(pts[:, 0], pts[:, 1], s=4, c="tab:red", marker="o", linewidths=0, zorder=3)
            title = f"query priors ({len(pts)})"
        else:
            layer = layers[p - 1]
            ref = np.asarray(layer["reference_points"])
            ax.scatter(ref[:, 0], ref[:, 1], s=2, c="0.6", linewidths=0, zorder=1)
            boxes, labels = _above(layer, score_threshold)
            _bev_boxes(ax, boxes, labels, dashed=False)
            seen |= {int(i) for i in labels}
            title = f"layer {p}: {len(boxes)} boxes"
        _bev_boxes(ax, gt_boxes, gt_labels, dashed=True)
        ax.plot([0], [0], marker="^", color="black", ms=5)  # the ego (LIDAR_TOP origin), facing +y
        ax.set_xlim(-bev_range, bev_range)
        ax.set_ylim(-bev_range, bev_range)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        ax.set_title(title, fontsize=8)
    fig.suptitle(
        f"BEV, sample {view['sample_token'][:12]}  (score >= {score_threshold:g}, x right / y forward, m)",
        fontsize=9,
    )
    _legend(fig, seen, ncol=min(6, 2 + len(seen)))
    fig.subplots_adjust(left=0.05, right=0.98, top=0.9, bottom=0.12, wspace=0.25, hspace=0.3)
    return _save(fig, Canvas, path, dpi)


# ---------------------------------------------------------------------------------------------- cameras


def _camera_order(cam_names: Sequence[str]) -> list[list[int]]:
    """Indices of the 2 x 3 grid: `CAMERA_LAYOUT` when the names are the nuScenes ones, else data order."""
    names = list(cam_names)
    if all(name in names for row in CAMERA_LAYOUT for name in row) and len(names) == 6:
        return [[names.index(name) for name in row] for row in CAMERA_LAYOUT]
    ncols = min(3, len(names))
    return [list(range(i, min(i + ncols, len(names)))) for i in range(0, len(names), ncols)]


def _camera_boxes(ax: Any, proj: np.ndarray, labels: np.ndarray, dashed: bool, size: tuple[int, int]) -> None:
    """proj (K, 8, 4) homogeneous projections of one camera."""
    from matplotlib.collections import LineCollection

    h, w = size
    segments, colours, widths = [], [], []
    for k in range(len(proj)):
        if not (proj[k, :, 2] > _NEAR).any():
            continue
        edges = _clipped_segments(proj[k], _EDGES)
        pts = np.concatenate(edges) if edges else np.zeros((0, 2))
        if (
            not len(pts)
            or pts[:, 0].max() < 0
            or pts[:, 0].min() > w
            or pts[:, 1].max() < 0
            or pts[:, 1].min() > h
        ):
            continue
        diagonals = _clipped_segments(proj[k], _FRONT_DIAGONALS)
        colour = CLASS_COLOURS[int(labels[k]) % len(CLASS_COLOURS)]
        segments += edges + diagonals
        colours += [colour] * (len(edges) + len(diagonals))
        widths += [1.0] * len(edges) + [0.6] * len(diagonals)
    if segments:
        ax.add_collection(
            LineCollection(segments, colors=colours, linewidths=widths, linestyles="--" if dashed else "-")
        )


def plot_cameras(
    view: Mapping[str, Any],
    path: str | os.PathLike,
    score_threshold: float = 0.3,
    layer: int = -1,
    dpi: float = 100,
    show_gt: bool = True,
) -> Path:
    """DETR3D Figure 4 as a PNG: the six camera images with the projected 3D boxes of decoder ``layer``
    (default the last) scoring >= ``score_threshold`` (solid) and the ground truth (dashed)."""
    Figure, Canvas = _matplotlib()
    det = view["layers"][layer]
    boxes, labels = _above(det, score_threshold)
    gt_boxes, gt_labels = np.asarray(view["gt_boxes"]), np.asarray(view["gt_labels"])
    lidar2img = np.asarray(view["lidar2img"])
    h, w = view["image_size"]
    pred_proj = _homogeneous_corners(boxes, lidar2img)
    gt_proj = _homogeneous_corners(gt_boxes, lidar2img)
    grid = _camera_order(view["cam_names"])
    nrows, ncols = len(grid), max(len(r) for r in grid)
    panel_w = 3.6
    fig = Figure(figsize=(panel_w * ncols, panel_w * h / w * nrows + 0.7))
    for r, row in enumerate(grid):
        for c, cam in enumerate(row):
            ax = fig.add_subplot(nrows, ncols, r * ncols + c + 1)
            ax.imshow(view["images"][cam], extent=(0, w, h, 0), interpolation="nearest")
            if show_gt:
                _camera_boxes(ax, gt_proj[cam], gt_labels, True, (h, w))
            _camera_boxes(ax, pred_proj[cam], labels, False, (h, w))
            ax.set_xlim(0, w)
            ax.set_ylim(h, 0)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(view["cam_names"][cam], fontsize=7, pad=2)
    number = layer % len(view["layers"]) + 1
    fig.suptitle(
        f"sample {view['sample_token'][:12]}: layer {number} boxes with score >= {score_threshold:g} "
        f"({len(boxes)}), ground truth dashed ({len(gt_boxes)})",
        fontsize=8,
    )
    seen = {int(i) for i in labels} | ({int(i) for i in gt_labels} if show_gt else set())
    _legend(fig, seen, ncol=min(7, 2 + len(seen)))
    fig.subplots_adjust(left=0.01, right=0.99, top=0.9, bottom=0.1, wspace=0.03, hspace=0.12)
    return _save(fig, Canvas, path, dpi)


# ------------------------------------------------------------------------------------------------- both


def visualize(
    model: torch.nn.Module,
    dataset: Any,
    index: int,
    out_dir: str | os.PathLike,
    score_threshold: float = 0.3,
    max_num: int = 300,
    layer: int = -1,
    bev_range: float = 51.2,
    dpi: float = 100,
    prefix: str | None = None,
    bev_dpi: float = 80,
) -> dict[str, Path]:
    """Both pictures of ``dataset[index]``: ``{"bev": OUT/PREFIX_bev.png, "cameras": OUT/PREFIX_cameras.png}``
    (PREFIX default ``sample<index>``); ``dpi`` of the camera view, ``bev_dpi`` of the BEV."""
    if not 0.0 <= score_threshold <= 1.0:
        raise ValueError(f"score_threshold: expected a number in [0, 1], got {score_threshold!r}")
    _matplotlib()  # fail before the forward pass when matplotlib is missing
    view = run_sample(model, dataset, index, max_num)
    if not -len(view["layers"]) <= layer < len(view["layers"]):
        raise ValueError(f"layer: expected -{len(view['layers'])} .. {len(view['layers']) - 1}, got {layer}")
    out = Path(out_dir)
    stem = prefix or f"sample{index}"
    return {
        "bev": plot_bev(view, out / f"{stem}_bev.png", score_threshold, bev_range, bev_dpi),
        "cameras": plot_cameras(view, out / f"{stem}_cameras.png", score_threshold, layer, dpi),
    }
