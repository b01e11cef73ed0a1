"""Every file argument of every ``detr3d`` command, given as a new user might get it wrong: missing, empty,
truncated, garbage, a JSON of the wrong shape, the wrong kind of file (a checkpoint as results, a config as
a checkpoint, ...), a folder where a file is expected and the reverse.

Each case runs ``main(argv)`` in-process and asserts exit status 2 and exactly one stderr line
``detr3d: error: ...`` naming the file and saying what was expected (so no traceback either); every case
fails before a model runs (output paths are checked before the work that would end in writing them). `test_the_installed_command_exits_2_without_a_traceback` runs one in a subprocess.

Then every flag or ``--set`` value out of range (thread counts, image scales, seeds, numbers of hundreds or
thousands of digits, empty output paths): the same one line, naming the flag or key, bounded in length, and
nothing written anywhere.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest
import torch

from detr3d.cli import main
from detr3d.config import Config, ModelConfig, save_config
from detr3d.evaluation.devkit import SUBMISSION_META
from detr3d.models.detector import build_model
from detr3d.training.checkpoint import save_model

TINY = ModelConfig(depth=18, num_queries=4, num_layers=1, embed_dims=32)


def make_files(folder: Path) -> dict[str, Path]:
    """The files the cases name: good ones (a tiny checkpoint, a config, a submission) and bad ones."""
    f = {name: folder / name for name in ("missing.json", "missing.pth", "missing_dir")}
    f["ckpt"] = save_model(
        build_model(TINY).state_dict(),
        dataclasses.asdict(TINY),
        folder / "good.pth",
        dataset={"image_scale": 0.04},
    )
    f["config"] = save_config(Config(), folder / "config.json")
    results = {"meta": dict(SUBMISSION_META), "results": {}}
    f["results"] = folder / "results.json"
    f["results"].write_text(json.dumps(results))
    contents = {
        "empty": b"",
        "garbage": bytes(range(256)) * 4,  # binary, not UTF-8 (0x80 at byte 128)
        "truncated.pth": f["ckpt"].read_bytes()[:3000],
        "truncated.json": f["config"].read_bytes()[:40],
        "list.json": b"[1, 2]",
        "unknown_key.json": json.dumps({"model": {"deepth": 18}}).encode(),
        "no_meta.json": json.dumps({"results": {}}).encode(),
        "bad_box.json": json.dumps({"meta": {}, "results": {"tok": [{"translation": [0, 0, 0]}]}}).encode(),
        "afile": b"a plain file",
    }
    for name, data in contents.items():
        f[name] = folder / name
        f[name].write_bytes(data)
    f["folder"] = folder / "folder"
    f["folder"].mkdir()
    f["foreign.pth"] = folder / "foreign.pth"  # a torch file, but not a detr3d (or DETR3D) checkpoint
    torch.save({"state_dict": {"w": torch.ones(1)}}, f["foreign.pth"])
    f["list.pth"] = folder / "list.pth"
    torch.save([torch.ones(1)], f["list.pth"])
    f["below_file"] = f["afile"] / "x.json"
    # nuScenes roots: a folder with the tables of another version, one whose version folder has no tables
    f["other_version"] = folder / "other_version"
    (f["other_version"] / "v1.0-trainval").mkdir(parents=True)
    (f["other_version"] / "v1.0-trainval" / "sample.json").write_text("[]")
    f["no_tables"] = folder / "no_tables"
    (f["no_tables"] / "v1.0-mini").mkdir(parents=True)
    (f["no_tables"] / "v1.0-mini" / "scene.json").write_text("[]")
    f["exported"] = folder / "exported"  # an existing export (prepare-synthetic-nuscenes without --overwrite)
    (f["exported"] / "v1.0-mini").mkdir(parents=True)
    # training runs for --resume: each run folder gets a last.pth / config.json of one kind
    for run, last, config in (
        ("run_empty", None, None),
        ("run_empty_ckpt", "empty", "config"),
        ("run_truncated", "truncated.pth", "config"),
        ("run_garbage", "garbage", "config"),
        ("run_json_ckpt", "config", "config"),
        ("run_no_config", "ckpt", None),
        ("run_bad_config", "ckpt", "garbage"),
    ):
        f[run] = folder / run
        f[run].mkdir()
        for source, name in ((last, "last.pth"), (config, "config.json")):
            if source is not None:
                (f[run] / name).write_bytes(f[source].read_bytes())
    f["run_folder_ckpt"] = folder / "run_folder_ckpt"
    (f["run_folder_ckpt"] / "last.pth").mkdir(parents=True)
    return f


class Case(NamedTuple):
    argv: str  # {name} is replaced by the path of files[name]
    named: str  # the file (or folder) the message must name: a key of files, or a path relative to one
    expected: str  # a regex for what the message says was expected


CKPT = "--checkpoint {%s} --num-samples 1"
NUSC = "--checkpoint {ckpt} --data nuscenes --root {%s}"
ROOT_CASES = {  # root name -> what the message says
    "missing_dir": r"does not exist\); expected the folder holding v1\.0-mini/",
    "afile": r"is a file\); expected the folder holding v1\.0-mini/",
    "folder": r"has no v1\.0-mini/ folder\); expected the folder holding v1\.0-mini/",
    "other_version": r"it has tables for v1\.0-trainval\); expected the folder holding",
    "no_tables": r"has no sample\.json\); expected the folder holding v1\.0-mini/",
}
CHECKPOINT_CASES = {  # --checkpoint file -> what the message says
    "missing.pth": r"no such file; expected a checkpoint file",
    "empty": r"it is empty \(0 bytes\), not a PyTorch checkpoint \(expected a \.pth file",
    "truncated.pth": r"cannot be read, truncated or corrupt",
    "garbage": r"it is binary data, not a PyTorch checkpoint \(expected a \.pth file",
    "config": r"it is JSON text, not a PyTorch checkpoint \(expected a \.pth file",
    "results": r"is JSON text, not a PyTorch checkpoint",
    "folder": r"is a folder; expected a checkpoint file",
    "foreign.pth": r"not a detr3d checkpoint .*convert-checkpoint",
}
RESULTS_CASES = {  # nuscenes-eval --results file -> what the message says
    "missing.json": r"no such file; expected a nuScenes submission JSON",
    "empty": r"is empty; expected a nuScenes submission JSON",
    "truncated.json": r"not valid JSON, truncated\? .*expected a nuScenes submission JSON",
    "garbage": r"is binary data, not JSON; expected a nuScenes submission JSON",
    "ckpt": r"is a zip archive \(a PyTorch checkpoint\?\), not JSON; expected a nuScenes submission JSON",
    "config": r"holds keys \['data', 'description', 'model', 'run', 'train'\]; expected a nuScenes submission",
    "list.json": r"holds a JSON list; expected a nuScenes submission JSON",
    "no_meta.json": r'has no "meta" object; expected a nuScenes submission JSON',
    "bad_box.json": r"results\['tok'\]\[0\] lacks \['size', .*expected a box object",
    "folder": r"is a folder; expected a nuScenes submission JSON",
}
CONFIG_CASES = {  # train --config file -> what the message says
    "missing.json": r"no such file; expected a JSON config file or one of the shipped configs \(demo",
    "empty": r"is empty; expected a JSON config",
    "truncated.json": r"not valid JSON, truncated\? .*expected a JSON config",
    "garbage": r"is binary data, not JSON; expected a JSON config",
    "list.json": r"holds a JSON list; expected a JSON config \(a JSON object with the sections",
    "unknown_key.json": r"model\.deepth: unknown key \(ModelConfig keys: backbone, depth",
    "ckpt": r"is a zip archive \(a PyTorch checkpoint\?\), not JSON; expected a JSON config",
    "results": r"meta: unknown key \(config keys: model, data, train, run",
    "folder": r"is a folder; expected a JSON config",
}
CONVERT_CASES = {  # convert-checkpoint IN -> what the message says
    "missing.pth": r"no such file; expected a checkpoint file",
    "empty": r"is empty \(0 bytes\), not a PyTorch checkpoint",
    "truncated.pth": r"cannot be read, truncated or corrupt",
    "garbage": r"is binary data, not a PyTorch checkpoint",
    "config": r"is JSON text, not a PyTorch checkpoint",
    "results": r"is JSON text, not a PyTorch checkpoint",
    "folder": r"is a folder; expected a checkpoint file",
    "ckpt": r"already a detr3d checkpoint; use it as it is",
    "foreign.pth": r"1 keys have no mapping",
    "list.pth": r"holds a list; expected a state dict or an mmcv checkpoint",
}

CASES: dict[str, Case] = {}
for name, expected in CONFIG_CASES.items():
    CASES[f"train --config {name}"] = Case(f"train --config {{{name}}} --out {{folder}}/run", name, expected)
for name, expected in CHECKPOINT_CASES.items():
    for command in ("evaluate", "predict", "visualize"):
        CASES[f"{command} --checkpoint {name}"] = Case(f"{command} {CKPT % name}", name, expected)
for command in ("evaluate", "predict", "visualize"):  # they share the root check (and each builds a model)
    CASES[f"{command} --root missing_dir"] = Case(
        f"{command} {NUSC % 'missing_dir'}", "missing_dir", ROOT_CASES["missing_dir"]
    )
for name, expected in ROOT_CASES.items():
    CASES[f"train --root {name}"] = Case(
        f"train --data nuscenes --root {{{name}}} --out {{folder}}/run", name, expected
    )
    CASES[f"nuscenes-eval --root {name}"] = Case(
        f"nuscenes-eval --root {{{name}}} --results {{results}} --out-dir {{folder}}/eval", name, expected
    )
CASES["demo --root missing_dir"] = Case(
    "demo --data nuscenes --root {missing_dir} --out {folder}/demo", "missing_dir", ROOT_CASES["missing_dir"]
)
for name, expected in RESULTS_CASES.items():
    CASES[f"nuscenes-eval --results {name}"] = Case(
        f"nuscenes-eval --root {{folder}} --results {{{name}}} --out-dir {{folder}}/eval", name, expected
    )
for name, expected in CONVERT_CASES.items():
    CASES[f"convert-checkpoint IN {name}"] = Case(
        f"convert-checkpoint {{{name}}} {{folder}}/converted.pth", name, expected
    )
RESUME = "train --resume --quiet --out {%s}"
CASES.update(
    {
        "train --resume, no run folder": Case(RESUME % "missing_dir", "missing_dir/last.pth", "no such file"),
        "train --resume, empty run folder": Case(RESUME % "run_empty", "run_empty/last.pth", "no such file"),
        "train --resume, empty last.pth": Case(
            RESUME % "run_empty_ckpt", "run_empty_ckpt/last.pth", r"is empty \(0 bytes\), not a PyTorch"
        ),
        "train --resume, truncated last.pth": Case(
            RESUME % "run_truncated", "run_truncated/last.pth", "truncated or corrupt"
        ),
        "train --resume, garbage last.pth": Case(
            RESUME % "run_garbage", "run_garbage/last.pth", "is binary data, not a PyTorch checkpoint"
        ),
        "train --resume, a config as last.pth": Case(
            RESUME % "run_json_ckpt", "run_json_ckpt/last.pth", "is JSON text, not a PyTorch checkpoint"
        ),
        "train --resume, last.pth a folder": Case(
            RESUME % "run_folder_ckpt", "run_folder_ckpt/last.pth", "is a folder; expected a checkpoint file"
        ),
        "train --resume, no config.json": Case(
            RESUME % "run_no_config", "run_no_config", "has no config.json next to last.pth"
        ),
        "train --resume, garbage config.json": Case(
            RESUME % "run_bad_config",
            "run_bad_config/config.json",
            "is binary data, not JSON; expected a JSON",
        ),
        "train --resume, --out a file": Case(RESUME % "afile", "afile", "is a file; expected a folder"),
        # output paths: checked before any work
        "train --out a file": Case("train --out {afile}", "afile", "is a file; expected a folder"),
        "train --out below a file": Case("train --out {afile}/run", "afile", r"is a file, not a folder"),
        "demo --out a file": Case("demo --out {afile}", "afile", "is a file; expected a folder"),
        "evaluate --output a folder": Case(
            f"evaluate {CKPT % 'ckpt'} --output {{folder}}",
            "folder",
            "is a folder; expected the path of a file",
        ),
        "evaluate --output below a file": Case(
            f"evaluate {CKPT % 'ckpt'} --output {{below_file}}", "afile", "is a file, not a folder"
        ),
        "predict --output a folder": Case(
            f"predict {CKPT % 'ckpt'} --output {{folder}}",
            "folder",
            "is a folder; expected the path of a file",
        ),
        "predict --output below a file": Case(
            f"predict {CKPT % 'ckpt'} --output {{below_file}}", "afile", "is a file, not a folder"
        ),
        "visualize --out-dir a file": Case(
            f"visualize {CKPT % 'ckpt'} --out-dir {{afile}}", "afile", "is a file; expected a folder"
        ),
        "nuscenes-eval --out-dir a file": Case(
            "nuscenes-eval --root {folder} --results {results} --out-dir {afile}",
            "afile",
            "is a file; expected a folder",
        ),
        "prepare-synthetic-nuscenes --root a file": Case(
            "prepare-synthetic-nuscenes --root {afile}", "afile", "is a file; expected a folder"
        ),
        "prepare-synthetic-nuscenes --root below a file": Case(
            "prepare-synthetic-nuscenes --root {afile}/root", "afile", "is a file, not a folder"
        ),
        "prepare-synthetic-nuscenes --root an existing export": Case(
            "prepare-synthetic-nuscenes --root {exported}", "exported/v1.0-mini", "exists; pass overwrite"
        ),
        "convert-checkpoint OUT a folder": Case(
            "convert-checkpoint {foreign.pth} {folder}", "folder", "is a folder; expected the path of a file"
        ),
        "convert-checkpoint OUT below a file": Case(
            "convert-checkpoint {foreign.pth} {below_file}", "afile", "is a file, not a folder"
        ),
    }
)
NEEDS_DEVKIT = ("nuscenes-eval", "--root", "--data nuscenes")


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    return make_files(tmp_path_factory.mktemp("files"))


@pytest.fixture(autouse=True)
def _restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


#: Added to train / demo: were a check to regress, the case would train a tiny model for one step, not for
#: the config's 20 minutes.
TINY_RUN = "--steps 1 --depth 18 --queries 4 --layers 1 --embed-dims 32 --num-samples 1 --image-scale 0.04"


def _argv(case: Case, files: dict[str, Path]) -> list[str]:
    argv = [re.sub(r"\{([^}]+)\}", lambda m: str(files[m.group(1)]), part) for part in case.argv.split()]
    if argv[0] in ("train", "demo") and "--resume" not in argv:
        argv += TINY_RUN.split()
    if argv[0] in ("train", "demo", "evaluate", "predict", "visualize"):
        argv += ["--threads", "1"]
    return argv


def _named(case: Case, files: dict[str, Path]) -> str:
    key, _, rest = case.named.partition("/")
    return str(files[key] / rest) if rest else str(files[key])


@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_a_bad_file_is_one_line_naming_it_and_what_was_expected(case, files, capsys):
    if any(marker in case.argv for marker in NEEDS_DEVKIT):
        pytest.importorskip("nuscenes")  # without the devkit these commands name the missing extra
    assert main(_argv(case, files)) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("detr3d: error: "), captured.err
    assert _named(case, files) in lines[0]
    assert re.search(case.expected, lines[0]), lines[0]


@pytest.mark.slow
def test_the_installed_command_exits_2_without_a_traceback(files):
    """As a user runs it: ``python -m detr3d`` (the ``detr3d`` entry point's ``main``) on a submission
    that is not JSON (the issue's case), in a fresh process."""
    pytest.importorskip("nuscenes")
    argv = ["nuscenes-eval", "--root", str(files["folder"]), "--results", str(files["ckpt"])]
    run = subprocess.run([sys.executable, "-m", "detr3d", *argv], capture_output=True, text=True, timeout=600)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"detr3d: error: results {str(files['ckpt'])!r}: ")
    assert re.search(RESULTS_CASES["ckpt"], lines[0]), lines[0]


# ------------------------------------------------------------------------------------------- bad values
#
# Flag and --set values out of range, as an adversarial user gives them. Each is one line naming the flag
# or key and what was expected, exit 2, bounded in length (a 400-digit number is not echoed in full), and
# nothing is written: not the run folder, not config.json or log.jsonl, not the current folder.

CORES = len(os.sched_getaffinity(0))
THREADS = rf"expected 0 \(all {CORES} usable cores\) or a count from 1 to {CORES}, got"
SCALE = r"expected a number in \(0, 1\] \(1: the cameras' 1600x900; larger only upsamples\), got"
DIGITS_400 = "1" + "0" * 399
VALUE_CASES: dict[str, tuple[list[str], str, str]] = {  # argv ({name}: files[name]), named, expected regex
    "train --threads -2": (["train", "--threads", "-2"], "--threads: ", f"{THREADS} -2$"),
    "train --threads cores+1": (
        ["train", "--threads", str(CORES + 1)],
        "--threads: ",
        f"{THREADS} {CORES + 1}$",
    ),
    "demo --threads -2": (["demo", "--threads", "-2"], "--threads: ", f"{THREADS} -2$"),
    "evaluate --threads -2": (
        ["evaluate", *(CKPT % "ckpt").split(), "--threads", "-2"],
        "--threads: ",
        THREADS,
    ),
    "train --set run.threads=-1": (["train", "--set", "run.threads=-1"], "run.threads: ", f"{THREADS} -1$"),
    "train --set run.threads=cores+1": (
        ["train", "--set", f"run.threads={CORES + 1}"],
        "run.threads: ",
        f"{THREADS} {CORES + 1}$",
    ),
    "train --set data.image_scale=1e308": (
        ["train", "--set", "data.image_scale=1e308"],
        "data.image_scale: ",
        f"{SCALE} 1e\\+308$",
    ),
    "train --image-scale 100": (
        ["train", "--image-scale", "100"],
        "--image-scale (data.image_scale): ",
        SCALE,
    ),
    "demo --image-scale 100": (["demo", "--image-scale", "100"], "--image-scale (data.image_scale): ", SCALE),
    "train --image-scale 1e-9 (an empty image)": (
        ["train", "--image-scale", "1e-9"],
        "--image-scale (data.image_scale): ",
        "gives an empty image",
    ),
    "evaluate --image-scale 100": (
        ["evaluate", *(CKPT % "ckpt").split(), "--image-scale", "100"],
        "--image-scale: ",
        SCALE,
    ),
    "evaluate --num-samples 99999999999999999999": (
        ["evaluate", "--checkpoint", "{ckpt}", "--num-samples", "99999999999999999999"],
        "--num-samples: ",
        "expected a positive number below 2\\*\\*63, got 99999999999999999999$",
    ),
    "prepare-synthetic-nuscenes --image-scale 100": (
        ["prepare-synthetic-nuscenes", "--root", "export", "--image-scale", "100"],
        "image_scale: ",
        SCALE,
    ),
    "train --set train.seed=99999999999999999999": (
        ["train", "--set", "train.seed=99999999999999999999"],
        "train.seed: ",
        r"expected an int of at most 64 bits .*, got 99999999999999999999",
    ),
    "train --seed 99999999999999999999": (
        ["train", "--seed", "99999999999999999999"],
        "--seed (train.seed): ",
        r"expected an int of at most 64 bits",
    ),
    "train --seed -1": (
        ["train", "--seed", "-1"],
        "--seed (train.seed): ",
        r"expected an int in 0 \.\. 2\*\*63 - 1",
    ),
    "train --set train.lr=(400 digits)": (
        ["train", "--set", f"train.lr={DIGITS_400}"],
        "train.lr: ",
        r"expected float, got an int of magnitude ~10\*\*399, too large for one",
    ),
    "train --set train.log_every=(400 digits)": (
        ["train", "--set", f"train.log_every={DIGITS_400}"],
        "train.log_every: ",
        r"got an int of magnitude ~10\*\*399$",
    ),
    "train --set train.seed=(5000 digits)": (
        ["train", "--set", "train.seed=" + "9" * 5000],
        "train.seed: ",
        r"got a 5000-character number$",
    ),
    "train --batch-size 2**62": (  # a batch no memory could hold was collected forever
        ["train", "--batch-size", str(2**62)],
        "train.batch_size: ",
        r"4611686018427387904 samples of [\d.]+ MiB of images each need more than this machine's \d+ GiB of memory$",
    ),
    "train --out ''": (["train", "--out", ""], "--out (run.out): ", r"expected a folder path .*, got ''$"),
    "train --set run.out=''": (["train", "--set", 'run.out=""'], "run.out: ", r"expected a folder path"),
    "train --resume --out ''": (
        ["train", "--resume", "--out", ""],
        "--out: ",
        "expected a path, got an empty",
    ),
    "demo --out ''": (["demo", "--out", ""], "--out (run.out): ", r"expected a folder path"),
    "evaluate --output ''": (
        ["evaluate", *(CKPT % "ckpt").split(), "--output", ""],
        "--output: ",
        "expected a path, got an empty string$",
    ),
    "predict --output ''": (
        ["predict", *(CKPT % "ckpt").split(), "--output", ""],
        "--output: ",
        "expected a path, got an empty string$",
    ),
    "visualize --out-dir ''": (
        ["visualize", *(CKPT % "ckpt").split(), "--out-dir", ""],
        "--out-dir: ",
        "expected a path, got an empty string$",
    ),
    "prepare-synthetic-nuscenes --root ''": (
        ["prepare-synthetic-nuscenes", "--root", ""],
        "--root: ",
        "expected a path, got an empty string$",
    ),
    "convert-checkpoint IN ''": (
        ["convert-checkpoint", "{foreign.pth}", ""],
        "OUT: ",
        "expected a path, got an empty string$",
    ),
}


@pytest.mark.parametrize("case", list(VALUE_CASES.values()), ids=list(VALUE_CASES))
def test_a_bad_value_is_one_bounded_line_naming_it_and_nothing_is_written(
    case, files, tmp_path, monkeypatch, capsys
):
    argv, named, expected = case
    monkeypatch.chdir(tmp_path)  # relative and empty output paths would land here
    argv = [re.sub(r"\{([^}]+)\}", lambda m: str(files[m.group(1)]), part) for part in argv]
    if argv[0] in ("train", "demo") and "--resume" not in argv:
        # tiny, were a check to regress; the case's own values come last (a --set of the image scale too)
        tiny = TINY_RUN.replace("--image-scale 0.04", "--set data.image_scale=0.04").split()
        argv = [argv[0], *tiny, "--set", 'run.out="run"', *argv[1:]]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"detr3d: error: {named}"), captured.err
    assert re.search(expected, lines[0]), lines[0]
    assert len(lines[0]) < 400, lines[0]
    assert list(tmp_path.iterdir()) == []


def test_a_missing_tensorboard_writes_no_run_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails
    out = tmp_path / "run"
    assert main(["train", *TINY_RUN.split(), "--tensorboard", "--out", str(out), "--threads", "1"]) == 2
    assert "pip install tensorboard" in capsys.readouterr().err
    assert not out.exists()
