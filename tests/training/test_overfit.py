"""Learning, measured by the detection metric: the demo's network at a size CI can afford, trained by the
package's loop on one embedded training sample, reaches a stated mAP and car AP@2m on that sample under the
package's nuScenes metric (`detr3d.evaluation`, equal to the devkit's: tests/evaluation/test_metric.py).

The size: 50 learned + 30 proposal queries, 2 decoder layers, 64 dims, 56x32 images (scale 0.035), and the
ResNet-18 kept at its random initialisation (``frozen_stages=4``); the FPN, the dense head and its
proposals and the decoder learn. Freezing the backbone makes a step about 3x cheaper (AdamW over the
ResNet's 11M parameters and its backward were two thirds of a step); that gradients reach a trainable
backbone is tests/models/test_detector.py's job. The demo's optimiser settings otherwise: AdamW lr 1e-3,
float32, no augmentation, here 10 warm-up steps and 100 steps in all.

Measured (100 steps, 1 thread): model seeds 0, 4, 5, 6, 7 reached mAP 0.415, 0.593, 0.514, 0.593, 0.514,
all with car AP@2m 0.989; seed 0, the one tested, is the lowest. The thresholds leave a margin below that.
The sample holds 19 boxes of 8 classes (4 cars); the two classes it lacks keep mAP below 0.8.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from demo_config import demo_model  # tests/ is on sys.path

from detr3d.config import load_config
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.evaluation.inference import evaluate_model
from detr3d.models import build_model
from detr3d.training.loop import train

STEPS = 100
MIN_MAP = 0.30
MIN_CAR_AP_2M = 0.80
SCALE = 0.035


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.slow]  # tests/conftest.py


def test_overfitting_one_sample_reaches_the_stated_map(tmp_path):
    data = [SyntheticNuScenes("train", num_samples=1, image_scale=SCALE)[0]]  # rendered once
    torch.manual_seed(0)
    model = build_model(
        demo_model(num_queries=50, num_proposals=30, num_layers=2, embed_dims=64, frozen_stages=4)
    )
    before = evaluate_model(model, data)
    cfg = dataclasses.replace(
        load_config("demo").train,
        total_steps=STEPS,
        warmup_steps=10,
        log_every=STEPS,
        checkpoint_every=STEPS,
        progress=False,
    )
    assert cfg.precision == "float32" and not (cfg.photometric or cfg.grid_mask)
    summary = train(model, data, cfg, tmp_path)
    assert summary["step"] == STEPS
    after = evaluate_model(model, data)
    car_ap_2m = after["per_class"]["car"]["AP@2.0"]
    assert before["mAP"] < 0.05  # the untrained network finds nothing: the metric measures the training
    assert after["mAP"] >= MIN_MAP, (after["mAP"], car_ap_2m)
    assert car_ap_2m >= MIN_CAR_AP_2M, (after["mAP"], car_ap_2m)
