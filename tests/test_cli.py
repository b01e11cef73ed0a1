"""The ``detr3d`` command line, in-process: train -> checkpoint -> resume -> predict -> evaluate on a tiny
configuration, the submission file's structure, and clear errors for bad checkpoints."""

from __future__ import annotations

import json
import math

import pytest
import torch
from training_checks import read_log  # tests/ is on sys.path

from detr3d.classes import ATTRIBUTES, CLASSES
from detr3d.cli import main
from detr3d.datasets.synthetic import SyntheticNuScenes

TINY = ["--image-scale", "0.04", "--layers", "2", "--queries", "20", "--depth", "18", "--embed-dims", "32"]
COMMON = ["--threads", "1"]


@pytest.fixture(autouse=True)
def _restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A run directory after `train` (1 step on 1 sample) and `train --resume` (to step 2)."""
    out = tmp_path_factory.mktemp("run")
    args = ["train", "--out", str(out), "--num-samples", "1", "--quiet", *TINY, *COMMON]
    assert main([*args, "--steps", "1"]) == 0
    assert torch.load(out / "last.pth", weights_only=True)["step"] == 1
    assert main(["train", "--out", str(out), "--resume", "--steps", "2", "--quiet", *COMMON]) == 0
    ckpt = torch.load(out / "last.pth", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["model_config"]["num_queries"] == 20
    assert ckpt["dataset"]["image_scale"] == 0.04
    lines = read_log(out)
    assert [r["event"] for r in lines] == ["start", "train", "stop", "resume", "train", "stop"]
    return out


@pytest.mark.slow
def test_predict_writes_a_submission_file(trained, capsys):
    output = trained / "results.json"
    ckpt = str(trained / "last.pth")
    args = ["--num-samples", "2", "--max-num", "50", "--output", str(output), *COMMON]
    rc = main(["predict", "--checkpoint", ckpt, *args])
    assert rc == 0
    sub = json.loads(output.read_text())
    assert sub["meta"] == {
        "use_camera": True,
        "use_lidar": False,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    tokens = [
        SyntheticNuScenes("val", num_samples=2, image_scale=0.04)[i]["meta"]["sample_token"] for i in (0, 1)
    ]
    assert sorted(sub["results"]) == sorted(tokens)
    for token, boxes in sub["results"].items():
        assert 0 < len(boxes) <= 50
        scores = [b["detection_score"] for b in boxes]
        assert scores == sorted(scores, reverse=True)
        for b in boxes:
            assert b["sample_token"] == token
            assert len(b["translation"]) == 3 and len(b["size"]) == 3 and len(b["velocity"]) == 2
            assert all(s > 0 for s in b["size"])
            assert math.isclose(sum(q * q for q in b["rotation"]), 1.0, rel_tol=1e-6)
            assert b["detection_name"] in CLASSES and 0.0 <= b["detection_score"] <= 1.0
            assert b["attribute_name"] in ("", *ATTRIBUTES)
            # the global frame: the synthetic ego drives far from the origin
            assert abs(b["translation"][0]) > 100
    assert "written to" in capsys.readouterr().out


@pytest.mark.slow
def test_evaluate_prints_the_table_and_writes_json(trained, capsys):
    output = trained / "metrics.json"
    ckpt = str(trained / "last.pth")
    args = ["--num-samples", "2", "--per-layer", "--overlap", "--output", str(output), *COMMON]
    rc = main(["evaluate", "--checkpoint", ckpt, *args])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mAP:" in printed and "NDS:" in printed and "Per decoder layer" in printed and "Overlap" in printed
    metrics = json.loads(output.read_text())
    assert 0.0 <= metrics["mAP"] <= 1.0 and 0.0 <= metrics["NDS"] <= 1.0
    assert len(metrics["per_layer"]) == 2 and "mAP" in metrics["overlap"]
    assert metrics["checkpoint"]["step"] == 2 and metrics["num_samples"] == 2


@pytest.mark.slow
@pytest.mark.parametrize("command", ["evaluate", "predict"])
def test_missing_and_corrupt_checkpoints_fail_clearly(tmp_path, capsys, command, trained):
    missing = tmp_path / "nothing.pth"
    assert main([command, "--checkpoint", str(missing), *COMMON]) == 2
    assert str(missing) in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes((trained / "last.pth").read_bytes()[:5000])  # a truncated copy
    assert main([command, "--checkpoint", str(corrupt), *COMMON]) == 2
    err = capsys.readouterr().err
    assert str(corrupt) in err and "cannot be read" in err


@pytest.mark.slow
def test_resume_refuses_other_model_flags_and_missing_runs(trained, tmp_path, capsys):
    assert main(["train", "--out", str(trained), "--resume", "--queries", "30", "--quiet", *COMMON]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "empty"), "--resume", "--quiet", *COMMON]) == 2
    assert "last.pth" in capsys.readouterr().err


def test_help_exits_cleanly():
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0


@pytest.mark.slow
def test_nuscenes_flow_through_the_cli(tmp_path, capsys):
    """prepare-synthetic-nuscenes -> train --data nuscenes -> predict -> official nuscenes-eval -> evaluate."""
    pytest.importorskip("nuscenes")
    root, run = tmp_path / "data", tmp_path / "run"
    common = ["--data", "nuscenes", "--root", str(root), "--version", "v1.0-mini", "--threads", "1"]
    assert (
        main(
            [
                "prepare-synthetic-nuscenes",
                "--root",
                str(root),
                "--train-scenes",
                "1",
                "--val-scenes",
                "1",
                "--samples-per-scene",
                "2",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "train",
                *common,
                "--split",
                "mini_train",
                "--steps",
                "1",
                "--depth",
                "18",
                "--queries",
                "20",
                "--layers",
                "2",
                "--out",
                str(run),
            ]
        )
        == 0
    )
    results = tmp_path / "results.json"
    assert (
        main(
            [
                "predict",
                *common,
                "--split",
                "mini_val",
                "--checkpoint",
                str(run / "last.pth"),
                "--output",
                str(results),
            ]
        )
        == 0
    )
    submission = json.loads(results.read_text())
    assert submission["meta"]["use_camera"] is True and len(submission["results"]) == 2
    assert (
        main(
            [
                "nuscenes-eval",
                "--root",
                str(root),
                "--version",
                "v1.0-mini",
                "--split",
                "mini_val",
                "--results",
                str(results),
                "--out-dir",
                str(tmp_path / "eval"),
            ]
        )
        == 0
    )
    summary = json.loads((tmp_path / "eval" / "metrics_summary.json").read_text())
    assert 0.0 <= summary["nd_score"] <= 1.0
    assert main(["evaluate", *common, "--split", "mini_val", "--checkpoint", str(run / "last.pth")]) == 0
    assert "NDS" in capsys.readouterr().out


@pytest.mark.slow
def test_the_normalisation_travels_with_the_checkpoint(trained, capsys):
    import detr3d
    from detr3d.datasets.sample import NORMALIZATIONS

    ckpt = str(trained / "last.pth")
    assert detr3d.load_model(ckpt).normalization == NORMALIZATIONS["pytorch"]
    args = ["--checkpoint", ckpt, "--num-samples", "1", *COMMON]
    assert main(["evaluate", *args, "--normalization", "caffe"]) == 2
    err = capsys.readouterr().err
    assert "--normalization caffe" in err and "records 'pytorch'" in err
    assert main(["evaluate", *args, "--normalization", "pytorch", "--output", str(trained / "m.json")]) == 0


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without a GPU")
def test_cuda_without_a_gpu_is_a_clear_error(trained, capsys):
    ckpt = str(trained / "last.pth")
    assert main(["evaluate", "--checkpoint", ckpt, "--num-samples", "1", "--device", "cuda", *COMMON]) == 2
    assert "no CUDA GPU" in capsys.readouterr().err
    assert (
        main(["train", "--out", str(trained / "cuda"), "--device", "cuda", "--steps", "1", *TINY, *COMMON])
        == 2
    )
    assert "no CUDA GPU" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_evaluate_on_cuda_matches_the_cpu(trained):
    import detr3d
    from detr3d.evaluation.inference import predict

    data = SyntheticNuScenes("val", num_samples=1, image_scale=0.04)
    cpu = predict(detr3d.load_model(trained / "last.pth"), data)
    gpu = predict(detr3d.load_model(trained / "last.pth", device="cuda"), data)
    for token, boxes in cpu.items():
        for a, b in zip(boxes[:20], gpu[token][:20], strict=True):
            assert a["detection_name"] == b["detection_name"]
            assert a["detection_score"] == pytest.approx(b["detection_score"], abs=1e-4)


@pytest.mark.parametrize("steps", ["1", "2"])
def test_resume_to_a_step_already_reached_is_refused_and_writes_nothing(trained, capsys, steps):
    """The run in ``trained`` is at step 2: ``--steps 1`` (or 2) leaves nothing to train. Said with the step
    numbers (no NaN loss of a step never run), and the run's files are left as they were."""
    before = {p.name: p.read_bytes() for p in trained.iterdir() if p.is_file()}
    assert main(["train", "--out", str(trained), "--resume", "--steps", steps, "--quiet", *COMMON]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("detr3d: error: --resume: "), captured.err
    assert f"already at step 2, and train.total_steps is {steps}: nothing to train" in lines[0]
    assert "--steps N with N > 2" in lines[0] and "nan" not in captured.out + captured.err
    assert {p.name: p.read_bytes() for p in trained.iterdir() if p.is_file()} == before
