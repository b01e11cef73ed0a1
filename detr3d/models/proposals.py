"""Object queries from the centre heatmap: the strongest peaks of `CentreHeatmapHead`, lifted to 3D with
their predicted depth, become extra queries whose first reference points are those 3D points.

Why: not in the paper (its queries are learned priors only), but measured here on the embedded dataset
after 20 minutes of CPU training from scratch: the dense head's peaks alone (class-mean size, yaw 0) reach
mAP 0.188 / car AP@2m 0.39, the decoder's learned queries 0.014 / 0.01. Starting the decoder at those
points (as 2D-guided query methods such as MV2D and Far3D do) turns it into a refiner of good guesses
instead of a searcher of the whole BEV range. Each proposal also carries the dense head's logit of its class at
its peak, which the head adds (detached) to that query's logit of that class: the decoder learns a correction of
a score that is already useful, the way TransFusion's heatmap-initialised queries keep their heatmap score.
On in the demo configuration (``model.num_proposals``: 100 per sample), off in the paper's (0).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["dense_proposals", "heatmap_peaks", "inverse_4x4", "lift_peaks"]


def heatmap_peaks(dense_logits: Tensor, num_classes: int, num_proposals: int) -> dict[str, Tensor]:
    """The ``num_proposals`` highest local maxima (3x3) of the class heatmaps over all cameras of each sample.

    dense_logits (B, N, K + 1, H_f, W_f) (class logits, then log depth). Returns per sample
    (B, num_proposals): ``scores`` (sigmoid), ``labels``, ``cams``, ``rows``, ``cols``, ``log_depth`` and
    ``class_logits`` at the peak. When a sample has fewer local maxima the rest are its next-best pixels
    (shapes stay fixed).
    """
    if dense_logits.dim() != 5 or dense_logits.shape[2] != num_classes + 1:
        raise ValueError(
            f"dense_logits: expected (B, N, {num_classes + 1}, H, W), got {tuple(dense_logits.shape)}"
        )
    B, N, _, H, W = dense_logits.shape
    candidates = N * num_classes * H * W
    if not 1 <= num_proposals <= candidates:
        raise ValueError(
            f"num_proposals: expected 1 .. {candidates} (cameras x classes x pixels of the dense head's "
            f"{H}x{W} output), got {num_proposals}; use larger images or fewer proposals"
        )
    logits = dense_logits.detach().float().contiguous()  # sigmoid rounds alike in every layout
    heat = logits[:, :, :num_classes].sigmoid().flatten(0, 1)  # (B N, K, H, W)
    is_peak = heat == F.max_pool2d(heat, 3, stride=1, padding=1)
    # Non-peaks rank after every peak (scores are in (0, 1)), so they only fill in when peaks run out.
    rank = torch.where(is_peak, heat + 1.0, heat).reshape(B, -1)
    index = rank.topk(num_proposals, dim=1).indices  # (B, num_proposals) over (N, K, H, W)
    cams = index // (num_classes * H * W)
    labels = index // (H * W) % num_classes
    rows = index // W % H
    cols = index % W
    batch = torch.arange(B, device=index.device)[:, None]
    peaks = {
        "scores": heat.reshape(B, -1).gather(1, index),
        "labels": labels,
        "cams": cams,
        "rows": rows,
        "cols": cols,
        "log_depth": logits[batch, cams, num_classes, rows, cols],
        "class_logits": logits[batch, cams, :num_classes, rows, cols],
    }
    return peaks


def lift_peaks(
    peaks: dict[str, Tensor],
    lidar2img: Tensor,
    image_size: Sequence[float],
    feature_size: Sequence[int],
    pc_range: Sequence[float],
    eps: float = 1e-3,
) -> Tensor:
    """Peaks (from `heatmap_peaks`) -> 3D points (B, num_proposals, 3) normalised by ``pc_range`` into [eps, 1 - eps].

    A peak at feature pixel (row, col) stands for the image point at that pixel's centre,
    ((col + 0.5) W / W_f, (row + 0.5) H / H_f) in the ``image_size`` (H, W) frame ``lidar2img`` (B, N, 4, 4)
    projects into (the convention of the heatmap targets and the sampling op); it is lifted to the depth
    exp(log_depth) along that camera's ray by inverting ``lidar2img``. Points outside ``pc_range`` are
    clamped to its border.
    """
    B, N = lidar2img.shape[:2]
    H, W = float(image_size[0]), float(image_size[1])
    Hf, Wf = int(feature_size[0]), int(feature_size[1])
    depth = peaks["log_depth"].double().exp()
    u = (peaks["cols"].double() + 0.5) * (W / Wf)
    v = (peaks["rows"].double() + 0.5) * (H / Hf)
    image_points = torch.stack((u * depth, v * depth, depth, torch.ones_like(depth)), dim=-1)  # (B, P, 4)
    matrices = lidar2img.detach().double()
    # (B, N, 4, 4); exported graphs (ONNX has no inverse op) use the adjugate, eager LAPACK's LU
    img2lidar = inverse_4x4(matrices) if torch.compiler.is_exporting() else torch.linalg.inv(matrices)
    batch = torch.arange(B, device=lidar2img.device)[:, None]
    lidar = torch.einsum("bkij,bkj->bki", img2lidar[batch, peaks["cams"]], image_points)
    xyz = lidar[..., :3] / lidar[..., 3:4]
    lo = xyz.new_tensor(pc_range[:3])
    hi = xyz.new_tensor(pc_range[3:])
    return ((xyz - lo) / (hi - lo)).clamp(eps, 1.0 - eps).to(lidar2img.dtype)


@torch.no_grad()
def dense_proposals(
    dense_logits: Tensor,
    lidar2img: Tensor,
    image_size: Sequence[float],
    pc_range: Sequence[float],
    num_classes: int,
    num_proposals: int,
) -> dict[str, Tensor]:
    """``num_proposals`` (P) proposals per sample from the dense head's output: ``reference_points``
    (B, P, 3) in [0, 1] (pc_range-normalised, detached), ``labels`` (B, P) and ``scores`` (B, P) of the
    peaks, and ``class_prior`` (B, P, num_classes): the peak's logit at its label, zero elsewhere."""
    if tuple(lidar2img.shape[:2]) != tuple(dense_logits.shape[:2]):
        raise ValueError(
            f"lidar2img: expected (B, N) = {tuple(dense_logits.shape[:2])} as dense_logits, "
            f"got {tuple(lidar2img.shape)}"
        )
    with torch.autocast(dense_logits.device.type, enabled=False):  # geometry in full precision
        peaks = heatmap_peaks(dense_logits, num_classes, num_proposals)
        points = lift_peaks(peaks, lidar2img, image_size, dense_logits.shape[-2:], pc_range)
    # The prior is the peak's own class logit only: with every class's logit of the pixel, a car peak and
    # a truck peak on the same object would both enter decoding as equally scored cars (duplicates).
    labels = peaks["labels"]
    own = peaks["class_logits"].gather(2, labels[..., None])
    prior = torch.zeros_like(peaks["class_logits"]).scatter_(2, labels[..., None], own)
    return {"reference_points": points, "labels": labels, "scores": peaks["scores"], "class_prior": prior}


