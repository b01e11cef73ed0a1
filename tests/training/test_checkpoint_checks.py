"""What a loader checks before it hands out a checkpoint's model (issue #27, items 4 and 10).

4. A small file whose model config declares a huge model is refused before that model is built: the config's
   sizes against the head's tensor shapes (a ~1 KB file with ``embed_dims = 2**20`` took 13.6 s and 4.1 GB
   before failing). Run under an address-space limit, so that a regression fails instead of taking the
   machine's memory.
10. A checkpoint holding a non-finite weight (or optimiser state) is refused, naming the tensor, by every
   loader: `load_checkpoint`, `model_from_checkpoint`, `detr3d.load_model`, ``train(resume=True)`` and the
   commands evaluate / predict / visualize ``--checkpoint`` and ``train --resume``. (``convert-checkpoint``:
   tests/test_convert.py.)
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import resource
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

import detr3d
from detr3d.cli import main
from detr3d.config import Config, DataConfig, ModelConfig, TrainConfig, save_config
from detr3d.models.detector import build_model
from detr3d.training import checkpoint
from detr3d.training.checkpoint import CheckpointError
from detr3d.training.loop import train
from detr3d.training.optim import build_optimizer, build_scheduler

TINY = ModelConfig(depth=18, num_queries=4, num_layers=1, embed_dims=32)
TRAIN = TrainConfig(progress=False, total_steps=2)


def _run_folder(path: Path, payload: dict) -> Path:
    """``path``/last.pth holding ``payload`` and the config.json that --resume needs; returns last.pth."""
    path.mkdir(parents=True)
    model = ModelConfig(**payload["model_config"])
    data = DataConfig(image_scale=0.04, num_samples=1)
    save_config(Config(model=model, data=data, train=TRAIN), path / "config.json")
    torch.save(payload, path / checkpoint.CHECKPOINT_NAME)
    return path / checkpoint.CHECKPOINT_NAME


def _training_payload() -> dict:
    """What `train` writes after a step (model, AdamW state with exp_avg / exp_avg_sq, scheduler, RNG)."""
    torch.manual_seed(0)
    model = build_model(TINY)
    optimizer = build_optimizer(model, TRAIN)
    scheduler = build_scheduler(optimizer, TRAIN)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    optimizer.step()
    scheduler.step()
    return {
        "format": checkpoint.CHECKPOINT_FORMAT,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "step": 1,
        "samples_seen": 1,
        "train_s": 1.0,
        "train_config": dataclasses.asdict(TRAIN),
        "model_config": dataclasses.asdict(TINY),
        "dataset": {"class": "SyntheticNuScenes", "split": "train", "image_scale": 0.04, "num_samples": 1},
        "rng": {"torch": torch.get_rng_state()},
    }


def _nan_weight(payload: dict) -> str:
    payload["model"]["head.query_embedding.weight"][1, 3] = math.nan
    return "model.head.query_embedding.weight (1 of 256)"


def _inf_buffer(payload: dict) -> str:
    key = next(k for k in payload["model"] if k.endswith("running_var"))
    payload["model"][key][0] = math.inf
    return f"model.{key} (1 of "


def _nan_optimizer_state(payload: dict) -> str:
    payload["optimizer"]["state"][0]["exp_avg"].fill_(math.nan)
    return "optimizer.state.0.exp_avg ("


POISONS: dict[str, Callable[[dict], str]] = {
    "nan-weight": _nan_weight,
    "inf-buffer": _inf_buffer,
    "nan-optimizer-state": _nan_optimizer_state,
}


@pytest.fixture(scope="module")
def poisoned(tmp_path_factory) -> Callable[[str, bool], tuple[Path, str]]:
    """(poison, resuming) -> (last.pth of a run folder holding a checkpoint with that poison, the name the
    refusal must give). For a loader that does not resume, the checkpoint holds the model only (as a
    converted one: a third of the file to read)."""
    root = tmp_path_factory.mktemp("poisoned")
    clean = _training_payload()
    made: dict[tuple[str, bool], tuple[Path, str]] = {}

    def make(poison: str, resuming: bool) -> tuple[Path, str]:
        if (poison, resuming) not in made:
            payload = {**clean, "model": {k: v.clone() for k, v in clean["model"].items()}}
            if resuming:
                state = clean["optimizer"]["state"]
                state = {i: {k: v.clone() for k, v in s.items()} for i, s in state.items()}
                payload["optimizer"] = {**clean["optimizer"], "state": state}
            else:
                for key in ("optimizer", "scheduler", "rng", "train_config"):
                    del payload[key]
            named = POISONS[poison](payload) if poison != "clean" else ""
            made[poison, resuming] = (_run_folder(root / f"{poison}-{resuming}", payload), named)
        return made[poison, resuming]

    return make


def _resume_training(path: Path) -> object:
    return train(build_model(TINY), None, TRAIN, path.parent, resume=True)


LIBRARY_LOADERS: dict[str, Callable[[Path], object]] = {
    "load_checkpoint": checkpoint.load_checkpoint,
    "model_from_checkpoint": checkpoint.model_from_checkpoint,
    "detr3d.load_model": detr3d.load_model,
    "train(resume=True)": _resume_training,
}

CLI_LOADERS: dict[str, str] = {  # {ckpt}: the file, {run}: its folder, {tmp}: a scratch folder
    "evaluate": "evaluate --checkpoint {ckpt} --output {tmp}/m.json --threads 1",
    "predict": "predict --checkpoint {ckpt} --output {tmp}/r.json --threads 1",
    "visualize": "visualize --checkpoint {ckpt} --out-dir {tmp}/viz --threads 1",
    "train --resume": "train --resume --out {run} --quiet --threads 1",
}

# Every loader with a NaN weight; a buffer and the optimiser state with one loader each (the check is one).
CASES = [(loader, "nan-weight") for loader in [*LIBRARY_LOADERS, *CLI_LOADERS]] + [
    ("detr3d.load_model", "inf-buffer"),
    ("train(resume=True)", "nan-optimizer-state"),
    ("train --resume", "nan-optimizer-state"),
]


@pytest.fixture
def _restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_the_clean_checkpoint_loads(poisoned):
    """The control: the files are loadable but for their poison."""
    path, _ = poisoned("clean", False)
    model = detr3d.load_model(path)
    assert not model.training
    assert torch.equal(
        model.state_dict()["head.query_embedding.weight"],
        torch.load(path)["model"]["head.query_embedding.weight"],
    )


@pytest.mark.usefixtures("_restore_threads")
@pytest.mark.parametrize(("loader", "poison"), CASES)
def test_non_finite_values_are_refused_naming_the_tensor(poisoned, loader, poison, tmp_path, capsys):
    path, named = poisoned(poison, loader in ("train(resume=True)", "train --resume"))
    if loader in LIBRARY_LOADERS:
        with pytest.raises(CheckpointError) as info:
            LIBRARY_LOADERS[loader](path)
        message = str(info.value)
    else:
        fields = {"ckpt": str(path), "run": str(path.parent), "tmp": str(tmp_path / "out")}
        assert main([part.format(**fields) for part in CLI_LOADERS[loader].split()]) == 2
        message = capsys.readouterr().err.strip()
        assert not (tmp_path / "out").exists()  # nothing written
    assert "\n" not in message and str(path) in message
    assert "non-finite values (NaN/inf) in " + named in message


# ------------------------------------------------------------------ a small file declaring a huge model


@contextlib.contextmanager
def _address_space_limit(extra_mib: int) -> Iterator[None]:
    """This process may map at most ``extra_mib`` MiB more than now (RLIMIT_AS, soft; restored after): a
    regression fails its allocation instead of taking gigabytes of the machine's memory."""
    vm_kib = next(
        int(line.split()[1])
        for line in Path("/proc/self/status").read_text().splitlines()
        if line.startswith("VmSize:")
    )
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = (vm_kib + extra_mib * 1024) * 1024
    resource.setrlimit(
        resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard)
    )
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


