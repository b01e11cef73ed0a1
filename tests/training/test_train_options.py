"""Training options: bfloat16 autocast (the op computes in float32 under it), TensorBoard scalars when the
package is there and a clear error when it is not, and `--resume` after the training process is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import types

import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path
from ops import op_problems as op  # tests/ is on sys.path (pyproject: pythonpath)
from training_checks import read_log  # tests/ is on sys.path

import detr3d_ops
from detr3d.config import TrainConfig
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.models import build_model
from detr3d.training.loop import train
from detr3d.training.optim import lr_at

TINY = demo_model(num_queries=20, num_layers=2, embed_dims=32)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def data():
    return SyntheticNuScenes("train", num_samples=2, image_scale=0.04)


def _cfg(**kw) -> TrainConfig:
    values = dict(
        total_steps=2, warmup_steps=1, log_every=1, progress=False, photometric=False, grid_mask=False
    )
    values.update(kw)
    return TrainConfig(**values)


# ------------------------------------------------------------------------------------------- autocast


def test_op_computes_bfloat16_inputs_in_float32_under_autocast():
    p = op.rig_problem(Q=40, C=8, weights="5d", dtype=torch.float32, seed=3, visible=0.8)
    feats16 = [f.bfloat16().requires_grad_() for f in p.feats]
    weights16 = p.weights.bfloat16().requires_grad_()
    points16 = p.reference_points.bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, mask = detr3d_ops.feature_sampling(
            feats16, points16, p.lidar2img, p.image_size, p.pc_range, weights16
        )
    assert out.dtype == torch.float32
    assert mask.any()
    ref, ref_mask = detr3d_ops.feature_sampling(
        [f.detach().float() for f in feats16],
        points16.float(),
        p.lidar2img,
        p.image_size,
        p.pc_range,
        weights16.detach().float(),
    )
    torch.testing.assert_close(out, ref, rtol=0, atol=0)  # exactly the float32 op on the rounded inputs
    assert torch.equal(mask, ref_mask)
    out.sum().backward()
    assert feats16[0].grad.dtype == torch.bfloat16 and weights16.grad.dtype == torch.bfloat16
    assert feats16[0].grad.abs().sum() > 0


def test_op_refuses_bfloat16_outside_autocast():
    p = op.rig_problem(Q=4, C=8, dtype=torch.float32)
    with pytest.raises(TypeError, match=r"feats\[0\]: expected float32 or float64"):
        detr3d_ops.feature_sampling(
            [f.bfloat16() for f in p.feats], p.reference_points, p.lidar2img, p.image_size, p.pc_range
        )


@pytest.mark.slow
def test_bfloat16_training_keeps_float32_state_and_is_close_to_float32(tmp_path, data):
    results = {}
    for precision in ("float32", "bfloat16"):
        torch.manual_seed(0)
        model = build_model(TINY)
        summary = train(model, data, _cfg(precision=precision, total_steps=1), tmp_path / precision)
        results[precision] = (summary["loss"], model)
        assert all(p.dtype == torch.float32 for p in model.parameters())
        ckpt = torch.load(tmp_path / precision / "last.pth", weights_only=True)
        assert ckpt["train_config"]["precision"] == precision
    loss32, loss16 = results["float32"][0], results["bfloat16"][0]
    assert loss16 == pytest.approx(loss32, rel=0.05)  # bfloat16 has 8 bits of mantissa
    assert loss16 != loss32  # the autocast really ran


def test_precision_is_checked():
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="float16")


# ---------------------------------------------------------------------------------------- tensorboard


class _FakeWriter:
    instances: list[_FakeWriter] = []

    def __init__(self, log_dir: str) -> None:
        self.log_dir, self.scalars, self.closed = log_dir, [], False
        _FakeWriter.instances.append(self)

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        self.scalars.append((tag, value, step))

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True


@pytest.mark.slow
def test_tensorboard_gets_the_logged_scalars(tmp_path, data, monkeypatch):
    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = _FakeWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    _FakeWriter.instances.clear()
    torch.manual_seed(0)
    train(build_model(TINY), data, _cfg(tensorboard=True), tmp_path)
    (writer,) = _FakeWriter.instances
    assert writer.log_dir == str(tmp_path / "tensorboard") and writer.closed
    logged = read_log(tmp_path)
    losses = {r["step"]: r["loss"] for r in logged if r["event"] == "train"}
    assert {(s, v) for tag, v, s in writer.scalars if tag == "train/loss"} == set(losses.items())
    assert {tag for tag, _, _ in writer.scalars} >= {"train/lr", "train/grad_norm", "train/samples_per_s"}


def test_tensorboard_missing_is_a_clear_error(tmp_path, data, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails
    with pytest.raises(ImportError, match="pip install tensorboard"):
        train(build_model(TINY), data, _cfg(tensorboard=True), tmp_path)


# ---------------------------------------------------------------------------------- killed, resumed


@pytest.mark.slow
def test_resume_after_the_process_is_killed(tmp_path):
    out = tmp_path / "run"
    steps, every = 14, 3
    args = [
        *("--out", str(out), "--steps", str(steps), "--checkpoint-every", str(every), "--log-every", "1"),
        *("--num-samples", "2", "--image-scale", "0.04", "--layers", "2", "--queries", "20"),
        *("--embed-dims", "32", "--warmup-steps", "2", "--quiet", "--threads", "1"),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "detr3d", "train", *args], env=env, cwd=tmp_path)
    log = out / "log.jsonl"
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            rows = read_log(log) if log.exists() else []
            if any(r["event"] == "train" and r["step"] >= every + 1 for r in rows):
                break
            time.sleep(0.005)
        assert proc.poll() is None, "training ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    killed_at = max(r["step"] for r in read_log(log))
    ckpt = torch.load(out / "last.pth", weights_only=True)
    saved = ckpt["step"]
    assert saved % every == 0 and every <= saved <= killed_at < steps
    done = subprocess.run(
        [sys.executable, "-m", "detr3d", "train", "--out", str(out), "--resume", "--quiet", "--threads", "1"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    rows = read_log(log)
    resume = next(i for i, r in enumerate(rows) if r["event"] == "resume")
    assert rows[resume]["step"] == saved
    after = [r for r in rows[resume:] if r["event"] == "train"]
    assert [r["step"] for r in after] == list(range(saved + 1, steps + 1))  # the counter continues
    cfg = TrainConfig(**ckpt["train_config"])
    for r in after:  # the schedule continues: the lr of step s is the schedule's, not a restarted one
        assert r["lr"] == pytest.approx(cfg.lr * lr_at(r["step"] - 1, cfg), rel=1e-9)
    final = torch.load(out / "last.pth", weights_only=True)
    assert final["step"] == steps and final["samples_seen"] == steps * cfg.batch_size
    optimizer_steps = {float(s["step"]) for s in final["optimizer"]["state"].values()}
    assert optimizer_steps == {float(steps)}  # Adam's step counts continue from the checkpoint's
