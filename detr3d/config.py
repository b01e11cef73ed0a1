"""One run configuration: model, data, optimiser/schedule and run settings, as JSON files.

`Config` composes `detr3d.engine.ModelConfig` (section ``model``) and `detr3d.engine.TrainConfig`
(section ``train``: optimiser and schedule) with `DataConfig` (``data``) and `RunConfig` (``run``).
The shipped files live in ``detr3d/configs/`` (`shipped_configs`): ``detr3d_r101_nuscenes``,
``detr3d_r50_nuscenes`` (the paper's settings) and ``demo`` (the CPU demo of ``detr3d train``).

- `load_config(path_or_name, overrides)`: a JSON file (or a shipped name) plus ``SECTION.KEY=VALUE``
  overrides (`parse_override`: the value is a JSON literal, else a string). Keys a file leaves out keep the
  dataclass defaults.
- Unknown keys and wrong types are a ``ValueError`` naming the dotted key and the expected type.
- `Config.to_dict` / `config_from_dict` round-trip; `save_config` writes the JSON ``detr3d train`` leaves
  next to its checkpoint (``config.json``).
- `build_dataset`: the training dataset of a `DataConfig`.
"""

from __future__ import annotations

import json
import math
import os
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

from detr3d.engine import ModelConfig, TrainConfig

__all__ = [
    "CONFIG_NAME",
    "Config",
    "DataConfig",
    "RunConfig",
    "apply_overrides",
    "build_dataset",
    "config_from_dict",
    "config_path",
    "load_config",
    "parse_override",
    "save_config",
    "shipped_configs",
]

#: The file ``detr3d train`` writes into the run directory, next to last.pth.
CONFIG_NAME = "config.json"

_DATASETS = ("synthetic", "nuscenes")
_NORMALIZATIONS = ("pytorch", "caffe")


@dataclass
class DataConfig:
    """The training data.

    ``dataset`` "synthetic" (the embedded dataset) or "nuscenes" (``root`` / ``version`` tables);
    ``split`` None: "train" (synthetic) or "mini_train" (nuScenes); ``image_scale`` of 1600x900 (None:
    the stored nuScenes size; the synthetic dataset then uses 0.14); ``num_samples`` of the synthetic split
    (None: all); ``normalization`` of nuScenes images (None: pytorch; caffe for caffe-style backbones).
    """

    dataset: str = "synthetic"
    root: str | None = None
    version: str = "v1.0-mini"
    split: str | None = None
    image_scale: float | None = 0.14
    num_samples: int | None = None
    normalization: str | None = None

    def __post_init__(self) -> None:
        if self.dataset not in _DATASETS:
            raise ValueError(f"dataset: expected one of {_DATASETS}, got {self.dataset!r}")
        if self.image_scale is not None and not (math.isfinite(self.image_scale) and self.image_scale > 0):
            raise ValueError(f"image_scale: expected a positive number or null, got {self.image_scale!r}")
        if self.num_samples is not None and self.num_samples < 1:
            raise ValueError(f"num_samples: expected a positive int or null, got {self.num_samples!r}")
        if self.normalization is not None and self.normalization not in _NORMALIZATIONS:
            raise ValueError(
                f"normalization: expected one of {_NORMALIZATIONS} or null, got {self.normalization!r}"
            )


@dataclass
class RunConfig:
    """Where and how long: ``out`` the run directory; ``epochs`` when set fixes the schedule length,
    ``train.total_steps = ceil(epochs * len(train set) / batch_size)``; ``time_budget_s`` stops (and saves)
    early; ``threads`` torch threads (0: the idle cores)."""

    out: str = "runs/train"
    epochs: float | None = None
    time_budget_s: float | None = None
    threads: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "time_budget_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number or null, got {value!r}")
        if self.threads < 0:
            raise ValueError(f"threads: expected a non-negative int, got {self.threads!r}")


@dataclass
class Config:
    """The whole configuration; sections ``model``, ``data``, ``train`` (optimiser and schedule), ``run``."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    run: RunConfig = field(default_factory=RunConfig)
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Config:
        return config_from_dict(values)


_SECTIONS: dict[str, type] = {
    "model": ModelConfig,
    "data": DataConfig,
    "train": TrainConfig,
    "run": RunConfig,
}
_TOP_LEVEL: dict[str, Any] = {"description": str}


# ---------------------------------------------------------------------------------------------- types


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(hint: Any) -> str:
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        names = [_type_name(a) for a in args if a is not type(None)]
        return " or ".join(names) + (" or null" if type(None) in args else "")
    return getattr(hint, "__name__", str(hint))


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """``value`` as the field type ``hint`` (int -> float widening only), else a ValueError naming ``key``."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(key, value, arg)
            except ValueError:
                continue
    else:
        is_number = isinstance(value, int | float) and not isinstance(value, bool)
        if hint is float and is_number:
            return float(value)
        if (hint is bool and isinstance(value, bool)) or (hint is str and isinstance(value, str)):
            return value
        if hint is int and is_number and isinstance(value, int):
            return value
    raise ValueError(f"{key}: expected {_type_name(hint)}, got {value!r} ({type(value).__name__})")


