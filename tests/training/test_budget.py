"""The schedule fitted to a time budget, with scripted clocks instead of measured ones: the step-time probe
(`seconds_per_step`), the fitted length (`fitted_total_steps`: a resumed run, rounding, the budget already
spent, the slowest rank), the fit before training (`run_training`) and the refits while training (`train`),
with the learning rate following the refitted length at every step."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
import types

import pytest
import torch
from torch import nn
from training_checks import read_log  # tests/ is on sys.path

from detr3d.config import CONFIG_NAME, load_config
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.training import budget, loop, run
from detr3d.training.budget import fitted_total_steps, seconds_per_step
from detr3d.training.loop import train

SCALE = 0.035  # 56 x 32 images, padded to 64 x 32


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def one_sample() -> list[dict]:
    """One rendered training sample as a one-element dataset (rendered once, not at every step)."""
    return [SyntheticNuScenes("train", num_samples=1, image_scale=SCALE)[0]]


def _clock(timestamps) -> types.SimpleNamespace:
    """A stand-in for the ``time`` module whose ``perf_counter`` returns ``timestamps`` in turn."""
    return types.SimpleNamespace(perf_counter=iter(timestamps).__next__, time=time.time)


class _OutputsAsParameters(nn.Module):
    """A stand-in detector whose one decoder layer's outputs are parameters: a training step of the real
    loop (matching, losses, AdamW, the scheduler) in about a millisecond."""

    def __init__(self, num_queries: int = 8) -> None:
        super().__init__()
        self.cls_logits = nn.Parameter(torch.zeros(num_queries, 10))
        self.box_code = nn.Parameter(torch.zeros(num_queries, 10))

    def forward(self, images, lidar2img, image_size):
        batch = images.shape[0]
        return [
            {
                "cls_logits": self.cls_logits.expand(batch, -1, -1),
                "box_code": self.box_code.expand(batch, -1, -1),
            }
        ]


# --------------------------------------------------------------------------------- the step-time probe


def test_seconds_per_step_is_the_median_after_a_warm_up_step(monkeypatch, one_sample):
    # Every probe step reads the clock at its start and end: steps of 10 (warm-up), 1, 5 and 2 seconds.
    # The median of the three after the warm-up is 2; with the warm-up it would be 3.5, the mean 2.67.
    # The clock has exactly 8 readings, so a probe of more than 1 + 3 steps fails too.
    monkeypatch.setattr(budget, "time", _clock([0.0, 10.0, 10.0, 11.0, 11.0, 16.0, 16.0, 18.0]))
    model = _OutputsAsParameters().eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    assert seconds_per_step(model, one_sample, steps=3) == 2.0
    # The probe trains a copy: the model's weights and mode are left alone.
    assert not model.training
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key


# ------------------------------------------------------------------------------------ the fitted length


@pytest.mark.parametrize(
    ("step", "session_steps", "session_s", "budget_s", "expected"),
    [
        # 10 steps of 0.5 s: 15 s left, 30 more steps.
        (10, 10, 5.0, 20.0, 40),
        # A resumed run at step 110 that took 5 s for its 10 steps: 30 more, counted from the global step.
        (110, 10, 5.0, 20.0, 140),
        # 30.8 steps' time left: 30 more (a 31st would end past the budget), not 31 (rounded).
        (10, 10, 5.0, 20.4, 40),
        # The budget exactly spent or overrun: one more step, so the loop ends on the budget, not on the
        # schedule, and the schedule is never shorter than the steps already taken.
        (10, 10, 20.0, 20.0, 11),
        (10, 10, 25.0, 20.0, 11),
    ],
)
def test_fitted_total_steps(step, session_steps, session_s, budget_s, expected):
    assert fitted_total_steps(step, session_steps, session_s, budget_s) == expected


@pytest.mark.parametrize(("other_rank_s", "expected"), [(1.0, 25), (0.25, 40)])
def test_fitted_total_steps_takes_the_slowest_rank(monkeypatch, other_rank_s, expected):
    # This rank: 10 steps in 5 s (0.5 s each), 15 s of a 20 s budget left. Another rank at 1 s per step
    # (every rank waits for it in the all-reduce) leaves 15 steps; a faster one changes nothing.
    reduced = []

    def all_reduce_max(value):
        reduced.append(value)
        return max(value, other_rank_s)

    monkeypatch.setattr(budget.distributed, "all_reduce_max", all_reduce_max)
    assert fitted_total_steps(10, 10, 5.0, 20.0) == expected
    assert reduced == [0.5]  # the per-step time is what the ranks agree on


# ------------------------------------------------------------------------------- the fit before training


def _tiny_run_config(tmp_path, *overrides: str):
    """The demo config, tiny, with a 10 s budget and the schedule fitted to it."""
    base = [
        f"run.out={json.dumps(str(tmp_path))}",
        "run.time_budget_s=10.0",
        f"data.image_scale={SCALE}",
        "data.num_samples=1",
        "model.num_queries=8",
        "model.num_proposals=4",
        "model.num_layers=1",
        "model.embed_dims=32",
    ]
    return load_config("demo", [*base, *overrides])


@pytest.fixture
def fake_training(monkeypatch):
    """`run_training` with the probe and the loop replaced by recorders: the probe answers 0.25 s per step,
    the loop returns at once and reports a refitted total of 77 steps."""
    calls = {"probe": [], "train": []}

    def probe(model, dataset, batch_size=1, steps=3, precision="float32", augmentation=None):
        calls["probe"].append({"batch_size": batch_size, "precision": precision})
        return 0.25

    def fake_train(model, dataset, cfg, out, **kwargs):
        calls["train"].append({"cfg": dataclasses.replace(cfg), **kwargs})
        return {"step": 3, "total_steps": 77, "reason": "time_budget", "checkpoint": str(out)}

    monkeypatch.setattr(run, "seconds_per_step", probe)
    monkeypatch.setattr(run, "train", fake_train)
    return calls


def test_run_training_fits_the_schedule_to_the_budget_with_the_runs_precision(tmp_path, fake_training):
    config = _tiny_run_config(tmp_path, "train.precision=bfloat16", "train.batch_size=2")
    _, _, resolved = run.run_training(config, quiet=True)
    # The probe measures steps as they will run: bfloat16 on a CPU without native bfloat16 is ~6x slower.
    assert fake_training["probe"] == [{"batch_size": 2, "precision": "bfloat16"}]
    (call,) = fake_training["train"]
    assert call["cfg"].total_steps == 40  # 10 s / 0.25 s
    assert call["time_budget_s"] == 10.0 and call["fit_schedule_to_budget"] is True
    # The schedule as run (the loop's refit) is what the run's config.json and the returned config record.
    assert resolved.train.total_steps == 77
    assert json.loads((tmp_path / CONFIG_NAME).read_text())["train"]["total_steps"] == 77


@pytest.mark.parametrize(("budget_s", "expected"), [(10.2, 40), (0.1, 1)])  # 40.8 and 0.4 steps
def test_run_training_rounds_the_fit_down_to_at_least_one_step(tmp_path, fake_training, budget_s, expected):
    run.run_training(_tiny_run_config(tmp_path, f"run.time_budget_s={budget_s}"), quiet=True)
    assert fake_training["train"][0]["cfg"].total_steps == expected


def test_run_training_fits_nothing_on_resume_or_without_the_switch(tmp_path, fake_training):
    config = _tiny_run_config(tmp_path, "train.total_steps=123")
    run.run_training(config, resume=True, quiet=True)
    run.run_training(
        dataclasses.replace(config, run=dataclasses.replace(config.run, fit_schedule_to_budget=False))
    )
    assert fake_training["probe"] == []  # a resumed run keeps the schedule of its config.json
    for call in fake_training["train"]:
        assert call["cfg"].total_steps == 123
        assert call["fit_schedule_to_budget"] is False and call["time_budget_s"] == 10.0


# ------------------------------------------------------------------------------ the refits while training


def _cosine_warmup(step: int, total: int, warmup: int, warmup_ratio: float, min_ratio: float) -> float:
    """mmcv's CosineAnnealing with linear warm-up, written from its definition (not from detr3d)."""
    progress = min(step, total) / total
    factor = min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    if step < warmup:
        factor *= 1 - (1 - step / warmup) * (1 - warmup_ratio)
    return factor


