"""Auxiliary image-space supervision of the FPN features: per camera, a class heatmap of projected box
centres and the centres' log depth (CenterNet-style), trained next to the set loss with its own criterion
(`DenseCriterion`).

Why: the paper never trains its backbone from scratch. It starts from an FCOS3D checkpoint, a backbone
already taught monocular 3D detection on nuScenes, so the features at a query's projected reference point
already say "a car, about this far". Trained from random weights, DETR3D's only signal to the backbone is
the set loss through a few hundred sampled points per image, and it barely moves it in the minutes a CPU
demo has. This head gives every feature pixel that signal (what FCOS3D pre-training gives), on the finest
FPN level only. It is off in the paper configurations (``model.dense_head=false``). At inference it is used only
when the model takes proposal queries (detr3d.models.proposals: its peaks seed extra decoder queries); otherwise
`Detr3D` runs it only in training mode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from detr3d.geometry import box_corners
from detr3d.models.head import CLS_PRIOR_PROB

__all__ = ["CentreHeatmapHead", "DenseCriterion", "centre_heatmap_loss", "centre_heatmap_targets"]

#: Projected depth below this (metres) counts as behind the camera (the sampling op's eps is 1e-5; a box
#: centre closer than 10 cm to the image plane is not a usable image-space target either).
_MIN_DEPTH = 0.1


class CentreHeatmapHead(nn.Module):
    """FPN level -> per-camera ``(B, N, K + 1, H, W)``: K class-centre logits and one log-depth channel."""

    def __init__(self, in_channels: int, num_classes: int = 10, level: int = 0) -> None:
        super().__init__()
        if level < 0:
            raise ValueError(f"level: expected a non-negative FPN level index, got {level}")
        self.num_classes, self.level = num_classes, level
        self.conv = nn.Sequential(nn.Conv2d(in_channels, in_channels, 3, padding=1), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(in_channels, num_classes + 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)  # classes at the focal prior, depth at e^3 = 20 m
        with torch.no_grad():
            self.out.bias[:num_classes] = -math.log((1 - CLS_PRIOR_PROB) / CLS_PRIOR_PROB)
            self.out.bias[num_classes] = 3.0

    def forward(self, feats: Sequence[Tensor]) -> Tensor:
        """feats: FPN levels (B, N, C, H_l, W_l) -> (B, N, K + 1, H, W) of level ``self.level``."""
        if self.level >= len(feats):
            raise ValueError(f"feats: expected more than {self.level} FPN levels, got {len(feats)}")
        f = feats[self.level]
        B, N = f.shape[:2]
        y = self.out(self.conv(f.flatten(0, 1)))
        return y.view(B, N, *y.shape[1:])


@torch.no_grad()
def centre_heatmap_targets(
    gt_boxes: Sequence[Tensor],
    gt_labels: Sequence[Tensor],
    lidar2img: Tensor,
    image_size: Sequence[float],
    feature_size: Sequence[int],
    num_classes: int = 10,
) -> tuple[Tensor, Tensor, Tensor]:
    """Targets of `CentreHeatmapHead` for a batch.

    gt_boxes[b] (M, 9) and gt_labels[b] (M,) in the lidar frame; lidar2img (B, N, 4, 4) into an image of
    ``image_size`` (H, W); the heatmap has ``feature_size`` (H_f, W_f) pixels over that image (pixel centre
    (i + 0.5) * H / H_f, as the sampling op reads features). Returns ``heatmap`` (B, N, K, H_f, W_f) in
    [0, 1] with exactly 1 at each visible centre's pixel (a Gaussian of sigma = 1/6 of the box's projected
    extent around it, the max over overlapping boxes), ``depth`` (B, N, H_f, W_f) the log centre depth
    at the centre pixels (of the nearest box where centres share a pixel), and ``depth_mask`` (same
    shape) 1 at those pixels, else 0: the depth is supervised at the centres only.
    """
    B, N = lidar2img.shape[:2]
    Hf, Wf = int(feature_size[0]), int(feature_size[1])
    H, W = float(image_size[0]), float(image_size[1])
    dtype, device = lidar2img.dtype, lidar2img.device
    heatmap = lidar2img.new_zeros(B * N * num_classes * Hf * Wf)
    plane = torch.arange(Hf * Wf, device=device)
    strongest = lidar2img.new_zeros(B * N * Hf * Wf)  # the max Gaussian over boxes of any class
    supports = []  # per sample: its visible boxes' pixel indices (V, Hf * Wf), Gaussians, centre depths
    nearest = torch.full((B * N * Hf * Wf,), math.inf, dtype=dtype, device=device)
    rows = torch.arange(Hf, dtype=dtype, device=device)[None, :, None]
    cols = torch.arange(Wf, dtype=dtype, device=device)[None, None, :]
    for b in range(B):
        boxes = gt_boxes[b].to(lidar2img)
        keep = (
            torch.isfinite(boxes[:, :7]).all(dim=1) if boxes.numel() else boxes.new_zeros(0, dtype=torch.bool)
        )
        boxes, labels = boxes[keep], gt_labels[b].to(device)[keep]
        if len(boxes) == 0:
            continue
        if int(labels.min()) < 0 or int(labels.max()) >= num_classes:
            raise ValueError(
                f"gt_labels[{b}]: expected class indices in [0, {num_classes}), got {labels.tolist()}"
            )
        points = torch.cat((boxes[:, None, :3], box_corners(boxes)), dim=1)  # (M, 9, 3): centre, corners
        homo = torch.cat((points, torch.ones_like(points[..., :1])), dim=-1)
        cam = torch.einsum("nij,mkj->nmki", lidar2img[b], homo)  # (N, M, 9, 4)
        z = cam[..., 2]
        uv = cam[..., :2] / z.clamp(min=_MIN_DEPTH)[..., None]
        fx = uv[..., 0] * (Wf / W)  # feature-pixel coordinates: pixel i covers [i, i + 1)
        fy = uv[..., 1] * (Hf / H)
        cx, cy, cz = fx[..., 0], fy[..., 0], z[..., 0]  # (N, M)
        visible = (cz >= _MIN_DEPTH) & (cx >= 0) & (cx < Wf) & (cy >= 0) & (cy < Hf)
        cam_idx, box_idx = visible.nonzero(as_tuple=True)
        if len(cam_idx) == 0:
            continue
        # A box straddling the image plane is huge in the image: give it the whole map as its extent.
        front = (z[cam_idx, box_idx, 1:] >= _MIN_DEPTH).all(dim=1)
        cx_, cy_ = fx[cam_idx, box_idx, 1:], fy[cam_idx, box_idx, 1:]
        extent_x = torch.where(front, cx_.amax(1) - cx_.amin(1), torch.full_like(cx_[:, 0], Wf))
        extent_y = torch.where(front, cy_.amax(1) - cy_.amin(1), torch.full_like(cy_[:, 0], Hf))
        sx = (extent_x / 6.0).clamp(min=0.5)[:, None, None]
        sy = (extent_y / 6.0).clamp(min=0.5)[:, None, None]
        px = cx[cam_idx, box_idx].floor()
        py = cy[cam_idx, box_idx].floor()
        blobs = torch.exp(
            -((cols - px[:, None, None]) ** 2) / (2 * sx * sx)
            - ((rows - py[:, None, None]) ** 2) / (2 * sy * sy)
        )  # (V, Hf, Wf), exactly 1 at (py, px)
        channel = (b * N + cam_idx) * num_classes + labels[box_idx].long()
        heatmap.scatter_reduce_(0, (channel[:, None] * (Hf * Wf) + plane).flatten(), blobs.flatten(), "amax")
        pixels = ((b * N + cam_idx) * (Hf * Wf))[:, None] + plane
        blobs = blobs.flatten(1)
        strongest.scatter_reduce_(0, pixels.flatten(), blobs.flatten(), "amax")
        supports.append((pixels, blobs, cz[cam_idx, box_idx]))
    for pixels, blobs, centre_depth in supports:  # a centre pixel takes its nearest box's depth
        wins = (blobs >= 1.0) & (blobs >= strongest[pixels])
        nearest.scatter_reduce_(0, pixels[wins], centre_depth[:, None].expand_as(blobs)[wins], "amin")
    heatmap = heatmap.view(B, N, num_classes, Hf, Wf)
    supported = torch.isfinite(nearest)
    depth = torch.where(supported, nearest, torch.ones_like(nearest)).log().view(B, N, Hf, Wf)
    depth_mask = torch.where(supported, strongest, torch.zeros_like(strongest)).view(B, N, Hf, Wf)
    return heatmap, depth, depth_mask


def centre_heatmap_loss(
    prediction: Tensor,
    heatmap: Tensor,
    depth: Tensor,
    depth_mask: Tensor,
    alpha: float = 2.0,
    beta: float = 4.0,
    dense_depth_weight: float = 1.0,
    num_reduce: Callable[[Tensor], Tensor] | None = None,
) -> Tensor:
    """CenterNet's penalty-reduced focal loss on the class channels plus ``dense_depth_weight`` times L1 on
    log depth at the ``depth_mask`` pixels (`centre_heatmap_targets`), divided by the number of centres
    (after ``num_reduce``, e.g. the mean over ranks; at least 1). prediction (B, N, K + 1, H, W) logits."""
    num_classes = heatmap.shape[2]
    if prediction.shape[:2] != heatmap.shape[:2] or prediction.shape[2] != num_classes + 1:
        raise ValueError(
            f"prediction: expected (B, N, {num_classes + 1}, H, W) matching the targets "
            f"{tuple(heatmap.shape)}, got {tuple(prediction.shape)}"
        )
    logits = prediction[:, :, :num_classes].float()
    pos = heatmap.eq(1.0)
    log_p = F.logsigmoid(logits)
    log_not_p = F.logsigmoid(-logits)
    p = log_p.exp()
    pos_loss = -(log_p * (1 - p).pow(alpha))[pos].sum()
    neg_loss = -(log_not_p * p.pow(alpha) * (1 - heatmap).pow(beta))[~pos].sum()
    num = pos.sum().to(logits.dtype)
    if num_reduce is not None:
        num = num_reduce(num)
    num = num.clamp(min=1.0)
    depth_pred = prediction[:, :, num_classes].float()
    depth_loss = ((depth_pred - depth).abs() * depth_mask).sum()
    return (pos_loss + neg_loss + dense_depth_weight * depth_loss) / num


class DenseCriterion(nn.Module):
    """The dense head's loss of a batch: `centre_heatmap_targets` from the ground truth, then
    `centre_heatmap_loss` with the depth term weighted ``dense_depth_weight`` (`TrainConfig`)."""

    def __init__(self, num_classes: int = 10, dense_depth_weight: float = 1.0) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.dense_depth_weight = dense_depth_weight

    def forward(
        self,
        dense_logits: Tensor,
        gt_boxes: Sequence[Tensor],
        gt_labels: Sequence[Tensor],
        lidar2img: Tensor,
        image_size: Sequence[float],
        num_reduce: Callable[[Tensor], Tensor] | None = None,
    ) -> Tensor:
        """dense_logits (B, N, K + 1, H_f, W_f); gt per sample as in `centre_heatmap_targets` -> scalar."""
        heatmap, depth, depth_mask = centre_heatmap_targets(
            gt_boxes, gt_labels, lidar2img, image_size, dense_logits.shape[-2:], num_classes=self.num_classes
        )
        return centre_heatmap_loss(
            dense_logits,
            heatmap,
            depth,
            depth_mask,
            dense_depth_weight=self.dense_depth_weight,
            num_reduce=num_reduce,
        )
