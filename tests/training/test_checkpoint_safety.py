"""SECURITY.md's checkpoint claims, tested by behaviour (issue #16, item 7).

1. Every entry point that reads a checkpoint refuses a file holding a pickled object, before the object's
   code runs: the test files carry a payload whose unpickling writes a marker file (the control test shows
   that plain ``torch.load`` / ``pickle.load`` do run it), and each loader must raise an error naming the
   file while the marker stays absent. ``convert-checkpoint --unsafe-load`` is the one, opt-in, exception.
2. A checkpoint write interrupted at any stage (an exception or Ctrl-C during the temp-file write, at the
   fsync, at ``os.replace``; a SIGKILL at each of these) keeps the previous checkpoint intact.
"""

from __future__ import annotations

import os
import pickle
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import pytest
import torch

import detr3d
from detr3d.cli import main
from detr3d.config import Config, ModelConfig, TrainConfig, save_config
from detr3d.convert import read_source_checkpoint
from detr3d.models.detector import build_model
from detr3d.training import checkpoint
from detr3d.training.checkpoint import RefusedCheckpointError
from detr3d.training.loop import train

# ------------------------------------------------------------------------------------- pickled payloads


class _RunsCode:
    """Unpickles as ``exec(code)``: the code writes ``marker`` (the classic pickle payload, made harmless)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('the payload ran')",))


def _payload(marker: Path) -> dict:
    """A checkpoint dict that would pass every format check, with the payload next to the weights."""
    return {
        "format": checkpoint.CHECKPOINT_FORMAT,
        "model": {"w": torch.ones(2)},
        "step": 1,
        "model_config": {},
        "meta": _RunsCode(marker),
    }


WRITERS: dict[str, Callable[[dict, Path], None]] = {
    "zip": lambda obj, path: torch.save(obj, path),  # torch.save's format
    "legacy": lambda obj, path: torch.save(obj, path, _use_new_zipfile_serialization=False),
    "pickle": lambda obj, path: path.write_bytes(pickle.dumps(obj, protocol=2)),  # a bare pickle
}


class Evil(NamedTuple):
    path: Path  # a checkpoint file carrying the payload, in a run folder with a config.json
    marker: Path  # the file its unpickling writes
    kind: str  # a key of WRITERS


@pytest.fixture(params=list(WRITERS))
def evil(request, tmp_path) -> Evil:
    marker = tmp_path / "marker"
    path = tmp_path / "run" / "last.pth"
    path.parent.mkdir()
    WRITERS[request.param](_payload(marker), path)
    save_config(Config(), path.parent / "config.json")  # for --resume: a complete run folder
    return Evil(path, marker, request.param)


def test_the_payload_runs_when_unpickled(evil):
    """The control: the files really are malicious, so the refusals below are meaningful."""
    if evil.kind == "pickle":
        pickle.loads(evil.path.read_bytes())
    else:
        torch.load(evil.path, weights_only=False)
    assert evil.marker.read_text() == "the payload ran"


def _resume_training(path: Path) -> object:
    """`detr3d.training.loop.train` resuming the run folder of ``path`` (its last.pth)."""
    model = build_model(ModelConfig(depth=18, num_queries=4, num_layers=1, embed_dims=32))
    return train(model, None, TrainConfig(progress=False), path.parent, resume=True)


LIBRARY_LOADERS: dict[str, Callable[[Path], object]] = {
    "load_checkpoint": checkpoint.load_checkpoint,
    "train(resume=True)": _resume_training,
    "model_from_checkpoint": checkpoint.model_from_checkpoint,
    "detr3d.load_model": detr3d.load_model,
    "read_torch_file": checkpoint.read_torch_file,
    "convert.read_source_checkpoint": read_source_checkpoint,
}


@pytest.mark.parametrize("loader", list(LIBRARY_LOADERS))
def test_library_loaders_refuse_pickled_objects(evil, loader):
    path, marker, _ = evil
    with pytest.raises(RefusedCheckpointError, match=re.escape(str(path))) as info:
        LIBRARY_LOADERS[loader](path)
    assert "refused" in str(info.value) and "\n" not in str(info.value)
    assert not marker.exists()


CLI_LOADERS: dict[str, str] = {  # {ckpt}: the file, {run}: its folder, {tmp}: a scratch folder
    "evaluate": "evaluate --checkpoint {ckpt} --output {tmp}/m.json --threads 1",
    "predict": "predict --checkpoint {ckpt} --output {tmp}/r.json --threads 1",
    "visualize": "visualize --checkpoint {ckpt} --out-dir {tmp}/viz --threads 1",
    "train --resume": "train --resume --out {run} --quiet --threads 1",
    "convert-checkpoint": "convert-checkpoint {ckpt} {tmp}/converted.pth",
}


@pytest.fixture
def _restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.mark.usefixtures("_restore_threads")
@pytest.mark.parametrize("command", list(CLI_LOADERS))
def test_commands_refuse_pickled_objects(evil, command, tmp_path, capsys):
    path, marker, _ = evil
    fields = {"ckpt": str(path), "run": str(path.parent), "tmp": str(tmp_path / "out")}
    assert main([part.format(**fields) for part in CLI_LOADERS[command].split()]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "refused" in err
    assert not marker.exists()
    assert not (tmp_path / "out").exists()  # nothing written either


def test_nuscenes_eval_refuses_a_pickle_as_results(evil, tmp_path, capsys):
    """The submission is read with json (which cannot run code); a pickle given there is named and refused."""
    pytest.importorskip("nuscenes")
    path, marker, _ = evil
    assert main(["nuscenes-eval", "--root", str(tmp_path), "--results", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "not JSON; expected a nuScenes submission JSON" in err
    assert not marker.exists()


def test_unsafe_load_is_opt_in(evil, tmp_path, capsys):
    """--unsafe-load does what SECURITY.md warns about: it unpickles the file, payload included (then the
    conversion fails: the file is no DETR3D checkpoint). Without the flag the refusal names the way out."""
    path, marker, _ = evil
    assert main(["convert-checkpoint", str(path), str(tmp_path / "a.pth")]) == 2
    assert "--unsafe-load" in capsys.readouterr().err and not marker.exists()
    assert main(["convert-checkpoint", str(path), str(tmp_path / "b.pth"), "--unsafe-load"]) == 2
    assert marker.exists()


# ----------------------------------------------------------------------------- interrupted checkpoint writes


def _good(step: int) -> dict:
    return {
        "format": checkpoint.CHECKPOINT_FORMAT,
        "model": {"w": torch.full((3,), float(step))},
        "step": step,
    }


def _assert_old_checkpoint_intact(path: Path, old_bytes: bytes) -> None:
    assert path.read_bytes() == old_bytes  # not replaced, not even partly
    loaded = checkpoint.load_checkpoint(path)
    assert loaded["step"] == 1 and torch.equal(loaded["model"]["w"], torch.full((3,), 1.0))


def _half_written(payload, f):
    f.write(b"PK\x03\x04" + b"half a checkpoint" * 100)  # part of the new file reaches the disk


STAGES = ("write", "fsync", "replace")


def _interrupt(monkeypatch, stage: str, hook: Callable[[], None]) -> None:
    """Make ``save_checkpoint`` call ``hook`` at ``stage``: half way through the temp-file write, in the
    fsync of the complete temp file, or at the ``os.replace`` that would put it in place."""
    if stage == "write":

        def write(payload, f):
            _half_written(payload, f)
            f.flush()  # it reaches the file, not only Python's buffer
            hook()

        monkeypatch.setattr(checkpoint, "_write_payload", write)
    else:
        real = {"fsync": os.fsync, "replace": os.replace}[stage]

        def interrupted(*args):
            hook()
            return real(*args)

        monkeypatch.setattr(os, stage, interrupted)


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()], ids=["OSError", "Ctrl-C"])
@pytest.mark.parametrize("stage", STAGES)
def test_interrupted_write_keeps_the_old_checkpoint_and_cleans_up(tmp_path, monkeypatch, stage, error):
    path = checkpoint.save_checkpoint(_good(1), tmp_path / "last.pth")
    old_bytes = path.read_bytes()

    def fail():
        raise error

    _interrupt(monkeypatch, stage, fail)
    with pytest.raises(type(error)):
        checkpoint.save_checkpoint(_good(2), path)
    monkeypatch.undo()
    _assert_old_checkpoint_intact(path, old_bytes)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pth"]  # the temp file was removed


def test_interrupted_after_the_replace_leaves_the_new_checkpoint(tmp_path, monkeypatch):
    """Past ``os.replace`` (at the folder's fsync) the new file is complete and in place."""
    path = checkpoint.save_checkpoint(_good(1), tmp_path / "last.pth")

    def fail(folder):
        raise KeyboardInterrupt

    monkeypatch.setattr("detr3d.io._fsync_directory", fail)
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save_checkpoint(_good(2), path)
    assert checkpoint.load_checkpoint(path)["step"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pth"]


def _wait(pid: int, timeout: float = 120.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return status
        time.sleep(0.01)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    raise AssertionError(f"the writer process {pid} did not finish")


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
@pytest.mark.parametrize("stage", STAGES)
def test_write_killed_keeps_the_old_checkpoint(tmp_path, monkeypatch, stage):
    """SIGKILL (unlike an exception, nothing can clean up) of a writer process at each stage: the previous
    checkpoint stays intact, the hidden temp file ``.last.pth.tmp-PID`` of the dead writer is left behind
    (partial, or complete but never renamed), nothing reads it, and the next save and load work.

    The writer is a fork of this process that only runs Python file code (the payload is serialised in
    advance), so the fork is safe in a process that has torch threads."""
    path = checkpoint.save_checkpoint(_good(1), tmp_path / "last.pth")
    old_bytes = path.read_bytes()
    new_bytes = checkpoint.save_checkpoint(_good(2), tmp_path / "new.pth").read_bytes()
    (tmp_path / "new.pth").unlink()
    pid = os.fork()
    if pid == 0:  # the writer: dies at the stage, never returns into pytest
        try:
            monkeypatch.setattr(checkpoint, "_write_payload", lambda payload, f: f.write(new_bytes))
            _interrupt(monkeypatch, stage, lambda: os.kill(os.getpid(), signal.SIGKILL))
            checkpoint.save_checkpoint(_good(2), path)
        finally:
            os._exit(1)  # only reached when the stage was never reached
    status = _wait(pid)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, f"stage {stage!r} not reached"
    _assert_old_checkpoint_intact(path, old_bytes)
    leftovers = [p for p in tmp_path.iterdir() if p.name != "last.pth"]
    assert [p.name for p in leftovers] == [f".last.pth.tmp-{pid}"]
    written = leftovers[0].read_bytes()
    if stage == "write":  # half a file; nothing loads it unless asked to by its name
        assert written.startswith(b"PK\x03\x04half a checkpoint") and written != new_bytes
        with pytest.raises(checkpoint.CheckpointError, match=re.escape(leftovers[0].name)):
            checkpoint.load_checkpoint(leftovers[0])
    else:
        assert written == new_bytes
    checkpoint.save_checkpoint(_good(3), path)
    assert checkpoint.load_checkpoint(path)["step"] == 3
    assert leftovers[0].exists()  # not cleaned up by later saves (another process id)