def test_training_refits_the_schedule_and_the_lr_follows_it(monkeypatch, tmp_path, one_sample):
    # Every step takes 0.5 s on the scripted clock. After the first refit (10 steps, 5 s of an 8 s budget)
    # the schedule is 10 + 6 = 16 steps instead of the configured 1000, and training ends with it.
    monkeypatch.setattr(loop, "time", _clock(itertools.count(0.0, 0.5)))  # read at start and end
    cfg = load_config("demo").train
    cfg = dataclasses.replace(cfg, total_steps=1000, warmup_steps=4, log_every=1, progress=False)
    summary = train(
        _OutputsAsParameters(), one_sample, cfg, tmp_path, time_budget_s=8.0, fit_schedule_to_budget=True
    )
    assert (summary["step"], summary["total_steps"], summary["reason"]) == (16, 16, "completed")
    assert summary["train_s"] == 8.0
    lrs = [r["lr"] for r in read_log(tmp_path) if r["event"] == "train"]
    expected = [
        cfg.lr * _cosine_warmup(k, 1000 if k < 10 else 16, 4, cfg.warmup_ratio, cfg.min_lr_ratio)
        for k in range(16)
    ]
    assert lrs == pytest.approx(expected, rel=1e-9)
    assert lrs[-1] < 0.02 * cfg.lr  # the cosine has annealed by the budget's end
    ckpt = torch.load(tmp_path / "last.pth", weights_only=True)
    assert ckpt["train_config"]["total_steps"] == 16  # a resumed run continues the refitted schedule
