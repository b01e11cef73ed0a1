"""Tests for detr3d.models.detector: feature extraction in both layouts, the factory, training a tiny model end to end
(forward, set loss, backward, the loss falls when overfitting one target) and the decoded predictions."""

from __future__ import annotations

import pytest
import torch

from detr3d.boxes import POST_CENTER_RANGE
from detr3d.config import ModelConfig
from detr3d.datasets.rig import camera_rig
from detr3d.models.backbone import ResNet
from detr3d.models.detector import Detr3D, build_model
from detr3d.models.head import Detr3DHead
from detr3d.models.loss import SetCriterion
from detr3d.models.neck import FPN

IMAGE_SIZE = (64, 96)


def _tiny(channels_last: bool = False, **kwargs) -> Detr3D:
    torch.manual_seed(0)
    model = build_model(ModelConfig(depth=18, num_queries=30, num_layers=2, **kwargs))
    model.channels_last = channels_last
    return model


def _inputs(batch: int = 1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.randn(batch, 6, 3, *IMAGE_SIZE, generator=gen)
    lidar2img = torch.tensor(camera_rig(image_size=IMAGE_SIZE).lidar2img, dtype=torch.float32)
    return images, lidar2img[None].expand(batch, -1, -1, -1).contiguous()


def test_build_wires_backbone_neck_and_head():
    model = build_model(ModelConfig(depth=50, num_queries=12, num_layers=1))
    assert model.backbone.depth == 50 and model.backbone.out_indices == (0, 1, 2, 3)
    assert model.neck.in_channels == [256, 512, 1024, 2048]
    assert model.neck.start_level == 1 and model.neck.num_outs == 4
    assert model.head.num_queries == 12 and model.head.num_layers == 1 and model.head.num_levels == 4


def test_extract_features_shapes_and_layouts_agree():
    images, lidar2img = _inputs(batch=2)
    model = _tiny(channels_last=True).eval()
    feats_cl = model.extract_features(images)
    model.channels_last = False
    feats_nchw = model.extract_features(images)
    expected = [(8, 12), (4, 6), (2, 3), (1, 2)]
    for f_cl, f_n, (h, w) in zip(feats_cl, feats_nchw, expected, strict=True):
        assert f_cl.shape == f_n.shape == (2, 6, 256, h, w)
        assert f_cl.stride(2) == 1  # channels-last: C stride 1, the op's vectorised path
        assert f_n.is_contiguous()
        assert torch.allclose(f_cl, f_n, atol=1e-4)
    out_n = model(images, lidar2img, IMAGE_SIZE)
    model.channels_last = True
    out_cl = model(images, lidar2img, IMAGE_SIZE)
    for a, b in zip(out_n, out_cl, strict=True):
        assert torch.allclose(a["cls_logits"], b["cls_logits"], atol=1e-4)
        assert torch.allclose(a["box_code"], b["box_code"], atol=1e-3)


@pytest.mark.slow
def test_tiny_model_overfits_one_target():
    images, lidar2img = _inputs()
    model = _tiny().train()
    criterion = SetCriterion()
    targets = [
        {
            "gt_boxes": torch.tensor([[10.0, 5.0, -1.0, 1.9, 4.5, 1.6, 0.3, 1.0, 0.0]]),
            "gt_labels": torch.tensor([0]),
        }
    ]
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=2e-4, weight_decay=0.01)
    losses = []
    for _ in range(30):
        loss = criterion(model(images, lidar2img, IMAGE_SIZE), targets)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-3:]) / 3 < 0.5 * sum(losses[:3]) / 3, losses
    # Frozen stem and layer1 got no gradient; the head and the rest of the backbone did.
    assert model.backbone.conv1.weight.grad is None
    assert model.backbone.layer2[0].conv1.weight.grad is not None
    assert model.head.query_embedding.weight.grad is not None


def test_predict_caps_and_filters_boxes():
    images, lidar2img = _inputs(batch=2, seed=1)
    model = _tiny().eval()
    with torch.no_grad():  # spread the priors beyond the post-centre range so the filter has work to do
        model.head.reference_points.weight.mul_(20)
    results = model.predict(images, lidar2img, IMAGE_SIZE, max_num=50)
    assert len(results) == 2
    lo, hi = torch.tensor(POST_CENTER_RANGE[:3]), torch.tensor(POST_CENTER_RANGE[3:])
    for r in results:
        k = len(r["scores"])
        assert 0 < k <= 50
        assert r["boxes"].shape == (k, 9) and r["labels"].shape == (k,) and r["labels"].dtype == torch.int64
        assert ((r["boxes"][:, :3] >= lo) & (r["boxes"][:, :3] <= hi)).all()
        assert (r["scores"][:-1] >= r["scores"][1:]).all()
        assert not r["boxes"].requires_grad
    assert len(model.predict(images, lidar2img, IMAGE_SIZE, max_num=400)[0]["scores"]) <= 300  # Q x C


def test_argument_checks():
    images, lidar2img = _inputs()
    model = _tiny()
    with pytest.raises(ValueError, match="N=6"):
        model.extract_features(images[:, :5])
    with pytest.raises(ValueError, match=r"\(B, N, 3, H, W\)"):
        model.extract_features(images[0])
    backbone = ResNet(18)
    with pytest.raises(ValueError, match="embed_dims"):
        Detr3D(backbone, FPN(backbone.out_channels, 128), Detr3DHead(num_queries=4))
    with pytest.raises(ValueError, match="num_levels"):
        Detr3D(backbone, FPN(backbone.out_channels, 256, num_outs=5), Detr3DHead(num_queries=4))
