"""The README's main command, ``detr3d demo``, run the way a user runs it: the installed console script in a
fresh process, with a 3-second budget, 3 val samples and small images. It must print the metric table (the
nuScenes classes and metrics, every number finite and in its range, the summary consistent with the rows)
and leave a checkpoint that `detr3d.load_model` loads and that reproduces the printed metric."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import detr3d
import detr3d.cli
from detr3d.config import load_config
from detr3d.datasets.sample import collate
from detr3d.datasets.synthetic import SyntheticNuScenes
from detr3d.evaluation.inference import evaluate_model

SCALE = 0.04  # 64 x 36 images, padded to 64 x 64
VAL_SAMPLES = 3
# The devkit's detection classes (nuscenes.eval.detection.constants.DETECTION_NAMES) and its true-positive
# errors; cones have no orientation, velocity or attribute, barriers no velocity or attribute (NaN).
CLASSES = {
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
}
TP_ERRORS = ("ATE", "ASE", "AOE", "AVE", "AAE")
UNDEFINED = {("traffic_cone", "AOE"), ("traffic_cone", "AVE"), ("traffic_cone", "AAE")}
UNDEFINED |= {("barrier", "AVE"), ("barrier", "AAE")}
# Ranges: AP and the scale and attribute errors are fractions, orientation at most pi, the rest >= 0.
RANGES = {"AP": (0, 1), "ATE": (0, math.inf), "ASE": (0, 1), "AOE": (0, math.pi), "AVE": (0, math.inf)}
RANGES["AAE"] = (0, 1)
NUMBER = r"(\d+\.\d+|nan)"


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.slow]  # tests/conftest.py


def _console_script() -> Path:
    script = Path(sys.executable).with_name("detr3d")
    assert script.is_file(), f"{script}: no console script; install the package (pip install -e .)"
    return script


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The output directory and stdout of ``detr3d demo`` with a short budget and a small val split."""
    out = tmp_path_factory.mktemp("demo")
    args = ["demo", "--minutes", "0.05", "--val-samples", str(VAL_SAMPLES), "--image-scale", str(SCALE)]
    args += ["--out", str(out), "--quiet"]
    proc = subprocess.run(
        [str(_console_script()), *args], capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    return out, proc.stdout


def _table(stdout: str) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """The printed summary (mAP, mATE, ..., NDS) and per-class rows of the metric table."""
    summary = {
        k: float(v) for k, v in re.findall(rf"^(mAP|mATE|mASE|mAOE|mAVE|mAAE|NDS): {NUMBER}$", stdout, re.M)
    }
    lines = stdout.splitlines()
    start = lines.index("Per-class results:")
    header = lines[start + 1].split()
    assert header == ["Object", "Class", "AP", *TP_ERRORS], lines[start + 1]
    rows = {}
    for line in lines[start + 2 :]:
        cells = line.split()
        if len(cells) != 7:
            break
        rows[cells[0]] = dict(zip(["AP", *TP_ERRORS], map(float, cells[1:]), strict=True))
    return summary, rows


def test_demo_prints_the_metric_table(demo):
    _, stdout = demo
    shipped = load_config("demo")
    m = shipped.model
    assert (
        f"ResNet-{m.depth}, {m.num_queries} + {m.num_proposals} proposal queries, {m.num_layers} layers, "
        f"image scale {SCALE}, {shipped.train.precision}"
    ) in stdout  # the demo config, with the image scale asked for

    summary, rows = _table(stdout)
    assert set(summary) == {"mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "NDS"}
    assert set(rows) == CLASSES
    for name, row in rows.items():
        for column, value in row.items():
            if (name, column) in UNDEFINED:
                assert math.isnan(value), (name, column)
                continue
            low, high = RANGES[column]
            assert math.isfinite(value) and low <= value <= high, (name, column, value)
    # The summary is the devkit's reduction of the rows (printed to 3 decimals, the summary to 4).
    assert summary["mAP"] == pytest.approx(sum(r["AP"] for r in rows.values()) / 10, abs=6e-4)
    for error in TP_ERRORS:
        defined = [r[error] for name, r in rows.items() if (name, error) not in UNDEFINED]
        assert summary[f"m{error}"] == pytest.approx(sum(defined) / len(defined), abs=6e-4), error
    scores = [max(0.0, 1.0 - summary[f"m{e}"]) for e in TP_ERRORS]
    assert summary["NDS"] == pytest.approx((5 * summary["mAP"] + sum(scores)) / 10, abs=2e-4)

    # Every decoder layer, then the closing line; the last layer is the output.
    layers = re.findall(rf"^  layer (\d+): mAP {NUMBER}  NDS {NUMBER}  car AP@2m {NUMBER}$", stdout, re.M)
    assert [int(i) for i, *_ in layers] == list(range(m.num_layers))
    closing = re.search(rf"^mAP {NUMBER}  NDS {NUMBER}  car AP@2m {NUMBER}  \((\d+) samples\)$", stdout, re.M)
    assert closing is not None, stdout
    assert int(closing.group(4)) == VAL_SAMPLES
    assert float(closing.group(1)) == summary["mAP"] == float(layers[-1][1])
    assert float(closing.group(2)) == summary["NDS"] == float(layers[-1][2])
    assert float(closing.group(3)) == float(layers[-1][3]) and 0 <= float(closing.group(3)) <= 1


def test_demo_fits_its_schedule_to_the_budget_and_writes_its_files(demo):
    out, stdout = demo
    run = re.search(r"^step (\d+)/(\d+) \((completed|time_budget)\), loss (\S+),", stdout, re.M)
    assert run is not None, stdout
    step, total = int(run.group(1)), int(run.group(2))
    assert 1 <= step <= total and math.isfinite(float(run.group(4)))
    assert total < load_config("demo").train.total_steps  # fitted to 3 s, not the config's 2000 steps
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["total_steps"] == total  # the schedule fitted to the budget, as run
    assert config["run"]["time_budget_s"] == 3.0 and config["data"]["val_samples"] == VAL_SAMPLES
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["num_samples"] == VAL_SAMPLES and metrics["train"]["step"] == step
    assert f"{metrics['mAP']:.4f}" in stdout and f"{metrics['NDS']:.4f}" in stdout
    ckpt = torch.load(out / "last.pth", map_location="cpu", weights_only=True)
    assert ckpt["step"] == step


def test_the_demo_checkpoint_loads_predicts_and_reproduces_the_metric(demo):
    out, _ = demo
    model = detr3d.load_model(out / "last.pth")
    assert not model.training
    val = SyntheticNuScenes(
        "val", num_samples=VAL_SAMPLES, image_scale=SCALE, normalization=model.normalization
    )
    batch = collate([val[0]])
    with torch.no_grad():
        outputs = model(batch["images"], batch["lidar2img"], batch["image_size"])
    assert len(outputs) == load_config("demo").model.num_layers
    assert all(torch.isfinite(o[k]).all() for o in outputs for k in ("cls_logits", "box_code"))
    (det,) = model.predict(batch["images"], batch["lidar2img"], batch["image_size"])
    k = len(det["scores"])
    assert 0 < k <= 300 and det["boxes"].shape == (k, 9) and torch.isfinite(det["boxes"]).all()
    assert ((det["scores"] >= 0) & (det["scores"] <= 1)).all() and (
        det["scores"][:-1] >= det["scores"][1:]
    ).all()
    assert ((det["labels"] >= 0) & (det["labels"] < 10)).all()
    # The checkpoint is the model the demo evaluated (not an earlier save, not the initial weights).
    metrics = json.loads((out / "metrics.json").read_text())
    again = evaluate_model(model, val)
    for key in ("mAP", "NDS", "mATE", "mASE", "mAOE"):
        assert again[key] == pytest.approx(metrics[key], abs=1e-3), key


# ------------------------------------------------------------------------------------------------ threads

CORES = len(os.sched_getaffinity(0))  # the cores this process may use: the count the demo must take


class _Stop(Exception):
    pass


def test_the_demo_trains_on_every_core_of_a_busy_machine(monkeypatch, tmp_path, capsys):
    """Even with a 1-minute load average of 64 (another job just ended), the demo's header says, and its
    training loop runs on, every core of the process's affinity. In-process, the loop replaced by a probe."""
    import detr3d.training.run as run

    monkeypatch.setattr(os, "getloadavg", lambda: (64.0, 64.0, 64.0), raising=False)
    seen = []

    def probe(*args, **kwargs):
        seen.append(torch.get_num_threads())
        raise _Stop

    monkeypatch.setattr(run, "seconds_per_step", lambda *args, **kwargs: 0.1)
    monkeypatch.setattr(run, "train", probe)
    args = [
        "demo",
        "--minutes",
        "0.05",
        "--image-scale",
        str(SCALE),
        "--out",
        str(tmp_path / "demo"),
        "--quiet",
    ]
    with pytest.raises(_Stop):
        detr3d.cli.main(args)
    assert f", {CORES} threads, " in capsys.readouterr().out
    assert seen == [CORES]


def _burn(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


@pytest.mark.slow
def test_the_demo_command_says_every_core_right_after_a_busy_minute(tmp_path):
    """As the README's command runs right after its own build: 2 CPU-burning processes raise the 1-minute
    load average (to at least 1, or for at most 90 s), end, and then ``detr3d demo`` must still say every
    core. The rule this replaced (cores minus the load average) said 1 thread here."""
    burners = _burn(2)
    try:
        deadline = time.monotonic() + 90
        while os.getloadavg()[0] < 1.0 and time.monotonic() < deadline:
            time.sleep(1)
    finally:
        for p in burners:
            p.kill()
            p.wait()
    assert os.getloadavg()[0] >= 0.5, "the load average did not rise; the test shows nothing"
    out = tmp_path / "demo"
    args = ["demo", "--minutes", "0.02", "--val-samples", "1", "--image-scale", str(SCALE)]
    args += ["--out", str(out), "--quiet"]
    proc = subprocess.run(
        [str(_console_script()), *args], capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL
    )
    assert proc.returncode == 0, proc.stderr
    assert f", {CORES} threads, " in proc.stdout, proc.stdout
