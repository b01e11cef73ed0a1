"""``detr3d predict`` / ``detr3d evaluate`` through an exported graph give the PyTorch model's submission and
metric (issue #26): a checkpoint that detects something (the demo's network, small, its backbone frozen at
random init, overfitted for 100 steps on the first val samples of the embedded dataset, as
tests/training/test_overfit.py does on one training sample), exported with batch 2 and run on 3 val samples
(batches 2 + 1: the last one padded), in onnxruntime and OpenVINO against torch: the same sample tokens,
the same boxes and labels in the same order, scores within 1e-4, and the same mAP / NDS (to 1e-4)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from demo_config import demo_model
from onnx_checks import RUNTIMES

from detr3d.cli import main
from detr3d.config import load_config
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.models.detector import build_model
from detr3d.training.checkpoint import save_model
from detr3d.training.loop import train

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_thread"), pytest.mark.filterwarnings("ignore")]

SCALE = 0.035  # 56 x 32 images, padded to 64 x 32
SAMPLES = 3  # val samples evaluated; the graph's batch 2 leaves a partial last batch
STEPS = 100
BATCH = 2
# The torch mAP must be well above an untrained network's (below 0.05: tests/training/test_overfit.py).
# Measured (seed 0, 1 thread, 2-core AMD EPYC): 0.101 after 60 steps, 0.153 after 100.
MIN_MAP = 0.1


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(checkpoint, graph of batch ``BATCH``, folder): trained on the val samples evaluated (seed 0)."""
    pytest.importorskip("onnxscript")
    folder = tmp_path_factory.mktemp("runtime_eval")
    config = demo_model(num_queries=50, num_proposals=30, num_layers=2, embed_dims=64, frozen_stages=4)
    normalization = config.normalization
    data = SyntheticNuScenes(
        "val", num_samples=SAMPLES, image_scale=SCALE, seed=0, normalization=normalization
    )
    data = [data[i] for i in range(len(data))]  # rendered once
    torch.manual_seed(0)
    model = build_model(config)
    cfg = dataclasses.replace(
        load_config("demo").train,
        total_steps=STEPS,
        warmup_steps=10,
        log_every=STEPS,
        checkpoint_every=STEPS,
        progress=False,
    )
    train(model, data, cfg, folder / "run")
    ckpt = folder / "model.pth"
    save_model(
        model.state_dict(), dataclasses.asdict(config), ckpt, dataset={"image_scale": SCALE, "seed": 0}
    )
    graph = folder / "model.onnx"
    args = ["export", "--checkpoint", str(ckpt), "--out", str(graph), "--batch-size", str(BATCH)]
    assert main(args) == 0
    return ckpt, graph, folder


def _common(command: str, ckpt, runtime: str, graph) -> list[str]:
    args = [command, "--checkpoint", str(ckpt), "--num-samples", str(SAMPLES)]
    return args if runtime == "torch" else [*args, "--runtime", runtime, "--onnx", str(graph)]


def _submission(exported, runtime: str) -> dict:
    ckpt, graph, folder = exported
    out = folder / f"results_{runtime}.json"
    if not out.exists():
        assert main([*_common("predict", ckpt, runtime, graph), "--output", str(out)]) == 0
    return json.loads(out.read_text())


def _metrics(exported, runtime: str) -> dict:
    ckpt, graph, folder = exported
    out = folder / f"metrics_{runtime}.json"
    if not out.exists():
        assert main([*_common("evaluate", ckpt, runtime, graph), "--output", str(out)]) == 0
    return json.loads(out.read_text())


def _box(d: dict) -> np.ndarray:
    """Translation, size, rotation (the quaternion's sign fixed: q and -q are one rotation), velocity."""
    q = np.array(d["rotation"], dtype=np.float64)
    q = -q if q[np.argmax(np.abs(q))] < 0 else q
    return np.array([*d["translation"], *d["size"], *q, *d["velocity"]], dtype=np.float64)


def _same(got, expected) -> bool:
    """Equal to 1e-4; both null (NaN written by write_json, e.g. a class without boxes) counts as equal."""
    if expected is None or got is None:
        return got is expected
    return abs(got - expected) <= 1e-4


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_runtime_submission_is_the_torch_one(exported, runtime):
    pytest.importorskip(runtime)
    expected, got = _submission(exported, "torch"), _submission(exported, runtime)
    assert got["meta"] == expected["meta"]
    a, b = expected["results"], got["results"]
    assert list(b) == list(a) and len(a) == SAMPLES  # the same tokens in the same order
    assert sum(len(v) for v in a.values()) > 0
    for token in a:
        assert len(b[token]) == len(a[token]), token
        assert [d["sample_token"] for d in b[token]] == [token] * len(a[token])
        scores_b = np.array([d["detection_score"] for d in b[token]])
        np.testing.assert_allclose(scores_b, [d["detection_score"] for d in a[token]], rtol=0, atol=1e-4)
        scale = max(1.0, max(float(np.abs(_box(d)).max()) for d in a[token]))
        # Each torch box has its own runtime box: same class and attribute, score within 1e-4, box within 1e-4
        # of the scale. Boxes of near-equal scores may swap places (each runtime sums in its own order).
        unused = set(range(len(b[token])))
        for d in a[token]:
            match = next(
                (
                    j
                    for j in sorted(unused)
                    if b[token][j]["detection_name"] == d["detection_name"]
                    and b[token][j]["attribute_name"] == d["attribute_name"]
                    and abs(scores_b[j] - d["detection_score"]) <= 1e-4
                    and np.abs(_box(b[token][j]) - _box(d)).max() <= 1e-4 * scale
                ),
                None,
            )
            assert match is not None, (token, d)
            unused.remove(match)


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_runtime_metric_is_the_torch_one(exported, runtime):
    pytest.importorskip(runtime)
    expected, got = _metrics(exported, "torch"), _metrics(exported, runtime)
    assert expected["mAP"] >= MIN_MAP, expected["mAP"]  # the checkpoint detects: "equal" is not vacuous
    assert expected["NDS"] > 0
    assert got["num_samples"] == expected["num_samples"] == SAMPLES
    assert got["runtime"] == {"name": runtime, "onnx": str(exported[1]), "batch_size": BATCH}
    for key in ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE"):
        assert _same(got[key], expected[key]), (key, got[key], expected[key])
    assert got["per_class"].keys() == expected["per_class"].keys()
    for name, row in expected["per_class"].items():
        for key, value in row.items():
            assert _same(got["per_class"][name][key], value), (name, key, got["per_class"][name][key], value)


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_runtime_reads_the_graph_batch(exported, runtime):
    """The batch that predict / evaluate use is the graph's, read from its inputs under their own names."""
    pytest.importorskip(runtime)
    from detr3d.export.runtime import RuntimeModel

    model = RuntimeModel(exported[1], runtime)
    assert model.batch_size == BATCH
    assert model.input_shapes == {"images": (BATCH, 6, 3, 32, 64), "lidar2img": (BATCH, 6, 4, 4)}
