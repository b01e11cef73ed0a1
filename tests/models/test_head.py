"""Tests for detr3d.models.head: the cross-attention against a direct grid_sample computation, fused vs reference
sampler (outputs and gradients), the refinement rule and its detach, initialisation and argument checks."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

import detr3d_ops
from detr3d.boxes import PC_RANGE
from detr3d.models.head import DecoderLayer, Detr3DCrossAttention, Detr3DHead, inverse_sigmoid

IMAGE_SIZE = (32, 48)
LEVEL_SHAPES = ((8, 12), (4, 6), (2, 3), (1, 2))


def _rig(image_size=IMAGE_SIZE, num_cams: int = 6, dtype=torch.float32) -> torch.Tensor:
    """(1, N, 4, 4) lidar2img of N pinhole cameras at the origin looking out horizontally, 360 deg around.

    Camera frame x right, y down, z forward; camera n looks along yaw 2 pi n / N in the lidar xy plane.
    """
    H, W = image_size
    fov = math.radians(70.0)
    f = (W / 2) / math.tan(fov / 2)
    K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    mats = []
    for n in range(num_cams):
        yaw = 2 * math.pi * n / num_cams
        forward = [math.cos(yaw), math.sin(yaw), 0.0]
        right = [math.sin(yaw), -math.cos(yaw), 0.0]
        down = [0.0, 0.0, -1.0]
        extrinsic = torch.eye(4, dtype=torch.float64)
        extrinsic[:3, :3] = torch.tensor([right, down, forward], dtype=torch.float64)
        mats.append(K @ extrinsic)
    return torch.stack(mats)[None].to(dtype)


def _feats(gen: torch.Generator, channels: int, batch: int = 1, num_cams: int = 6, dtype=torch.float32):
    return [torch.randn(batch, num_cams, channels, h, w, generator=gen, dtype=dtype) for h, w in LEVEL_SHAPES]


def _perturb(module: torch.nn.Module, gen: torch.Generator, scale: float = 0.1) -> None:
    """Add noise to every parameter so zero-initialised weights do not hide anything."""
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * scale)


def _direct_cross_attention(attn: Detr3DCrossAttention, query, query_pos, feats, ref, lidar2img):
    """The original Detr3DCrossAtten written out: project, mask, grid_sample each level, weight, sum."""
    B, Q, C = query.shape
    N, L, P = attn.num_cams, attn.num_levels, 1
    q = query + query_pos
    weights = attn.attention_weights(q).view(B, Q, N, P, L).sigmoid()
    points = ref.reshape(B, Q, P, 3)
    lo, hi = points.new_tensor(PC_RANGE[:3]), points.new_tensor(PC_RANGE[3:])
    metric = points * (hi - lo) + lo
    homo = torch.cat((metric, torch.ones_like(metric[..., :1])), -1)  # (B, Q, P, 4)
    cam = torch.einsum("bnij,bqpj->bnqpi", lidar2img, homo)  # (B, N, Q, P, 4)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp(min=1e-5)[..., None]
    grid = torch.stack((uv[..., 0] / IMAGE_SIZE[1], uv[..., 1] / IMAGE_SIZE[0]), -1) * 2 - 1
    valid = (depth > 1e-5) & (grid.abs() < 1).all(-1)  # (B, N, Q, P)
    out = torch.zeros(B, C, Q, dtype=query.dtype)
    for level, feat in enumerate(feats):
        sampled = F.grid_sample(
            feat.flatten(0, 1), grid.flatten(0, 1), mode="bilinear", padding_mode="zeros", align_corners=False
        ).view(B, N, C, Q, P)
        w = weights[..., level].permute(0, 2, 1, 3) * valid  # (B, N, Q, P)
        out = out + (sampled * w[:, :, None]).sum(dim=(1, 4))
    expected = attn.output_proj(out.transpose(1, 2)) + query
    return expected + attn.position_encoder(inverse_sigmoid(ref))


def test_inverse_sigmoid():
    x = torch.tensor([0.1, 0.5, 0.9])
    assert torch.allclose(inverse_sigmoid(x).sigmoid(), x, atol=1e-6)
    edge = inverse_sigmoid(torch.tensor([-1.0, 0.0, 1.0, 2.0]))
    bound = math.log(1 / 1e-5)
    assert torch.allclose(edge, torch.tensor([-bound, -bound, bound, bound]), rtol=1e-4)


def test_cross_attention_matches_direct_computation():
    gen = torch.Generator().manual_seed(0)
    attn = Detr3DCrossAttention(embed_dims=16).eval()
    _perturb(attn, gen)
    B, Q = 2, 25
    query = torch.randn(B, Q, 16, generator=gen)
    query_pos = torch.randn(B, Q, 16, generator=gen)
    ref = torch.rand(B, Q, 3, generator=gen)
    feats = _feats(gen, 16, batch=B)
    lidar2img = _rig().expand(B, -1, -1, -1)
    got = attn(query, query_pos, feats, ref, lidar2img, IMAGE_SIZE)
    expected = _direct_cross_attention(attn, query, query_pos, feats, ref, lidar2img)
    assert got.shape == (B, Q, 16)
    assert torch.allclose(got, expected, atol=1e-5)


def test_attention_weights_start_at_one_half():
    calls = []

    def spy(*args, **kwargs):
        calls.append(kwargs["weights"])
        return detr3d_ops.reference.feature_sampling(*args, **kwargs)

    gen = torch.Generator().manual_seed(1)
    head = Detr3DHead(num_queries=20, embed_dims=16, num_layers=2, sampler=spy)
    for layer in head.layers:
        assert not layer.cross_attn.attention_weights.weight.any()
        assert not layer.cross_attn.attention_weights.bias.any()
    head(_feats(gen, 16), _rig(), IMAGE_SIZE)
    assert len(calls) == 2
    for w in calls:
        assert w.shape == (1, 20, 6, 1, 4)
        assert torch.equal(w, torch.full_like(w, 0.5))


def test_classification_bias_prior():
    head = Detr3DHead(num_queries=10, embed_dims=16, num_layers=3)
    for branch in head.cls_branches:
        assert torch.allclose(branch[-1].bias.sigmoid(), torch.full((10,), 0.01))
    assert torch.allclose(head.cls_branches[0][-1].bias, torch.full((10,), -math.log(99.0)))
    # Branches are not shared across layers (with_box_refine).
    assert head.reg_branches[0][0].weight.data_ptr() != head.reg_branches[1][0].weight.data_ptr()


def test_output_shapes_and_initial_reference_points():
    gen = torch.Generator().manual_seed(2)
    head = Detr3DHead(num_classes=7, num_queries=20, embed_dims=16, num_layers=3)
    outs = head(_feats(gen, 16, batch=2), _rig().expand(2, -1, -1, -1), IMAGE_SIZE)
    assert len(outs) == 3
    for out in outs:
        assert out["cls_logits"].shape == (2, 20, 7)
        assert out["box_code"].shape == (2, 20, 10)
        assert out["reference_points"].shape == (2, 20, 3)
        assert ((out["reference_points"] > 0) & (out["reference_points"] < 1)).all()
    priors = head.initial_reference_points()
    assert priors.shape == (20, 3)
    assert torch.allclose(outs[0]["reference_points"], priors.expand(2, -1, -1))
    # The first half of the embedding is the position: the priors depend on it only.
    pos, _ = torch.split(head.query_embedding.weight, 16, dim=1)
    assert torch.allclose(priors, head.reference_points(pos).sigmoid())


def test_decoder_layer_operation_order():
    gen = torch.Generator().manual_seed(3)
    layer = DecoderLayer(Detr3DCrossAttention(embed_dims=16)).eval()
    _perturb(layer, gen)
    query, pos = torch.randn(1, 9, 16, generator=gen), torch.randn(1, 9, 16, generator=gen)
    ref, feats, rig = torch.rand(1, 9, 3, generator=gen), _feats(gen, 16), _rig()
    got = layer(query, pos, feats, ref, rig, IMAGE_SIZE)
    x = layer.norm1(query + layer.self_attn(query + pos, query + pos, query)[0])
    x = layer.norm2(layer.cross_attn(x, pos, feats, ref, rig, IMAGE_SIZE))
    x = layer.norm3(x + layer.ffn(x))
    assert torch.allclose(got, x, atol=1e-6)


def _capture_layer_outputs(head: Detr3DHead) -> list[torch.Tensor]:
    captured: list[torch.Tensor] = []
    for layer in head.layers:
        layer.register_forward_hook(lambda _m, _i, out: captured.append(out))
    return captured


def test_refinement_rule_and_box_code():
    gen = torch.Generator().manual_seed(4)
    head = Detr3DHead(num_queries=20, embed_dims=16, num_layers=3).eval()
    _perturb(head, gen)
    captured = _capture_layer_outputs(head)
    outs = head(_feats(gen, 16), _rig(), IMAGE_SIZE)
    lo, hi = torch.tensor(PC_RANGE[:3]), torch.tensor(PC_RANGE[3:])
    for i, out in enumerate(outs):
        ref = out["reference_points"]
        reg = head.reg_branches[i](captured[i])
        centre = (reg[..., [0, 1, 4]] + inverse_sigmoid(ref)).sigmoid()
        # Layer i's box uses the reference point it sampled at (before its own refinement).
        assert torch.allclose(out["box_code"][..., [0, 1, 4]], centre * (hi - lo) + lo, atol=1e-4)
        assert torch.allclose(out["box_code"][..., [2, 3, 5, 6, 7, 8, 9]], reg[..., [2, 3, 5, 6, 7, 8, 9]])
        if i + 1 < len(outs):
            nxt = outs[i + 1]["reference_points"]
            assert torch.allclose(nxt, centre, atol=1e-6)
            assert not nxt.requires_grad


def test_reference_points_are_detached_between_layers():
    gen = torch.Generator().manual_seed(5)
    head = Detr3DHead(num_queries=20, embed_dims=16, num_layers=2)
    outs = head(_feats(gen, 16), _rig(), IMAGE_SIZE)
    outs[1]["box_code"].sum().backward()
    # Layer 0's branches reach layer 1's box only through the (detached) reference points.
    for branch in (head.reg_branches[0], head.cls_branches[0]):
        assert all(p.grad is None for p in branch.parameters())
    assert head.layers[0].ffn[0].weight.grad is not None  # the content path still trains layer 0
    head.zero_grad(set_to_none=True)
    outs = head(_feats(gen, 16), _rig(), IMAGE_SIZE)
    outs[0]["box_code"].sum().backward()
    assert head.reference_points.weight.grad.abs().sum() > 0  # the priors train through layer 0


def test_fused_and_reference_sampler_agree_with_gradients():
    gen = torch.Generator().manual_seed(6)
    heads = {}
    for name, sampler in (("fused", None), ("reference", detr3d_ops.reference.feature_sampling)):
        torch.manual_seed(0)
        heads[name] = Detr3DHead(num_queries=20, embed_dims=16, num_layers=2, sampler=sampler).double().eval()
    _perturb(heads["fused"], gen)
    heads["reference"].load_state_dict(heads["fused"].state_dict())
    assert heads["fused"].layers[0].cross_attn.sampler is detr3d_ops.feature_sampling
    feats0 = _feats(gen, 16, dtype=torch.float64)
    rig = _rig(dtype=torch.float64)
    results = {}
    for name, head in heads.items():
        feats = [f.clone().requires_grad_(True) for f in feats0]
        outs = head(feats, rig, IMAGE_SIZE)
        loss = sum((o["cls_logits"].sin().sum() + o["box_code"].cos().sum()) for o in outs)
        loss.backward()
        results[name] = (outs, [f.grad for f in feats], {k: p.grad for k, p in head.named_parameters()})
    (outs_f, gf_f, gp_f), (outs_r, gf_r, gp_r) = results["fused"], results["reference"]
    for a, b in zip(outs_f, outs_r, strict=True):
        for key in a:
            assert torch.allclose(a[key], b[key], atol=1e-9), key
    for a, b in zip(gf_f, gf_r, strict=True):
        assert torch.allclose(a, b, atol=1e-9)
    assert gp_f.keys() == gp_r.keys()
    for key, g in gp_f.items():
        assert torch.allclose(g, gp_r[key], atol=1e-8), key
    assert gp_f["reference_points.weight"].abs().sum() > 0  # the op's gradient wrt the points is used


def test_set_sampler_swaps_every_layer():
    head = Detr3DHead(num_queries=4, embed_dims=16, num_layers=2)
    head.set_sampler(detr3d_ops.reference.feature_sampling)
    assert all(layer.cross_attn.sampler is detr3d_ops.reference.feature_sampling for layer in head.layers)
    head.set_sampler(None)
    assert all(layer.cross_attn.sampler is detr3d_ops.feature_sampling for layer in head.layers)


def test_argument_checks():
    gen = torch.Generator().manual_seed(7)
    head = Detr3DHead(num_queries=4, embed_dims=16, num_layers=1)
    feats = _feats(gen, 16)
    with pytest.raises(ValueError, match="4 tensors"):
        head(feats[:3], _rig(), IMAGE_SIZE)
    with pytest.raises(ValueError, match="N=6"):
        head([f[:, :5] for f in feats], _rig()[:, :5], IMAGE_SIZE)
    with pytest.raises(ValueError, match="C=16"):
        head([f[:, :, :8] for f in feats], _rig(), IMAGE_SIZE)
    with pytest.raises(ValueError, match="lidar2img"):
        head(feats, _rig()[0], IMAGE_SIZE)
    with pytest.raises(ValueError, match="pc_range"):
        Detr3DHead(pc_range=(0, 0, 0, 1, 1))
    for huge in (10**400, -(10**5000)):  # no OverflowError, and not hundreds of digits in the message
        with pytest.raises(
            ValueError, match=r"pc_range: expected .*, got \(0, 0, 0, 1, 1, (an|a negative) int of magnitude"
        ):
            Detr3DHead(pc_range=(0, 0, 0, 1, 1, huge))
    with pytest.raises(ValueError, match="finite"):
        Detr3DHead(pc_range=(0, 0, 0, 1, 1, math.inf))
    with pytest.raises(ValueError, match="num_heads"):
        DecoderLayer(Detr3DCrossAttention(embed_dims=12), num_heads=8)