def _section(name: str, cls: type, values: Any) -> Any:
    if not isinstance(values, Mapping):
        raise ValueError(f"{name}: expected an object of {cls.__name__} keys, got {values!r}")
    hints = _hints(cls)
    known = [f.name for f in fields(cls)]
    kwargs = {}
    for key, value in values.items():
        if key not in hints or key not in known:
            raise ValueError(f"{name}.{key}: unknown key ({cls.__name__} keys: {', '.join(known)})")
        kwargs[key] = _coerce(f"{name}.{key}", value, hints[key])
    try:
        return cls(**kwargs)
    except ValueError as err:  # the dataclass's own range checks name the field; add the section
        raise ValueError(f"{name}.{err}") from err


def config_from_dict(values: Mapping[str, Any]) -> Config:
    """A `Config` from its dict (`Config.to_dict`); missing keys take the defaults, unknown keys and wrong
    types are a ValueError naming the dotted key."""
    if not isinstance(values, Mapping):
        raise ValueError(f"config: expected a JSON object, got {type(values).__name__}")
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key in _SECTIONS:
            kwargs[key] = _section(key, _SECTIONS[key], value)
        elif key in _TOP_LEVEL:
            kwargs[key] = _coerce(key, value, _TOP_LEVEL[key])
        else:
            raise ValueError(f"{key}: unknown key (config keys: {', '.join([*_SECTIONS, *_TOP_LEVEL])})")
    return Config(**kwargs)


# ------------------------------------------------------------------------------------------ overrides


def parse_override(text: str) -> tuple[str, Any]:
    """``"model.num_queries=300"`` -> ``("model.num_queries", 300)``: the value is a JSON literal
    (numbers, true/false, null, quoted strings, lists) when it parses as one, else the text as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"--set {text!r}: expected SECTION.KEY=VALUE, e.g. model.num_queries=300")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


def apply_overrides(values: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """A copy of the config dict ``values`` with ``SECTION.KEY=VALUE`` (or top-level ``KEY=VALUE``)
    overrides applied in order; the keys are checked when the dict becomes a `Config`."""
    out = json.loads(json.dumps(dict(values)))
    for text in overrides:
        key, value = parse_override(text)
        parts = key.split(".")
        if len(parts) == 1:
            if key in _SECTIONS:
                raise ValueError(f"{key}: a section; set one of its keys, e.g. {key}.KEY=VALUE")
            out[key] = value
        elif len(parts) == 2:
            section, name = parts
            if section not in _SECTIONS:
                raise ValueError(f"{key}: unknown section {section!r} (sections: {', '.join(_SECTIONS)})")
            target = out.setdefault(section, {})
            if not isinstance(target, dict):
                raise ValueError(f"{section}: expected an object, got {target!r}")
            target[name] = value
        else:
            raise ValueError(f"{key}: unknown key (expected SECTION.KEY, one dot)")
    return out


# ------------------------------------------------------------------------------------------------ files


def shipped_configs() -> list[str]:
    """Names of the JSON files in ``detr3d/configs/`` (without ``.json``)."""
    folder = resources.files("detr3d").joinpath("configs")
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


def config_path(name_or_path: str | os.PathLike) -> Path:
    """An existing file path as given, else the shipped config of that name (``demo``, ``demo.json``)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    name = path.name[: -len(".json")] if path.name.endswith(".json") else path.name
    if path.parent == Path(".") and name in shipped_configs():
        return Path(str(resources.files("detr3d").joinpath("configs", f"{name}.json")))
    raise FileNotFoundError(
        f"config {str(name_or_path)!r}: no such file (shipped configs: {', '.join(shipped_configs())})"
    )


def load_config(name_or_path: str | os.PathLike, overrides: Iterable[str] = ()) -> Config:
    """The `Config` of a JSON file or shipped name, with ``SECTION.KEY=VALUE`` overrides applied."""
    path = config_path(name_or_path)
    try:
        values = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"config {str(path)!r}: not valid JSON ({err})") from err
    if not isinstance(values, dict):
        raise ValueError(f"config {str(path)!r}: expected a JSON object")
    return config_from_dict(apply_overrides(values, overrides))


def save_config(config: Config, path: str | os.PathLike) -> Path:
    """Write ``config`` as indented JSON (atomically); `load_config` reads it back unchanged."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(config.to_dict(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------- data


def build_dataset(data: DataConfig, seed: int = 0, split: str | None = None) -> Any:
    """The dataset of ``data`` (``split`` overrides ``data.split``); the synthetic one is seeded by ``seed``."""
    split = split or data.split
    if data.dataset == "nuscenes":
        if not data.root:
            raise ValueError("data.root: required with data.dataset = 'nuscenes'")
        from detr3d.datasets.nuscenes import build_nuscenes_dataset

        return build_nuscenes_dataset(
            data.root,
            data.version,
            split or "mini_train",
            image_scale=data.image_scale,
            normalization=data.normalization or "pytorch",
        )
    from detr3d.datasets.synthetic import SyntheticNuScenes

    return SyntheticNuScenes(
        split or "train", num_samples=data.num_samples, image_scale=data.image_scale or 0.14, seed=seed
    )
