"""The training log: JSON lines in ``OUT/log.jsonl`` (always) and TensorBoard scalars (on request)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from detr3d.io import json_safe

__all__ = ["LOG_NAME", "open_log", "summary_writer"]

LOG_NAME = "log.jsonl"


class _JsonLog:
    """Append-only JSON lines, flushed per line (NaN becomes null)."""

    def __init__(self, path: Path) -> None:
        self.file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed by close()

    def write(self, record: dict[str, Any]) -> None:
        self.file.write(json.dumps(json_safe(record)) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def summary_writer() -> type:
    """TensorBoard's ``SummaryWriter`` (optional: only with train.tensorboard), else an ImportError saying
    what to install; `run_training` asks before it writes anything."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise ImportError(
            "tensorboard: TrainConfig.tensorboard / --tensorboard needs the tensorboard package "
            f"(pip install tensorboard); {err}"
        ) from err
    return SummaryWriter


class _TensorBoardLog:
    """The numeric fields of the "train" records as TensorBoard scalars (``train/loss`` ...) per step."""

    def __init__(self, path: Path) -> None:
        self.writer = summary_writer()(log_dir=str(path))

    def write(self, record: dict[str, Any]) -> None:
        if record.get("event") != "train":
            return
        for key, value in record.items():
            if (
                key not in ("event", "step", "time")
                and isinstance(value, int | float)
                and math.isfinite(value)
            ):
                self.writer.add_scalar(f"train/{key}", value, record["step"])
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class _Logs:
    """Every record to each of several logs (none: the log of ranks other than 0)."""

    def __init__(self, *logs: Any) -> None:
        self.logs = logs

    def write(self, record: dict[str, Any]) -> None:
        for log in self.logs:
            log.write(record)

    def close(self) -> None:
        for log in self.logs:
            log.close()


def open_log(out: Path, tensorboard: bool, writer: bool = True) -> _Logs:
    """The run's log in ``out``: log.jsonl, plus TensorBoard in ``out/tensorboard`` when asked; a log that
    writes nothing when this process is not the ``writer`` (distributed ranks other than 0)."""
    if not writer:
        return _Logs()
    log = _JsonLog(out / LOG_NAME)
    if not tensorboard:
        return _Logs(log)
    try:
        return _Logs(log, _TensorBoardLog(out / "tensorboard"))
    except ImportError:
        log.close()
        raise
