"""The DETR3D detector: a shared ResNet + FPN over all camera images, then the query head.

`Detr3D` only wires the rooms together; `build_model` builds it from its `ModelConfig` (the paper's
configuration at any ResNet depth, or the demo's), without a registry.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from detr3d.boxes import POST_CENTER_RANGE, decode_predictions
from detr3d.classes import CLASSES
from detr3d.config import ModelConfig
from detr3d.datasets.rig import CAM_NAMES
from detr3d.datasets.sample import NORMALIZATIONS
from detr3d.models.backbone import ResNet
from detr3d.models.dense_head import CentreHeatmapHead
from detr3d.models.head import Detr3DHead, Sampler
from detr3d.models.neck import FPN
from detr3d.models.proposals import dense_proposals
from detr3d.models.vovnet import VoVNet

__all__ = ["Detr3D", "build_model", "spread_reference_points"]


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
        dense head, the last dict also holds ``dense_logits`` (B, N, K + 1, H_f, W_f)."""
        if image_size is None:
            image_size = tuple(images.shape[-2:])
        feats = self.extract_features(images)
        dense_logits = proposals = None
        if self.dense_head is not None and (self.training or self.head.num_proposals):
            dense_logits = self.dense_head(feats)
        if self.head.num_proposals:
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


def _backbone(config: ModelConfig) -> ResNet | VoVNet:
    if config.backbone == "vovnet":
        norm = "batch" if config.norm == "batch" else "frozen"
        return VoVNet("V-99-eSE", frozen_stages=config.frozen_stages, norm=norm, norm_eval=config.norm_eval)
    return ResNet(
        config.depth,
        out_indices=(0, 1, 2, 3),
        frozen_stages=config.frozen_stages,
        norm=config.norm,
        norm_eval=config.norm_eval,
        style=config.style,
        stage_with_dcn=config.stage_with_dcn,
    )


def build_model(config: ModelConfig, sampler: Sampler | None = None) -> Detr3D:
    """The `Detr3D` of a `ModelConfig`, in train mode: the backbone (ResNet-``depth`` with DCNv2 in the
    ``stage_with_dcn`` stages, or VoVNet-99-eSE) -> FPN (4 levels, ``embed_dims`` channels) -> head (``num_layers`` layers, ``num_queries``
    learned queries plus ``num_proposals`` from the dense head's peaks); ``dense_head`` adds the auxiliary
    `CentreHeatmapHead` on the stride-8 level; ``reference_init="uniform"`` spreads the learned query priors
    over the BEV range (`spread_reference_points`). ``sampler`` swaps the head's sampling op (None: the
    fused `detr3d_ops.feature_sampling`; benchmarks pass the reference chain)."""
    backbone = _backbone(config)
    # ResNet: strides 8-32 of the last three stages plus an extra stride-64 conv (start_level=1); VoVNet:
    # its four stages, strides 4-32, as the published VoVNet model's FPN (start_level=0, no extra conv).
    start_level = 0 if config.backbone == "vovnet" else 1
    neck = FPN(backbone.out_channels, out_channels=config.embed_dims, start_level=start_level, num_outs=4)
    head = Detr3DHead(
        num_classes=len(CLASSES),
        num_queries=config.num_queries,
        embed_dims=config.embed_dims,
        num_layers=config.num_layers,
        num_cams=len(CAM_NAMES),
        num_levels=4,
        dropout=config.dropout,
        sampler=sampler,
        num_proposals=config.num_proposals,
    )
    stride8 = 1 - start_level  # the dense head reads the stride-8 level
    dense = CentreHeatmapHead(config.embed_dims, len(CLASSES), level=stride8) if config.dense_head else None
    model = Detr3D(backbone, neck, head, dense_head=dense)
    model.normalization = NORMALIZATIONS[
        config.normalization
    ]  # what every input image must be normalised with
    if config.reference_init == "uniform":
        spread_reference_points(model.head)
    return model.train()


@torch.no_grad()
def spread_reference_points(head: Detr3DHead, seed: int = 1, margin: float = 0.05) -> None:
    """Re-initialise ``head.reference_points`` (the Linear from query_pos to the priors) so the initial
    reference points lie (as nearly as a linear map of the query embedding allows) uniformly in the BEV
    square ``[margin, 1 - margin]^2`` at normalised height 0.5 (about 1 m above the lidar-frame ground).

    The paper's init (xavier weight, zero bias) leaves them at sigmoid(N(0, ~1.4^2)), bunched at the centre
    and the corners; the demo uses this instead (``model.reference_init``): it lowers the loss early in
    training from scratch. Least-squares fit of the weight (bias 0); exact when ``num_queries <=
    embed_dims``. Deterministic: targets from ``seed``, the embedding as initialised.
    """
    query_pos = head._split_queries()[0].detach()
    gen = torch.Generator().manual_seed(seed)
    xy = torch.rand(query_pos.shape[0], 2, generator=gen) * (1.0 - 2.0 * margin) + margin
    target = torch.cat((xy, torch.full_like(xy[:, :1], 0.5)), 1)
    logits = torch.log(target / (1.0 - target))
    head.reference_points.weight.copy_(torch.linalg.lstsq(query_pos, logits).solution.T)
    head.reference_points.bias.zero_()
