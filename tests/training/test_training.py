"""Training: schedule, optimiser groups, crash-safe checkpoints, exact resume, NaN stop,
prediction/ground-truth dicts, and the training augmentation (GridMask, photometric distortion)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path
from torch import nn
from training_checks import assert_same_moments, assert_same_training  # tests/ is on sys.path

from detr3d.config import TrainConfig
from detr3d.datasets.sample import collate
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.datasets.transforms import GridMask, PhotoMetricDistortion, TrainAugmentation
from detr3d.evaluation.inference import cameras_seeing, ground_truth, predict
from detr3d.models import build_model
from detr3d.models.backbone import ResNet
from detr3d.training import checkpoint
from detr3d.training.checkpoint import load_checkpoint, save_checkpoint
from detr3d.training.loop import train
from detr3d.training.optim import build_optimizer, build_scheduler, lr_at
from detr3d.training.step import NonFiniteLossError

# Dropout on (the demo has none): a resume must then also restore the RNG stream for the steps to continue
# as in a straight run, and the moments' noise tolerances below were measured so.
TINY = demo_model(num_queries=20, num_layers=2, embed_dims=32, dropout=0.1)
SCALE = 0.04  # 64 x 36 images, padded to 64 x 64


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def tiny_data():
    return SyntheticNuScenes("train", num_samples=3, image_scale=SCALE)


def _tiny_model(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return build_model(TINY)


def _cfg(**kw) -> TrainConfig:
    values = dict(total_steps=5, warmup_steps=2, log_every=1, checkpoint_every=100, progress=False)
    values.update(kw)
    return TrainConfig(**values)


# ------------------------------------------------------------------------------------ lr and optimiser


def test_lr_schedule_warmup_then_cosine():
    cfg = TrainConfig(total_steps=1000, warmup_steps=100, min_lr_ratio=1e-3)
    factors = np.array([lr_at(s, cfg) for s in range(1200)])
    assert factors[0] == pytest.approx(1 / 3)
    assert np.all(np.diff(factors[:100]) > 0)  # warm-up rises
    cosine = lambda s: 1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * s / 1000))  # noqa: E731
    assert factors[100] == pytest.approx(cosine(100))
    assert np.all(np.diff(factors[100:1000]) < 0)  # then anneals
    assert factors[500] == pytest.approx(0.5 * (1 + 1e-3))
    assert factors[1000] == pytest.approx(1e-3)
    assert np.all(factors[1000:] == factors[1000])


def test_scheduler_drives_every_group():
    model = nn.Module()
    model.backbone, model.head = nn.Linear(2, 2), nn.Linear(2, 2)
    cfg = TrainConfig(lr=1e-3, total_steps=20, warmup_steps=5)
    opt = build_optimizer(model, cfg)
    sched = build_scheduler(opt, cfg)
    for step in range(25):
        rest, backbone = (g["lr"] for g in opt.param_groups)
        assert rest == pytest.approx(1e-3 * lr_at(step, cfg))
        assert backbone == pytest.approx(1e-4 * lr_at(step, cfg))
        opt.step()
        sched.step()


def test_optimizer_groups_backbone_at_tenth_and_only_trainable():
    model = nn.Module()
    model.backbone = ResNet(18, frozen_stages=1)
    model.head = nn.Linear(4, 4)
    opt = build_optimizer(model, TrainConfig(lr=2e-4, weight_decay=0.01))
    assert isinstance(opt, torch.optim.AdamW)
    groups = {g["name"]: g for g in opt.param_groups}
    assert groups["rest"]["lr"] == pytest.approx(2e-4)
    assert groups["backbone"]["lr"] == pytest.approx(2e-5)
    assert all(g["weight_decay"] == 0.01 for g in opt.param_groups)
    trainable_bb = {id(p) for p in model.backbone.parameters() if p.requires_grad}
    assert {id(p) for p in groups["backbone"]["params"]} == trainable_bb
    assert {id(p) for p in groups["rest"]["params"]} == {id(p) for p in model.head.parameters()}
    frozen = {id(p) for p in model.backbone.layer1.parameters()} | {id(model.backbone.conv1.weight)}
    assert not frozen & {id(p) for g in opt.param_groups for p in g["params"]}


# ------------------------------------------------------------------------------------------ checkpoints


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "last.pth"
    good = {"format": checkpoint.CHECKPOINT_FORMAT, "model": {"w": torch.ones(3)}, "step": 1}
    save_checkpoint(good, path)

    def crash(payload, f):
        f.write(b"PK\x03\x04 half a zip")  # part of the new file reaches the disk, then the process dies
        raise OSError("simulated crash during write")

    monkeypatch.setattr(checkpoint, "_write_payload", crash)
    with pytest.raises(OSError, match="simulated crash"):
        save_checkpoint({**good, "step": 2, "model": {"w": torch.zeros(3)}}, path)
    loaded = load_checkpoint(path)
    assert loaded["step"] == 1 and torch.equal(loaded["model"]["w"], torch.ones(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pth"]  # no temp file left behind


def test_load_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="missing.pth"):
        load_checkpoint(tmp_path / "missing.pth")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(checkpoint.CheckpointError, match="bad.pth"):
        load_checkpoint(bad)
    other = tmp_path / "other.pth"
    torch.save({"weights": torch.ones(1)}, other)
    with pytest.raises(checkpoint.CheckpointError, match="not a detr3d"):
        load_checkpoint(other)


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path, tiny_data):
    cfg = _cfg()
    straight = _tiny_model()
    initial = {k: v.clone() for k, v in straight.state_dict().items()}
    train(straight, tiny_data, cfg, tmp_path / "a", model_config=TINY)

    first = _tiny_model()
    summary = train(first, tiny_data, cfg, tmp_path / "b", callback=lambda info: info["step"] == 3)
    assert summary["reason"] == "callback" and summary["step"] == 3
    ckpt = load_checkpoint(tmp_path / "b" / "last.pth")  # weights_only=True
    assert ckpt["step"] == 3 and ckpt["scheduler"]["last_epoch"] == 3
    assert ckpt["train_config"] == cfg.__dict__

    resumed = _tiny_model(seed=123)  # different init: everything must come from the checkpoint
    torch.manual_seed(999)  # and the RNG state too
    summary = train(resumed, tiny_data, cfg, tmp_path / "b", resume=True)
    assert summary["step"] == 5 and summary["reason"] == "completed"
    # Not bitwise: identical runs differ by BLAS alignment noise amplified by Adam (tests/training_checks.py).
    assert_same_training(resumed.state_dict(), straight.state_dict(), initial)
    # Resuming from a fresh optimiser (Adam moments lost) is what this must tell apart from a good resume.
    lost = _tiny_model()
    train(lost, tiny_data, dataclasses.replace(cfg, total_steps=3), tmp_path / "d")
    fresh = dict(load_checkpoint(tmp_path / "d" / "last.pth"))
    fresh["optimizer"] = build_optimizer(lost, cfg).state_dict()
    save_checkpoint(fresh, tmp_path / "d" / "last.pth")
    train(lost, tiny_data, cfg, tmp_path / "d", resume=True)
    with pytest.raises(AssertionError, match="updates differ"):
        assert_same_training(lost.state_dict(), straight.state_dict(), initial)
    opt_a = load_checkpoint(tmp_path / "a" / "last.pth")["optimizer"]
    opt_b = load_checkpoint(tmp_path / "b" / "last.pth")["optimizer"]
    assert [g["lr"] for g in opt_a["param_groups"]] == pytest.approx([g["lr"] for g in opt_b["param_groups"]])
    assert_same_moments(opt_b["state"], opt_a["state"], 0.05)  # carried over, to the parameters' noise
    for key in opt_a["state"]:
        assert float(opt_a["state"][key]["step"]) == float(opt_b["state"][key]["step"]) == 5
    log = (tmp_path / "b" / "log.jsonl").read_text().splitlines()
    assert '"event": "resume"' in log[-4] or any('"event": "resume"' in line for line in log)


@pytest.mark.slow
def test_nan_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, tiny_data):
    model = _tiny_model()

    def poison(info):
        if info["step"] == 2:
            with torch.no_grad():
                info["model"].head.cls_branches[-1][-1].bias.fill_(float("nan"))

    with pytest.raises(NonFiniteLossError, match=r"non-finite .* at step 2.*last good checkpoint .*step 2"):
        train(model, tiny_data, _cfg(checkpoint_every=1), tmp_path, callback=poison)
    ckpt = load_checkpoint(tmp_path / "last.pth")
    assert ckpt["step"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


@pytest.mark.slow
def test_time_budget_stops_cleanly(tmp_path, tiny_data):
    summary = train(_tiny_model(), tiny_data, _cfg(total_steps=1000), tmp_path, time_budget_s=0.0)
    assert summary["reason"] == "time_budget" and summary["step"] <= 1
    assert load_checkpoint(tmp_path / "last.pth")["step"] == summary["step"]


# ------------------------------------------------------------------------------- predictions and gt


def test_predict_and_ground_truth_frames(tiny_data):
    model = _tiny_model().eval()
    data = SyntheticNuScenes("val", num_samples=2, image_scale=SCALE)
    lidar = predict(model, data, frame="lidar", max_num=7)
    world = predict(model, data, frame="global", max_num=7)
    sample = data[0]
    token = sample["meta"]["sample_token"]
    assert list(lidar) == list(world) and len(lidar[token]) == 7
    lidar2global = sample["meta"]["ego2global"] @ sample["meta"]["lidar2ego"]
    centre = np.append(lidar[token][0]["translation"], 1.0)
    np.testing.assert_allclose((lidar2global @ centre)[:3], world[token][0]["translation"], atol=1e-3)
    assert "ego_translation" in lidar[token][0] and "ego_translation" not in world[token][0]

    gt = ground_truth(data)
    boxes = sample["gt_boxes"].numpy()
    assert len(gt[token]) == len(boxes)
    np.testing.assert_allclose([d["translation"] for d in gt[token]], boxes[:, :3], atol=1e-5)
    assert [d["num_pts"] for d in gt[token]] == sample["meta"]["num_pts"].tolist()
    ego = np.linalg.inv(sample["meta"]["lidar2ego"])[:3, 3]
    np.testing.assert_allclose(gt[token][0]["ego_translation"], ego, atol=1e-9)


def test_cameras_seeing_counts_cameras_in_front_and_inside():
    k = np.array([[100.0, 0, 50, 0], [0, 100.0, 25, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])  # a second camera looking the other way (-z)
    mats = np.stack([k, k @ flip])
    pts = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, -10.0], [100.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(cameras_seeing(pts, mats, (50, 100)), [1, 1, 0, 0])
    np.testing.assert_array_equal(cameras_seeing(pts[:1], np.stack([k, k]), (50, 100)), [2])


# ------------------------------------------------------------------------------------- augmentation


def test_gridmask_statistics_and_determinism():
    gm = GridMask(prob=1.0)
    masks = gm.masks(400, 128, 224, torch.Generator().manual_seed(0))
    assert set(masks.unique().tolist()) <= {0.0, 1.0}
    zeroed = 1 - masks.mean().item()
    assert 0.18 < zeroed < 0.30  # mode 1 zeroes the (d - l)^2 squares: about (1 - ratio)^2 = 0.25
    assert 0.1 < 1 - GridMask().masks(400, 128, 224, torch.Generator().manual_seed(0)).mean().item() < 0.22
    applied = (masks.flatten(1).min(dim=1).values == 0).float().mean().item()
    assert applied == 1.0
    again = gm.masks(400, 128, 224, torch.Generator().manual_seed(0))
    assert torch.equal(masks, again)
    assert not torch.equal(masks, gm.masks(400, 128, 224, torch.Generator().manual_seed(1)))
    inverse = GridMask(prob=1.0, mode=0).masks(400, 128, 224, torch.Generator().manual_seed(0))
    assert torch.equal(inverse, 1 - masks)
    sometimes = GridMask(prob=0.7).masks(2000, 32, 32, torch.Generator().manual_seed(0))
    assert 0.65 < (sometimes.flatten(1).min(dim=1).values == 0).float().mean().item() < 0.75


def test_gridmask_applies_per_image_and_zeroes_masked_pixels():
    images = torch.randn(2, 6, 3, 64, 96)
    out = GridMask(prob=1.0)(images, torch.Generator().manual_seed(3))
    masked = out == 0
    assert torch.equal(masked[:, :, 0], masked[:, :, 1])  # one mask for all channels of an image
    assert not torch.equal(masked[0, 0, 0], masked[0, 1, 0])  # but a fresh one per camera
    torch.testing.assert_close(out[~masked], images[~masked])


def test_photometric_keeps_padding_and_is_deterministic():
    data = SyntheticNuScenes("train", num_samples=1, image_scale=SCALE)
    batch = collate([data[0]])
    h, w = batch["meta"][0]["image_size_unpadded"]
    pmd = PhotoMetricDistortion()
    out = pmd(batch["images"], torch.Generator().manual_seed(0), valid_size=(h, w))
    assert torch.equal(out, pmd(batch["images"], torch.Generator().manual_seed(0), valid_size=(h, w)))
    assert torch.all(out[..., h:, :] == 0)
    raw = out[..., :h, :w] * pmd.std.view(3, 1, 1) + pmd.mean.view(3, 1, 1)
    assert raw.min() >= -1e-3 and raw.max() <= 255 + 1e-3
    assert (out - batch["images"]).abs().mean() > 0.01
    identity = PhotoMetricDistortion(0.0, (1.0, 1.0), (1.0, 1.0), 0.0)
    same = identity(batch["images"], torch.Generator().manual_seed(0), valid_size=(h, w))
    torch.testing.assert_close(same, batch["images"], atol=1e-4, rtol=0)
    augmented = TrainAugmentation.default()(batch, torch.Generator().manual_seed(0))
    assert augmented["images"].shape == batch["images"].shape and augmented["gt_boxes"] is batch["gt_boxes"]


def test_the_optimizer_is_fused_adamw_as_written_from_its_formula():
    """build_optimizer's AdamW (the fused kernel) against AdamW written out (Loshchilov & Hutter,
    decoupled weight decay, bias-corrected moments) on the gradients of real training steps: every
    parameter, channels-last conv weights included, to float rounding."""
    model = _tiny_model()
    cfg = _cfg(lr=1e-3, weight_decay=0.01, backbone_lr_mult=0.5)
    optimizer = build_optimizer(model, cfg)
    assert all(group["fused"] for group in optimizer.param_groups)
    assert any(
        p.dim() == 4 and p.is_contiguous(memory_format=torch.channels_last) and not p.is_contiguous()
        for p in model.parameters()
    )
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    params = [p for group in optimizer.param_groups for p in group["params"]]
    lrs = [group["lr"] for group in optimizer.param_groups for _ in group["params"]]
    expected = [p.detach().double().clone() for p in params]
    m = [torch.zeros_like(e) for e in expected]
    v = [torch.zeros_like(e) for e in expected]
    steps = [0] * len(params)  # AdamW counts the steps of each parameter that had a gradient
    batch = collate([SyntheticNuScenes("train", num_samples=1, image_scale=SCALE)[0]])
    torch.manual_seed(0)
    for _ in range(3):
        outputs = model(batch["images"], batch["lidar2img"], batch["image_size"])
        loss = sum(o["cls_logits"].square().mean() + o["box_code"].square().mean() for o in outputs)
        loss = loss + outputs[-1]["dense_logits"].square().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for i, p in enumerate(params):
            if p.grad is None:
                continue
            g, steps[i] = p.grad.double(), steps[i] + 1
            step = steps[i]
            expected[i] *= 1 - lrs[i] * cfg.weight_decay
            m[i] = beta1 * m[i] + (1 - beta1) * g
            v[i] = beta2 * v[i] + (1 - beta2) * g * g
            m_hat, v_hat = m[i] / (1 - beta1**step), v[i] / (1 - beta2**step)
            expected[i] -= lrs[i] * m_hat / (v_hat.sqrt() + eps)
        optimizer.step()
        for p, e in zip(params, expected, strict=True):
            assert float((p.detach().double() - e).abs().max()) <= 1e-6 * (float(e.abs().max()) + 1.0)
    assert sum(steps) > 2.5 * len(params)  # nearly every parameter was updated at every step
