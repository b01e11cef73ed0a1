"""What the ops taking maps flattened along one dimension share on the Python side (deformable aggregation's
mc_ms_feat, multi-scale deformable attention's value): the tensor check of their arguments, their low-precision
rule, and the map layout read from the integer tensors and checked to lie inside that dimension (as the C++
entry points' `map_fits` does, for the paths that do not reach it)."""

from __future__ import annotations

from typing import NamedTuple

import torch

_LOW_PRECISION = (torch.float16, torch.bfloat16)


class FlatMap(NamedTuple):
    """A map stored in rows [start, start + H * W) of the flattened dimension, row-major (y, x)."""

    H: int
    W: int
    start: int


def require_tensor(name: str, value: object) -> torch.Tensor:
    """``value`` if it is a tensor, else a TypeError naming the argument."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    return value


def as_float32_if_low_precision(t: object) -> object:
    """float16 / bfloat16 tensors computed in float32, as Sparse4D's `.float()` and BEVFormer's fp32 function do
    (differentiable, so their gradients come back in their own dtype); anything else unchanged (the checks then
    name it)."""
    if isinstance(t, torch.Tensor) and t.dtype in _LOW_PRECISION:
        return t.float()
    return t


def checked_map(
    H: int, W: int, start: int, rows: int, names: tuple[str, str], inside: str, map_word: str, row_word: str
) -> FlatMap:
    """The map (H, W) from row ``start``, or a ValueError in the C++ entry point's words: naming ``names[0]``
    (the shape) for an empty map, or ``names[1]`` (the start) for rows outside [0, rows) (``inside`` names that
    dimension; ``map_word`` / ``row_word`` are the op's: "map" / "row", "level" / "key"). Python integers, so
    nothing wraps."""
    shape_name, start_name = names
    if H < 1 or W < 1:
        raise ValueError(f"{shape_name}: expected (H, W) >= 1, got ({H}, {W})")
    if start < 0 or start + H * W > rows:
        raise ValueError(
            f"{start_name} = {start} with {shape_name} = ({H}, {W}): the {map_word}'s H * W {row_word}s from "
            f"{row_word} {start} must lie inside {inside}"
        )
    return FlatMap(H, W, start)
