"""Files written once, safely, and read strictly: atomic replacement, strict JSON, clear errors.

Every file this package writes (checkpoints, configs, metrics, submissions, exported tables) goes through
`atomic_write`, so a crash leaves the previous file or the new one, never a partial file. `read_json` and
`check_output_path` turn a missing, empty, truncated or wrong-kind file (a checkpoint given as JSON, a folder
given as a file) into one error naming the file and what was expected.
"""

from __future__ import annotations

import codecs
import json
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

__all__ = ["atomic_write", "check_output_path", "describe_content", "json_safe", "read_json", "write_json"]


def _fsync_directory(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: some file systems refuse directory fsync)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_output_path(path: str | os.PathLike, what: str, *, folder: bool = False) -> Path:
    """``path`` as a Path once it is known that it can be written as a file (``folder``: created as a
    folder): `IsADirectoryError` / `NotADirectoryError` naming ``what`` when it is a folder (a file), or
    lies below a file. Commands call it before long work, so that hours of evaluation do not end in a
    failed write."""
    if path == "":  # Path("") is the current folder
        raise ValueError(f"{what}: expected a path, got an empty string")
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{what} {str(path)!r}: is a file; expected a folder (created if missing)")
    if not folder and path.is_dir():
        raise IsADirectoryError(f"{what} {str(path)!r}: is a folder; expected the path of a file to write")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(f"{what} {str(path)!r}: {str(parent)!r} is a file, not a folder")
            break
    return path


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(f)`` on a binary temp file next to ``path``, fsync it, then rename it over ``path``.

    The parent folder is created. On any error (or interruption: KeyboardInterrupt) the temp file is
    removed and ``path`` is left as it was. A killed process (SIGKILL, power loss) cannot clean up: it
    leaves ``path`` intact and a hidden ``.NAME.tmp-PID`` next to it, which nothing reads and which is safe
    to delete (only a later write by a process with the same id replaces it).
    """
    path = check_output_path(path, "output")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)
    return path


def json_safe(value: Any) -> Any:
    """Recursively: NaN/inf -> None, numpy scalars/arrays and tensors -> Python values, tuples -> lists."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, torch.Tensor | np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def describe_content(head: bytes) -> str:
    """What the first bytes of a file look like, for error messages ("a zip archive (a PyTorch
    checkpoint?)", "JSON text", ...)."""
    if not head:
        return "empty (0 bytes)"
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (a PyTorch checkpoint?)"
    if head.startswith(b"\x80"):
        return "a pickle (a PyTorch checkpoint?)"
    if head.startswith(b"\xff\xd8\xff"):
        return "a JPEG image"
    if head.startswith(b"\x89PNG"):
        return "a PNG image"
    try:  # incremental: a character cut at the end of ``head`` is not an error
        text = codecs.getincrementaldecoder("utf-8")().decode(head, final=False).lstrip()
    except UnicodeDecodeError:
        return "binary data"
    if "\x00" in text:
        return "binary data"
    return "JSON text" if text[:1] in ("{", "[") else "text"


def read_json(path: str | os.PathLike, what: str, expected: str) -> Any:
    """The JSON value in the file ``path``. ``FileNotFoundError`` / ``IsADirectoryError`` when it is missing
    or a folder, ``ValueError`` when it is empty, not UTF-8 text (e.g. a checkpoint) or not valid JSON
    (e.g. truncated); each names ``what``, the file and ``expected``."""
    path = Path(path)
    label = f"{what} {str(path)!r}"
    if path.is_dir():
        raise IsADirectoryError(f"{label}: is a folder; expected {expected}")
    if not path.is_file():
        raise FileNotFoundError(f"{label}: no such file; expected {expected}")
    data = path.read_bytes()
    if not data.strip():
        raise ValueError(f"{label}: is empty; expected {expected}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(
            f"{label}: is {describe_content(data[:64])}, not JSON; expected {expected}"
        ) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{label}: not valid JSON, truncated? ({err}); expected {expected}") from None


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> Path:
    """``obj`` as strict JSON (NaN/inf as null, see `json_safe`), written atomically."""
    text = json.dumps(json_safe(obj), indent=indent, allow_nan=False) + "\n"
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))