HUGE = {  # config key -> a declared value far beyond the file's tensors
    "embed_dims": 2**20,
    "num_queries": 2**30,
    "num_layers": 2**20,
}


def _declaring(path: Path, key: str, value: int) -> Path:
    """A 3.5 KB checkpoint of a TINY head whose model config declares ``key = value``."""
    payload = {
        "format": checkpoint.CHECKPOINT_FORMAT,
        "model": {
            "head.query_embedding.weight": torch.zeros(TINY.num_queries, 2 * TINY.embed_dims),
            "head.layers.0.norm1.weight": torch.ones(TINY.embed_dims),
        },
        "step": 0,
        "model_config": {**dataclasses.asdict(TINY), key: value},
    }
    return _run_folder(path, payload)


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads VmSize from /proc")
@pytest.mark.usefixtures("_restore_threads")
@pytest.mark.parametrize("loader", ["detr3d.load_model", "evaluate", "train --resume"])
@pytest.mark.parametrize(("key", "value"), list(HUGE.items()))
def test_a_small_file_declaring_a_huge_model_is_refused_before_building_it(
    key, value, loader, tmp_path, capsys
):
    path = _declaring(tmp_path / "run", key, value)
    assert path.stat().st_size < 4096
    argv = {
        "evaluate": ["evaluate", "--checkpoint", str(path), "--output", str(tmp_path / "m.json")],
        "train --resume": ["train", "--resume", "--out", str(path.parent), "--quiet"],
    }.get(loader)
    start = time.perf_counter()
    with _address_space_limit(768):  # main: 4.1 GB for embed_dims = 2**20 (then a failed allocation here)
        if argv is None:
            with pytest.raises(CheckpointError) as info:
                detr3d.load_model(path)
            message = str(info.value)
        else:
            assert main([*argv, "--threads", "1"]) == 2
            message = capsys.readouterr().err.strip()
    assert time.perf_counter() - start < 2  # main: 13.6 s for embed_dims = 2**20 (without the limit)
    assert f"model_config.{key} = {value} does not fit the weights" in message
    assert str(path) in message and "\n" not in message
