"""Whether a state dict can be the weights of `build_model(config)`, and whether they are finite.

A checkpoint's model config is a few numbers; its model can be gigabytes. The sizes that make a model big
(``embed_dims``, ``num_queries``, ``num_layers``; the backbones come in a few fixed sizes) are read off the
head's tensors and compared with the config before any model is built: a 1 KB file declaring ``embed_dims =
2**20`` cost 4 GB and 13.6 s before failing. Non-finite weights (a diverged run's) would load and predict
nothing, without a word: they are found by name.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import asdict
from functools import lru_cache
from typing import Any

import torch

from detr3d.config import ModelConfig
from detr3d.models.detector import build_model

__all__ = ["head_sizes", "model_shapes", "non_finite_problem", "shape_problems", "size_problems"]

_QUERY_EMBEDDING = "head.query_embedding.weight"
_LAYER_INDEX = re.compile(r"^head\.layers\.(\d+)\.")


def head_sizes(state: Mapping[str, torch.Tensor]) -> dict[str, int]:
    """``num_queries``, ``embed_dims`` and ``num_layers`` as the head's tensors give them: the query
    embedding is (num_queries, 2 * embed_dims), the layers are ``head.layers.{i}``. KeyError without the
    query embedding."""
    query = state[_QUERY_EMBEDDING]
    layers = {int(m.group(1)) for k in state if (m := _LAYER_INDEX.match(k))}
    return {
        "num_queries": int(query.shape[0]),
        "embed_dims": int(query.shape[-1]) // 2,
        "num_layers": len(layers),
    }


def size_problems(state: Mapping[str, Any], config: ModelConfig) -> list[str]:
    """The sizes of ``config`` that the head's tensors in ``state`` contradict, each naming the config key,
    the tensor, its shape and the one expected (none: a model built from ``config`` is as big as the
    weights say). Reads shapes only; builds nothing."""
    query = state.get(_QUERY_EMBEDDING)
    if not isinstance(query, torch.Tensor):
        return [f"no tensor {_QUERY_EMBEDDING} (the weights of every detr3d model have one)"]
    shape = tuple(query.shape)
    expected = (config.num_queries, 2 * config.embed_dims)
    problems = [
        f"model_config.{name} = {getattr(config, name)} does not fit the weights: {_QUERY_EMBEDDING} is "
        f"{shape}, expected {expected}"
        for name, dim in (("num_queries", 0), ("embed_dims", 1))
        if len(shape) != 2 or shape[dim] != expected[dim]
    ]
    layers = head_sizes(state)["num_layers"]
    if layers != config.num_layers:
        problems.append(
            f"model_config.num_layers = {config.num_layers} does not fit the weights: they hold {layers} "
            "decoder layers (head.layers.*)"
        )
    return problems


@lru_cache(maxsize=8)
def _shapes(config_items: tuple[tuple[str, Any], ...]) -> dict[str, tuple[int, ...]]:
    with torch.device("meta"):
        model = build_model(ModelConfig(**dict(config_items)))
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def model_shapes(config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of ``build_model(config)``'s state dict, from a meta-device build: no tensor memory, but
    its time grows with ``num_layers`` (and the first meta build in a process takes seconds)."""
    return _shapes(tuple(sorted(asdict(config).items())))


def shape_problems(state: Mapping[str, Any], config: ModelConfig) -> list[str]:
    """Why ``state`` would not load strictly into ``build_model(config)``, one phrase each (none: it would):
    `size_problems` first (so that a config the tensors contradict is never built, not even on the meta
    device), then every key and shape against the meta-device model."""
    not_tensors = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        return [f"{not_tensors[0]}: expected a tensor, got {type(state[not_tensors[0]]).__name__}"]
    sizes = size_problems(state, config)
    if sizes:
        return sizes
    reference = model_shapes(config)
    unexpected = sorted(set(state) - set(reference))
    missing = sorted(set(reference) - set(state))
    wrong = sorted(k for k in set(state) & set(reference) if tuple(state[k].shape) != reference[k])
    problems = []
    if unexpected:
        problems.append(f"{len(unexpected)} keys the model does not have, e.g. {unexpected[:5]}")
    if missing:
        problems.append(f"{len(missing)} model keys missing from the checkpoint, e.g. {missing[:5]}")
    if wrong:
        key = wrong[0]
        problems.append(
            f"{len(wrong)} shape mismatches, e.g. {key}: {tuple(state[key].shape)} vs {reference[key]}"
        )
    return problems


def _tensors(tree: Any, prefix: str) -> Iterator[tuple[str, torch.Tensor]]:
    """(dotted name, tensor) of every tensor in nested dicts / lists / tuples."""
    if isinstance(tree, torch.Tensor):
        yield prefix, tree
    elif isinstance(tree, Mapping):
        for key, value in tree.items():
            yield from _tensors(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(tree, list | tuple):
        for i, value in enumerate(tree):
            yield from _tensors(value, f"{prefix}.{i}" if prefix else str(i))


def _all_finite(t: torch.Tensor) -> bool:
    """Whether a floating or complex tensor holds no NaN / inf: its min and max are finite (both propagate
    NaN), reduced in memory order (a view of a dense tensor, e.g. a channels-last conv weight). Measured on
    a checkpoint's 34 M floats, 1 thread: 0.05 s of CPU, against 0.2 s for isfinite().all()."""
    if t.numel() == 0:
        return True
    values = torch.view_as_real(t) if t.is_complex() else t
    in_memory_order = values.permute(sorted(range(values.dim()), key=values.stride, reverse=True))
    low, high = torch.aminmax(in_memory_order.reshape(-1))
    return math.isfinite(float(low)) and math.isfinite(float(high))


def non_finite_problem(tree: Any) -> str | None:
    """None when every floating (or complex) tensor in ``tree`` (nested dicts / lists) is finite, else a
    phrase naming the first one holding NaN or inf and counting the others. No legitimate state holds
    them: training stops before a step with a non-finite loss or gradient changes any weight or optimiser
    state, and no buffer of the model is infinite by design."""
    bad = []
    for name, t in _tensors(tree, ""):
        if (t.is_floating_point() or t.is_complex()) and not _all_finite(t):
            bad.append((name, int(t.numel() - torch.isfinite(t).sum()), t.numel()))
    if not bad:
        return None
    name, count, numel = bad[0]
    more = f" and {len(bad) - 1} more tensors" if len(bad) > 1 else ""
    return f"non-finite values (NaN/inf) in {name} ({count} of {numel}){more}; the weights of a diverged run?"