def inverse_4x4(matrices: Tensor) -> Tensor:
    """Inverse of (..., 4, 4) matrices by the adjugate (2x2 sub-determinants of rows 0-1 and 2-3): standard
    ONNX arithmetic for ``torch.linalg.inv`` while exporting (ONNX has no inverse op). Singular matrices give inf / NaN, as an LU inverse does not promise otherwise."""
    a = [[matrices[..., i, j] for j in range(4)] for i in range(4)]
    s = [a[0][0] * a[1][k] - a[1][0] * a[0][k] for k in (1, 2, 3)]
    s += [a[0][1] * a[1][2] - a[1][1] * a[0][2], a[0][1] * a[1][3] - a[1][1] * a[0][3]]
    s += [a[0][2] * a[1][3] - a[1][2] * a[0][3]]
    c = [a[2][0] * a[3][1] - a[3][0] * a[2][1], a[2][0] * a[3][2] - a[3][0] * a[2][2]]
    c += [a[2][0] * a[3][3] - a[3][0] * a[2][3], a[2][1] * a[3][2] - a[3][1] * a[2][2]]
    c += [a[2][1] * a[3][3] - a[3][1] * a[2][3], a[2][2] * a[3][3] - a[3][2] * a[2][3]]
    det = s[0] * c[5] - s[1] * c[4] + s[2] * c[3] + s[3] * c[2] - s[4] * c[1] + s[5] * c[0]
    rows = [
        [
            a[1][1] * c[5] - a[1][2] * c[4] + a[1][3] * c[3],
            -a[0][1] * c[5] + a[0][2] * c[4] - a[0][3] * c[3],
            a[3][1] * s[5] - a[3][2] * s[4] + a[3][3] * s[3],
            -a[2][1] * s[5] + a[2][2] * s[4] - a[2][3] * s[3],
        ],
        [
            -a[1][0] * c[5] + a[1][2] * c[2] - a[1][3] * c[1],
            a[0][0] * c[5] - a[0][2] * c[2] + a[0][3] * c[1],
            -a[3][0] * s[5] + a[3][2] * s[2] - a[3][3] * s[1],
            a[2][0] * s[5] - a[2][2] * s[2] + a[2][3] * s[1],
        ],
        [
            a[1][0] * c[4] - a[1][1] * c[2] + a[1][3] * c[0],
            -a[0][0] * c[4] + a[0][1] * c[2] - a[0][3] * c[0],
            a[3][0] * s[4] - a[3][1] * s[2] + a[3][3] * s[0],
            -a[2][0] * s[4] + a[2][1] * s[2] - a[2][3] * s[0],
        ],
        [
            -a[1][0] * c[3] + a[1][1] * c[1] - a[1][2] * c[0],
            a[0][0] * c[3] - a[0][1] * c[1] + a[0][2] * c[0],
            -a[3][0] * s[3] + a[3][1] * s[1] - a[3][2] * s[0],
            a[2][0] * s[3] - a[2][1] * s[1] + a[2][2] * s[0],
        ],
    ]
    adjugate = torch.stack([torch.stack(row, -1) for row in rows], -2)
    return adjugate / det[..., None, None]
