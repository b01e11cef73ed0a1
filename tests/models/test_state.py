"""detr3d.models.state: the size check loaders run before building a checkpoint's model, and the finiteness
check, against brute force (issue #27, items 4 and 10)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from detr3d.config import ModelConfig
from detr3d.models.state import non_finite_problem, size_problems

TINY = ModelConfig(depth=18, num_queries=4, num_layers=2, embed_dims=32)


def _layouts(gen: torch.Generator, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """Tensors of one dtype in the layouts a state dict holds: contiguous, channels-last, transposed, a
    non-dense slice, a scalar, a single element."""
    base = torch.randn(3, 5, 4, 7, generator=gen).to(dtype)
    return {
        "contiguous": base.clone(),
        "channels_last": base.contiguous(memory_format=torch.channels_last),
        "transposed": base.transpose(1, 3),
        "non_dense": base[:, ::2, 1:, :5],
        "scalar": torch.tensor(1.5, dtype=dtype),
        "single": torch.ones(1, 1, dtype=dtype),
    }


@pytest.mark.parametrize(
    "dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.complex64]
)
def test_every_non_finite_value_is_found_in_every_layout(dtype):
    gen = torch.Generator().manual_seed(0)
    for name, t in _layouts(gen, dtype).items():
        assert non_finite_problem({name: t}) is None
        for flat in torch.randperm(t.numel(), generator=gen)[:12].tolist():
            for value in (math.nan, math.inf, -math.inf):
                poisoned = t.clone()  # same layout (preserve_format)
                index = torch.unravel_index(torch.tensor(flat), t.shape)
                poisoned[tuple(int(i) for i in index)] = value
                expected = int((~torch.isfinite(poisoned)).sum())  # brute force
                assert expected == 1
                got = non_finite_problem({"model": {"w": torch.zeros(2), name: poisoned}})
                assert got is not None and f"in model.{name} (1 of {t.numel()})" in got, (name, flat, value)


def test_names_the_first_bad_tensor_and_counts_the_others():
    state = {"a": torch.zeros(3), "b": torch.full((4,), math.nan), "c": [torch.tensor([math.inf, 0.0])]}
    got = non_finite_problem({"model": state, "optimizer": None})
    assert got.startswith("non-finite values (NaN/inf) in model.b (4 of 4) and 1 more tensors")
    assert non_finite_problem({"ints": torch.arange(3), "empty": torch.empty(0), "none": None}) is None


def _state(config: ModelConfig) -> dict[str, torch.Tensor]:
    """The head tensors that give a state dict's sizes, shaped as ``config``'s (a full model's state passes in
    tests/training/test_checkpoint_checks.py::test_the_clean_checkpoint_loads)."""
    state = {"head.query_embedding.weight": torch.zeros(config.num_queries, 2 * config.embed_dims)}
    for layer in range(config.num_layers):
        state[f"head.layers.{layer}.norm1.weight"] = torch.zeros(config.embed_dims)
        state[f"head.layers.{layer}.norm1.bias"] = torch.zeros(config.embed_dims)
    return state


def test_sizes_that_fit_pass():
    assert size_problems(_state(TINY), TINY) == []


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("embed_dims", 2**20, "head.query_embedding.weight is (4, 64), expected (4, 2097152)"),
        ("num_queries", 2**30, "head.query_embedding.weight is (4, 64), expected (1073741824, 64)"),
        ("num_layers", 2**20, "they hold 2 decoder layers (head.layers.*)"),
        ("num_layers", 1, "they hold 2 decoder layers (head.layers.*)"),
    ],
)
def test_a_size_the_weights_contradict_is_named(key, value, says):
    problems = size_problems(_state(TINY), dataclasses.replace(TINY, **{key: value}))
    assert problems == [f"model_config.{key} = {value} does not fit the weights: {says}"]


def test_weights_without_a_query_embedding_are_named():
    state = _state(TINY)
    del state["head.query_embedding.weight"]
    assert size_problems(state, TINY) == [
        "no tensor head.query_embedding.weight (the weights of every detr3d model have one)"
    ]
