"""The run configuration, the only place settings are defined and validated: model, data, optimiser and
schedule, and run settings, read from and written to JSON.

- `ModelConfig` (section ``model``), `DataConfig` (``data``), `TrainConfig` (``train``), `RunConfig`
  (``run``), composed by `Config`. Each dataclass checks its own values (`__post_init__`), so a config is
  valid however it was made; checkpoints store the sections as dicts and rebuild them here.
- The shipped files live in ``detr3d/configs/`` (`shipped_configs`): ``demo`` (the CPU demo: the only
  definition of ``detr3d demo``), ``detr3d_r50_nuscenes`` (the paper's schedule on R50) and the three
  published models, ``detr3d_r101_dcn``, ``detr3d_r101_dcn_cbgs`` and ``detr3d_vovnet99_trainval``.
- `load_config(path_or_name, overrides)`: a JSON file (or a shipped name) plus ``SECTION.KEY=VALUE``
  overrides (`parse_override`: the value is a JSON literal, else a string). Keys a file leaves out keep the
  dataclass defaults. Unknown keys and wrong types are a ``ValueError`` naming the dotted key.
- `Config.to_dict` / `config_from_dict` round-trip; `save_config` writes the ``config.json`` every training
  run leaves next to its checkpoint.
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

from detr3d.datasets.rig import scaled_image_size
from detr3d.datasets.sample import NORMALIZATIONS as IMAGE_NORMALIZATIONS
from detr3d.io import read_json, write_json
from detr3d_ops._messages import shown

__all__ = [
    "CONFIG_NAME",
    "Config",
    "DataConfig",
    "ModelConfig",
    "RunConfig",
    "TrainConfig",
    "apply_overrides",
    "config_from_dict",
    "config_path",
    "load_config",
    "parse_override",
    "save_config",
    "section_from_dict",
    "shipped_configs",
]

#: The file ``detr3d train`` writes into the run directory, next to last.pth.
CONFIG_NAME = "config.json"

DATASETS = ("synthetic", "nuscenes")
NORMALIZATIONS = tuple(IMAGE_NORMALIZATIONS)
BACKBONES = ("resnet", "vovnet")
DEVICES = ("cpu", "cuda")
REFERENCE_INITS = ("paper", "uniform")
PRECISIONS = ("float32", "bfloat16")
DEPTHS = (18, 34, 50, 101)
NORMS = ("frozen", "batch")
STYLES = ("pytorch", "caffe")


#: Seeds are 63-bit (`torch.Generator.manual_seed` and the stream's seed mixing take int64).
MAX_SEED = 2**63 - 1


def _check(ok: bool, name: str, expected: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"{name}: expected {expected}, got {shown(value)}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    """A finite int or float (an int too large for a float is not)."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond the float range
        return False


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, the count PyTorch uses); under `torchrun`, the
    share of one of the node's ``LOCAL_WORLD_SIZE`` processes (at least 1)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    local_world = os.environ.get("LOCAL_WORLD_SIZE", "1")
    if not local_world.isdigit() or int(local_world) < 1:
        raise ValueError(
            f"environment variable LOCAL_WORLD_SIZE: expected a positive int, got {local_world!r}"
        )
    return max(1, cores // int(local_world))


def threads_to_use(threads: Any, name: str) -> int:
    """The torch threads ``threads`` asks for: 0 means every usable core (`usable_cores`), else a count up to
    that; anything else is a ValueError naming ``name`` (``threads`` of `RunConfig`, ``--threads``).
    Oversubscribing the cores makes PyTorch's OpenMP kernels several times slower, so it is refused."""
    cores = usable_cores()
    _check(
        _is_int(threads) and 0 <= threads <= cores,
        name,
        f"0 (all {cores} usable cores) or a count from 1 to {cores}",
        threads,
    )
    return threads or cores


@dataclass
class ModelConfig:
    """The network (`detr3d.models.build_model`). The defaults are the paper's R50 setup (pretrained-weight
    style: frozen stem + layer1, frozen BatchNorm, 900 queries, 6 layers, 256 channels).

    ``backbone`` "resnet" (``depth`` 18/34/50/101) or "vovnet" (VoVNetV2-99 with eSE, DD3D's, the
    published test-set model's); ``stage_with_dcn`` which ResNet stages use modulated deformable
    convolutions (DCNv2) in their 3x3 convs (the published R101: the last two); ``normalization`` the input
    convention the weights expect (`detr3d.datasets.sample.NORMALIZATIONS`: every dataset feeding this
    model normalises its images so); ``frozen_stages`` stages with frozen weights (-1: none); ``norm``
    "frozen" or "batch" BatchNorm, ``norm_eval`` keeps BatchNorm statistics fixed in training; ``style``
    where the ResNet bottleneck strides ("pytorch" in the 3x3, "caffe" in the 1x1); ``reference_init`` the
    query priors' init ("paper" or "uniform" over the BEV range); ``dropout`` of the decoder layers. Not in
    the paper, off by default: ``dense_head`` the auxiliary centre-heatmap head (`detr3d.models.dense_head`)
    and ``num_proposals`` extra queries per sample from its heatmap peaks (`detr3d.models.proposals`).
    """

    backbone: str = "resnet"
    depth: int = 50
    stage_with_dcn: tuple[bool, bool, bool, bool] = (False, False, False, False)
    normalization: str = "pytorch"
    num_queries: int = 900
    num_layers: int = 6
    embed_dims: int = 256
    frozen_stages: int = 1
    norm: str = "frozen"
    norm_eval: bool = True
    style: str = "pytorch"
    reference_init: str = "paper"
    dropout: float = 0.1
    dense_head: bool = False
    num_proposals: int = 0

    def __post_init__(self) -> None:
        _check(self.backbone in BACKBONES, "backbone", f"one of {BACKBONES}", self.backbone)
        _check(self.depth in DEPTHS, "depth", f"one of {DEPTHS}", self.depth)
        self.stage_with_dcn = tuple(self.stage_with_dcn)
        _check(
            len(self.stage_with_dcn) == 4 and all(isinstance(v, bool) for v in self.stage_with_dcn),
            "stage_with_dcn",
            "4 booleans (one per ResNet stage)",
            self.stage_with_dcn,
        )
        if any(self.stage_with_dcn) and (self.backbone != "resnet" or self.depth < 50):
            raise ValueError("stage_with_dcn: DCN is built into ResNet-50/101 bottlenecks only")
        _check(
            self.normalization in NORMALIZATIONS,
            "normalization",
            f"one of {NORMALIZATIONS}",
            self.normalization,
        )
        for name in ("num_queries", "num_layers", "embed_dims"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 1, name, "a positive int", value)
        _check(self.embed_dims % 8 == 0, "embed_dims", "a multiple of 8 (8 attention heads)", self.embed_dims)
        _check(
            _is_int(self.frozen_stages) and -1 <= self.frozen_stages <= 4,
            "frozen_stages",
            "an int in -1 .. 4",
            self.frozen_stages,
        )
        _check(self.norm in NORMS, "norm", f"one of {NORMS}", self.norm)
        _check(self.style in STYLES, "style", f"one of {STYLES}", self.style)
        _check(
            self.reference_init in REFERENCE_INITS,
            "reference_init",
            f"one of {REFERENCE_INITS}",
            self.reference_init,
        )
        _check(
            _is_number(self.dropout) and 0.0 <= self.dropout < 1.0,
            "dropout",
            "a number in [0, 1)",
            self.dropout,
        )
        _check(
            _is_int(self.num_proposals) and self.num_proposals >= 0,
            "num_proposals",
            "a non-negative int",
            self.num_proposals,
        )
        if self.num_proposals and not self.dense_head:
            raise ValueError("num_proposals: needs dense_head=true (the proposals are its heatmap peaks)")


@dataclass
class TrainConfig:
    """Optimisation (defaults: the original DETR3D config, except the step counts and batch size).

    AdamW at ``lr`` (the backbone at ``lr * backbone_lr_mult``), ``weight_decay``, gradient clipping at
    ``grad_clip``; ``total_steps`` the schedule length (the cosine to ``min_lr_ratio`` ends there, training
    stops there); ``warmup_steps`` linear warm-up from ``warmup_ratio * lr``; ``batch_size`` per process;
    ``seed`` of the sample order, augmentation and init; ``log_every`` / ``checkpoint_every`` steps between
    log.jsonl lines / last.pth writes; ``photometric`` and ``grid_mask`` the augmentation; ``progress`` the
    progress bar; ``dense_weight`` the dense head's loss against the set loss and ``dense_depth_weight``
    its depth L1 against its heatmap focal loss (models with a dense head); ``precision`` "bfloat16" runs
    the forward under CPU autocast (convolutions and linears in bfloat16; the sampling op, losses,
    parameters and optimiser state in float32); ``tensorboard`` also writes the log's scalars to
    ``OUT/tensorboard`` (needs the tensorboard package).
    """

    lr: float = 2e-4
    weight_decay: float = 0.01
    backbone_lr_mult: float = 0.1
    grad_clip: float = 35.0
    warmup_steps: int = 500
    warmup_ratio: float = 1.0 / 3.0
    total_steps: int = 10_000
    min_lr_ratio: float = 1e-3
    batch_size: int = 1
    num_workers: int = 0
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    photometric: bool = True
    grid_mask: bool = True
    progress: bool = True
    dense_weight: float = 1.0
    dense_depth_weight: float = 5.0
    precision: str = "float32"
    tensorboard: bool = False

    def __post_init__(self) -> None:
        _check(self.precision in PRECISIONS, "precision", f"one of {PRECISIONS}", self.precision)
        for name in ("lr", "grad_clip"):
            value = getattr(self, name)
            _check(_is_number(value) and value > 0, name, "a positive number", value)
        for name in ("total_steps", "batch_size", "log_every", "checkpoint_every"):
            value = getattr(self, name)
            _check(_is_int(value) and value > 0, name, "a positive int", value)
        for name in ("warmup_steps", "num_workers"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 0, name, "a non-negative int", value)
        _check(
            _is_int(self.seed) and 0 <= self.seed <= MAX_SEED, "seed", "an int in 0 .. 2**63 - 1", self.seed
        )
        for name in ("weight_decay", "backbone_lr_mult", "dense_weight", "dense_depth_weight"):
            value = getattr(self, name)
            _check(_is_number(value) and value >= 0, name, "a non-negative number", value)
        _check(
            _is_number(self.warmup_ratio) and 0.0 < self.warmup_ratio <= 1.0,
            "warmup_ratio",
            "a number in (0, 1]",
            self.warmup_ratio,
        )
        _check(
            _is_number(self.min_lr_ratio) and 0.0 <= self.min_lr_ratio <= 1.0,
            "min_lr_ratio",
            "a number in [0, 1]",
            self.min_lr_ratio,
        )


@dataclass
class DataConfig:
    """The training data.

    ``dataset`` "synthetic" (the embedded dataset) or "nuscenes" (``root`` / ``version`` tables);
    ``split`` the training split (None: "train" (synthetic) or "mini_train" (nuScenes)) and ``val_split``
    the one ``detr3d demo`` evaluates on (None: "val" or "mini_val"); ``image_scale`` of 1600x900, at most 1
    (None: the stored nuScenes size; the synthetic dataset then uses 0.14); ``num_samples`` / ``val_samples`` of
    the synthetic splits (None: all); ``cbgs`` class-balanced grouping and sampling of the training
    split (mmdet3d's ``CBGSDataset``: every class as frequent as the most frequent one, by duplicating
    samples); ``skip_bad_samples`` drops nuScenes samples with missing images and replaces
    undecodable ones (counted, with a warning) instead of stopping with an error; ``render_cache_mb``
    the MiB of rendered samples the synthetic dataset keeps in memory per split and process (0: none;
    `detr3d.datasets.synthetic.cache`; nuScenes samples are read from files, so it does not apply to them and
    the demo config's value carries over harmlessly to ``--data nuscenes``).
    """

    dataset: str = "synthetic"
    root: str | None = None
    version: str = "v1.0-mini"
    split: str | None = None
    val_split: str | None = None
    image_scale: float | None = 0.14
    num_samples: int | None = None
    val_samples: int | None = None
    cbgs: bool = False
    skip_bad_samples: bool = False
    render_cache_mb: float = 0.0

    def __post_init__(self) -> None:
        _check(self.dataset in DATASETS, "dataset", f"one of {DATASETS}", self.dataset)
        _check(
            _is_number(self.render_cache_mb) and self.render_cache_mb >= 0,
            "render_cache_mb",
            "a non-negative number of MiB",
            self.render_cache_mb,
        )
        if self.image_scale is not None:
            scaled_image_size(self.image_scale)  # the rig's bounds: a positive size, at most 1600x900
        for name in ("num_samples", "val_samples"):
            value = getattr(self, name)
            _check(value is None or (_is_int(value) and value >= 1), name, "a positive int or null", value)


@dataclass
class RunConfig:
    """Where and how long: ``out`` the run directory; ``epochs`` when set fixes the schedule length,
    ``train.total_steps = ceil(epochs * len(train set) / batch_size)``; ``time_budget_s`` stops (and saves)
    when training has taken that long; ``fit_schedule_to_budget`` (with a budget) sets
    ``train.total_steps`` from the measured step time, before and while training, so that the warm-up +
    cosine schedule ends with the budget; ``threads`` torch threads, at most `usable_cores` (0: all of them,
    whatever else runs: on a shared machine give a count); ``device`` where the model runs ("cuda": the
    sampling op then takes its pure-PyTorch reference path)."""

    out: str = "runs/train"
    epochs: float | None = None
    time_budget_s: float | None = None
    fit_schedule_to_budget: bool = False
    threads: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("epochs", "time_budget_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number or null, got {value!r}")
        _check(self.out != "", "out", "a folder path (an empty one would be the current folder)", self.out)
        threads_to_use(self.threads, "threads")
        _check(self.device in DEVICES, "device", f"one of {DEVICES}", self.device)
        if self.fit_schedule_to_budget and self.time_budget_s is None:
            raise ValueError("fit_schedule_to_budget: needs time_budget_s")
        if self.fit_schedule_to_budget and self.epochs is not None:
            raise ValueError("fit_schedule_to_budget: give epochs or a fitted schedule, not both")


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
    if typing.get_origin(hint) is tuple:
        return f"a list of {len(args)} {_type_name(args[0])}"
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
    elif typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if isinstance(value, list | tuple) and len(value) == len(args):
            return tuple(
                _coerce(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
    else:
        if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
            try:
                return float(value)
            except OverflowError:  # an int beyond the float range
                raise ValueError(f"{key}: expected float, got {shown(value)}, too large for one") from None
        if (hint is bool and isinstance(value, bool)) or (hint is str and isinstance(value, str)):
            return value
        if hint is int and _is_int(value):
            if value.bit_length() > 63:  # torch and numpy take int64
                raise ValueError(
                    f"{key}: expected an int of at most 64 bits (-2**63 .. 2**63 - 1), got {shown(value)}"
                )
            return value
    raise ValueError(f"{key}: expected {_type_name(hint)}, got {shown(value)} ({type(value).__name__})")


def section_from_dict(cls: type, values: Any, name: str) -> Any:
    """One section dataclass (e.g. `ModelConfig`) from its dict, validated; errors name ``name.KEY``."""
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
            kwargs[key] = section_from_dict(_SECTIONS[key], value, key)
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
        raise ValueError(f"--set {shown(text)}: expected SECTION.KEY=VALUE, e.g. model.num_queries=300")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    except ValueError as err:  # an integer literal beyond Python's int_max_str_digits
        raise ValueError(f"{key}: expected a value of its type, got a {len(raw)}-character number") from err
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


_EXPECTED_CONFIG = "a JSON config (a JSON object with the sections model, data, train, run)"


def config_path(name_or_path: str | os.PathLike) -> Path:
    """An existing file path as given, else the shipped config of that name (``demo``, ``demo.json``)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    if path.is_dir():
        raise IsADirectoryError(f"config {str(name_or_path)!r}: is a folder; expected {_EXPECTED_CONFIG}")
    name = path.name[: -len(".json")] if path.name.endswith(".json") else path.name
    if path.parent == Path(".") and name in shipped_configs():
        return Path(str(resources.files("detr3d").joinpath("configs", f"{name}.json")))
    raise FileNotFoundError(
        f"config {str(name_or_path)!r}: no such file; expected a JSON config file or one of the shipped "
        f"configs ({', '.join(shipped_configs())})"
    )


def load_config(name_or_path: str | os.PathLike, overrides: Iterable[str] = ()) -> Config:
    """The `Config` of a JSON file or shipped name, with ``SECTION.KEY=VALUE`` overrides applied. A file
    that is unreadable, not JSON, or invalid on its own is an error naming it; otherwise an error names
    the overridden key."""
    path = config_path(name_or_path)
    values = read_json(path, "config", _EXPECTED_CONFIG)
    if not isinstance(values, dict):
        raise ValueError(
            f"config {str(path)!r}: holds a JSON {type(values).__name__}; expected {_EXPECTED_CONFIG}"
        )
    try:
        return config_from_dict(apply_overrides(values, overrides))
    except ValueError:
        try:  # whose fault: the file's (named), or the overrides' (their key is named)
            config_from_dict(values)
        except ValueError as err:
            raise ValueError(f"config {str(path)!r}: {err}") from err
        raise


def save_config(config: Config, path: str | os.PathLike) -> Path:
    """Write ``config`` as indented JSON (atomically); `load_config` reads it back unchanged."""
    return write_json(path, config.to_dict(), indent=2)
