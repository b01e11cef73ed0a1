"""The DETR3D detector: a shared ResNet + FPN over all camera images, then the query head.

`Detr3D` only wires the three rooms together; `build_detr3d` builds the paper's configuration
(any ResNet depth) with plain arguments instead of a config registry.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from detr3d.boxes import POST_CENTER_RANGE, decode_predictions
from detr3d.models.backbone import ResNet
from detr3d.models.dense_head import CentreHeatmapHead
from detr3d.models.head import Detr3DHead, Sampler
from detr3d.models.neck import FPN
from detr3d.models.proposals import dense_proposals, peak_candidates

__all__ = ["Detr3D", "build_detr3d"]


class Detr3D(nn.Module):
    """Multi-view images -> per-decoder-layer class logits and box codes.

    Args:
        backbone, neck, head: the three rooms; the neck's outputs must match the head's levels and channels.
        channels_last: run the backbone and neck (weights and activations) in channels-last memory format,
            so the head's sampling op gets feature maps with C stride 1, its vectorised path. Measured at 2
            threads: ResNet-50 + FPN forward+backward is ~30% faster at 928x1600 and ~9% at 128x224; the
            head at the paper's feature sizes is faster too (the op's NCHW backward is several times slower
            than its channels-last one). Only tiny images (64x96) favour NCHW (~10%). Hence the default;
            the flag can be flipped at any time (it converts the conv weights).
        dense_head: optional auxiliary `CentreHeatmapHead` (not in the paper; see detr3d.models.dense_head). It runs
            in training mode (its logits are returned as ``dense_logits`` in the last layer's dict) and, when
            the head takes proposals (``head.num_proposals > 0``, detr3d.models.proposals), in every mode: its
            heatmap peaks become the head's extra queries.
    """

    def __init__(
        self,
        backbone: ResNet,
        neck: FPN,
        head: Detr3DHead,
        channels_last: bool = True,
        dense_head: CentreHeatmapHead | None = None,
    ) -> None:
        super().__init__()
        if neck.num_outs != head.num_levels:
            raise ValueError(f"neck.num_outs={neck.num_outs} must equal head.num_levels={head.num_levels}")
        if neck.out_channels != head.embed_dims:
            raise ValueError(
                f"neck.out_channels={neck.out_channels} must equal head.embed_dims={head.embed_dims}"
            )
        if head.num_proposals and dense_head is None:
            raise ValueError(
                f"head.num_proposals={head.num_proposals} needs a dense_head (proposals are its heatmap peaks)"
            )
        self.backbone = backbone
        self.neck = neck
        self.head = head
        self.dense_head = dense_head
        self.channels_last = channels_last

    @property
    def channels_last(self) -> bool:
        """Whether the convolutions (weights and activations) run in channels-last memory format."""
        return self._channels_last

    @channels_last.setter
    def channels_last(self, value: bool) -> None:
        # The weights follow the activations: a conv with either operand channels-last answers channels-last.
        fmt = torch.channels_last if value else torch.contiguous_format
        self.backbone.to(memory_format=fmt)
        self.neck.to(memory_format=fmt)
        if self.dense_head is not None:
            self.dense_head.to(memory_format=fmt)
        self._channels_last = bool(value)

    def _check_images(self, images: Tensor) -> None:
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images: expected (B, N, 3, H, W), got shape {tuple(images.shape)}")
        if images.shape[1] != self.head.num_cams:
            raise ValueError(f"images: expected N={self.head.num_cams} cameras, got {images.shape[1]}")

    def extract_features(self, images: Tensor) -> list[Tensor]:
        """images (B, N, 3, H, W) -> FPN levels, each (B, N, C, H_l, W_l) (channels-last strides if enabled)."""
        self._check_images(images)
        B, N = images.shape[:2]
        x = images.flatten(0, 1)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        feats = self.neck(self.backbone(x))
        # Splitting dim 0 keeps either layout's strides, so this is a view in both cases.
        return [f.view(B, N, *f.shape[1:]) for f in feats]

    def forward(
        self, images: Tensor, lidar2img: Tensor, image_size: Sequence[float] | None = None
    ) -> list[dict[str, Tensor]]:
        """images (B, N, 3, H, W); lidar2img (B, N, 4, 4); image_size (H, W) the matrices project into
        (None: the images' own H, W) -> per-layer dicts (see `Detr3DHead.forward`); in training mode with a
        dense head, the last dict also holds ``dense_logits`` (B, N, K + 1, H_f, W_f), K + 3 channels with
        its heading."""
        if image_size is None:
            image_size = tuple(images.shape[-2:])
        feats = self.extract_features(images)
        dense_logits = proposals = None
        if self.dense_head is not None and (self.training or self.head.num_proposals):
            dense_logits = self.dense_head(feats)
        if self.head.num_proposals:
            N, _, Hf, Wf = dense_logits.shape[1:]
            candidates = peak_candidates(dense_logits, self.dense_head.num_classes)
            if self.head.num_proposals > candidates:
                raise ValueError(
                    f"proposal_queries={self.head.num_proposals}: images of {tuple(images.shape[-2:])} give the "
                    f"dense head only {candidates} candidates ({N} cameras x {self.dense_head.num_classes} "
                    f"classes x {Hf}x{Wf} pixels); use larger images or fewer proposal queries"
                )
            proposals = dense_proposals(
                dense_logits,
                lidar2img,
                image_size,
                self.head.pc_range,
                self.dense_head.num_classes,
                self.head.num_proposals,
            )
        outputs = self.head(feats, lidar2img, image_size, proposals)
        if self.training and dense_logits is not None:
            outputs[-1]["dense_logits"] = dense_logits
        return outputs

    @torch.no_grad()
    def predict(
        self,
        images: Tensor,
        lidar2img: Tensor,
        image_size: Sequence[float] | None = None,
        max_num: int = 300,
        score_threshold: float | None = None,
        post_center_range: Sequence[float] | None = POST_CENTER_RANGE,
    ) -> list[dict[str, Tensor]]:
        """Decoded boxes of the last layer, one dict per batch element: ``boxes (K, 9)``, ``scores (K,)``,
        ``labels (K,)``, K <= max_num (the NMS-free decoder). Runs in the current mode: call ``eval()`` first."""
        last = self.forward(images, lidar2img, image_size)[-1]
        return decode_predictions(
            last["cls_logits"], last["box_code"], max_num, score_threshold, post_center_range
        )


def build_detr3d(
    depth: int = 50,
    num_queries: int = 900,
    num_layers: int = 6,
    embed_dims: int = 256,
    num_points: int = 1,
    frozen_stages: int = 1,
    norm: str = "frozen",
    style: str = "pytorch",
    sampler: Sampler | None = None,
    num_classes: int = 10,
    num_cams: int = 6,
    channels_last: bool = True,
    dense_head: bool = False,
    dropout: float = 0.1,
    proposal_queries: int = 0,
    ray_relative_heading: bool = False,
    dense_heading: bool = False,
) -> Detr3D:
    """The paper's DETR3D: ResNet-``depth`` (all four stages) -> FPN (start_level=1, 4 levels,
    ``embed_dims`` channels) -> head (``num_layers`` layers, ``num_queries`` queries); ``dense_head`` adds
    the auxiliary `CentreHeatmapHead` on the stride-8 level (its loss in training; not in the paper);
    ``proposal_queries`` > 0 adds that many queries per sample from its heatmap peaks (detr3d.models.proposals;
    needs ``dense_head``; not in the paper); ``ray_relative_heading`` regresses yaw and velocity relative to
    the viewing ray (`Detr3DHead`; not in the paper); ``dense_heading`` adds the ray-relative heading to the
    dense head's targets and, with proposals, its value at each peak to that query's yaw (not in the
    paper)."""
    if proposal_queries and not dense_head:
        raise ValueError("proposal_queries: needs dense_head=True (the proposals are its heatmap peaks)")
    backbone = ResNet(depth, out_indices=(0, 1, 2, 3), frozen_stages=frozen_stages, norm=norm, style=style)
    neck = FPN(backbone.out_channels, out_channels=embed_dims, start_level=1, num_outs=4)
    head = Detr3DHead(
        num_classes=num_classes,
        num_queries=num_queries,
        embed_dims=embed_dims,
        num_layers=num_layers,
        num_cams=num_cams,
        num_levels=4,
        num_points=num_points,
        dropout=dropout,
        sampler=sampler,
        num_proposals=proposal_queries,
        ray_relative_heading=ray_relative_heading,
    )
    if dense_heading and not dense_head:
        raise ValueError("dense_heading: needs dense_head=True (it adds channels to the dense head)")
    dense = CentreHeatmapHead(embed_dims, num_classes, heading=dense_heading) if dense_head else None
    return Detr3D(backbone, neck, head, channels_last=channels_last, dense_head=dense)
