"""Distributed training under torchrun: two gloo ranks on loopback reach the parameters of one process that
trains on the combined batch; only rank 0 writes; the rank-sharded sample stream partitions the batches."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from training_checks import assert_same_moments, assert_same_training, read_log  # tests/ is on sys.path

from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.training import distributed
from detr3d.training.stream import SampleStream

TINY = ["--image-scale", "0.04", "--layers", "2", "--queries", "30", "--depth", "18", "--embed-dims", "32"]
NUM_SAMPLES = 3  # the first step's two samples have 20 and 19 boxes: a per-rank normaliser would show
# Per-rank BatchNorm statistics and per-rank dropout masks differ from a combined batch by design (as in
# any DDP job without SyncBatchNorm), so the equivalence is checked with frozen BN and no dropout.
EXACT = ["--set", 'model.norm="frozen"', "--set", "model.norm_eval=true", "--set", "model.dropout=0.0"]
STEPS = 3
# Parameters after STEPS steps are compared by their updates (tests/training_checks.py), within its default
# 10% per tensor and 5% overall: measured 6e-5 and 3e-5 (three runs alike); an earlier measurement found 2.3%
# and 1.4% (rounding noise that Adam amplifies); samples assigned to the wrong rank give ~80%. The first step's
# Adam moments and the losses carry no such amplification (measured: 1.1e-6 and 1e-7).
MOMENTS_RTOL = 1e-4
LOSS_RTOL = 1e-4


def _take(stream: SampleStream, count: int) -> list[int]:
    it = iter(stream)
    return [next(it) for _ in range(count)]


@pytest.mark.parametrize("world_size,batch_size,start", [(2, 1, 0), (2, 2, 0), (3, 2, 12), (2, 3, 7 * 6)])
def test_sample_stream_ranks_together_give_the_combined_batches(world_size, batch_size, start):
    steps = 9  # crosses an epoch boundary of the 10-sample dataset
    combined = _take(
        SampleStream(10, 5, start, 0, 1, batch_size * world_size), steps * batch_size * world_size
    )
    per_rank = [
        _take(SampleStream(10, 5, start, r, world_size, batch_size), steps * batch_size)
        for r in range(world_size)
    ]
    for s in range(steps):
        expected = combined[s * batch_size * world_size : (s + 1) * batch_size * world_size]
        got = [i for r in range(world_size) for i in per_rank[r][s * batch_size : (s + 1) * batch_size]]
        assert got == expected


def test_sample_stream_rejects_a_bad_rank():
    with pytest.raises(ValueError, match="rank"):
        SampleStream(10, 0, 0, 2, 2, 1)


def test_single_process_context_and_reductions_are_identities():
    assert distributed.context() == distributed.DistContext()
    assert distributed.context().is_main and not distributed.context().enabled
    value = torch.tensor(3.0)
    assert distributed.all_reduce_mean(value) is value
    assert distributed.all_reduce_max(True) == 1.0


def test_bad_environment_is_reported(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(ValueError, match="WORLD_SIZE"):
        distributed.init_from_env()
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "5")
    with pytest.raises(ValueError, match="RANK"):
        distributed.init_from_env()


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1", GLOO_SOCKET_IFNAME="lo")
    env.pop("WORLD_SIZE", None)
    return env


def _resume_args(out: Path, steps: int) -> list[str]:
    return ["train", "--out", str(out), "--resume", "--steps", str(steps), "--quiet", "--threads", "1"]


def _train_args(out: Path, batch_size: int, steps: int) -> list[str]:
    return [
        "train",
        "--config",
        "demo",
        *EXACT,
        "--out",
        str(out),
        "--steps",
        str(steps),
        "--batch-size",
        str(batch_size),
        "--num-samples",
        str(NUM_SAMPLES),
        "--warmup-steps",
        "1",
        "--lr",
        "1e-3",
        "--log-every",
        "1",
        "--no-augment",
        "--quiet",
        "--threads",
        "1",
        *TINY,
    ]


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{cmd}\nstdout:\n{done.stdout}\nstderr:\n{done.stderr}"
    return done


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two-rank and one-process run directories after step 1 (checkpoint copies) and after ``--resume`` to
    step 3, and torchrun's stdout of the resumed run."""
    root = tmp_path_factory.mktemp("ddp")
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    stdout = ""
    for name, launcher, batch_size in (("ddp", torchrun, 1), ("single", [sys.executable], 2)):
        run = root / name
        _run([*launcher, "-m", "detr3d", *_train_args(run, batch_size, steps=1)], root)
        shutil.copy(run / "last.pth", root / f"{name}_step1.pth")
        done = _run([*launcher, "-m", "detr3d", *_resume_args(run, STEPS)], root)
        stdout = stdout or done.stdout
    return root, stdout


@pytest.mark.slow
def test_first_step_gradients_equal_those_of_the_combined_batch(runs):
    # Adam's moments after one step are 0.1 x the gradient and 0.001 x its square: a normaliser not reduced
    # over ranks (here a 2.5% error) or samples split wrongly between ranks show here, while Adam's updates
    # are nearly scale-free.
    root, _ = runs
    dataset = SyntheticNuScenes("train", num_samples=NUM_SAMPLES, image_scale=0.04)
    first = _take(SampleStream(NUM_SAMPLES, 0, 0), 2)
    assert len({len(dataset[i]["gt_labels"]) for i in first}) == 2  # else the normaliser is not tested
    ddp, single = (torch.load(root / f"{n}_step1.pth", weights_only=True) for n in ("ddp", "single"))
    assert ddp["step"] == single["step"] == 1 and ddp["samples_seen"] == single["samples_seen"] == 2
    assert len(single["optimizer"]["state"]) > 50
    assert_same_moments(ddp["optimizer"]["state"], single["optimizer"]["state"], MOMENTS_RTOL)


@pytest.mark.slow
def test_two_ranks_match_one_process_with_the_combined_batch(runs):
    root, _ = runs
    ddp, single = (torch.load(root / n / "last.pth", weights_only=True) for n in ("ddp", "single"))
    assert ddp["step"] == single["step"] == STEPS
    assert ddp["samples_seen"] == single["samples_seen"] == 2 * STEPS
    assert ddp["model"].keys() == single["model"].keys()
    assert_same_training(ddp["model"], single["model"], _initial_state())
    losses = [[r["loss"] for r in read_log(root / n) if r["event"] == "train"] for n in ("ddp", "single")]
    assert len(losses[0]) == STEPS
    torch.testing.assert_close(torch.tensor(losses[0]), torch.tensor(losses[1]), rtol=LOSS_RTOL, atol=0)


@pytest.mark.slow
def test_only_rank_zero_writes_and_prints(runs):
    root, stdout = runs
    assert sorted(p.name for p in (root / "ddp").iterdir()) == ["config.json", "last.pth", "log.jsonl"]
    events = [r["event"] for r in read_log(root / "ddp")]
    assert events == ["start", "train", "stop", "resume", *["train"] * (STEPS - 1), "stop"]
    assert stdout.count("samples/s in") == 1


def test_non_train_commands_refuse_torchrun(monkeypatch, capsys):
    from detr3d.cli import main

    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["demo", "--minutes", "0.01"]) == 2
    assert "only 'train' is distributed" in capsys.readouterr().err


def _initial_state() -> dict[str, torch.Tensor]:
    from detr3d.config import load_config
    from detr3d.models import build_model

    conf = load_config("demo", EXACT[1::2])
    cfg = dataclasses.replace(conf.model, depth=18, num_queries=30, num_layers=2, embed_dims=32)
    torch.manual_seed(0)
    return build_model(cfg).state_dict()
