"""Argument checks of `multi_scale_deformable_attention`, shared by the public function, the fake kernel and the
pure-PyTorch path.

Shapes, dtypes and devices are checked here with the argument's name and the expected vs actual value. The
values of `spatial_shapes` and `level_start_index` index memory: the C++ entry point checks them against
value's dim 1 (so a direct `torch.ops` call cannot read out of bounds either), and `level_layout` does the same
for the pure-PyTorch path.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from detr3d_ops._flat_maps import FlatMap, checked_map, require_tensor

_FLOATING = (torch.float32, torch.float64)
_INTEGER = (torch.int32, torch.int64)


class MsdaSizes(NamedTuple):
    """value (B, K, M, D), sampling_locations (B, Q, M, L, P, 2), attention_weights (B, Q, M, L, P)."""

    B: int
    K: int
    M: int
    D: int
    Q: int
    L: int
    P: int


def check_msda_args(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    level_start_index: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> MsdaSizes:
    """Check shapes, dtypes and devices (not the values of the integer tensors); returns the sizes."""
    v = require_tensor("value", value)
    if v.dim() != 4:
        raise ValueError(
            f"value: expected a 4-D tensor (bs, num_keys, num_heads, head_dim), got shape {tuple(v.shape)}"
        )
    if v.dtype not in _FLOATING:
        raise TypeError(
            f"value: expected float32 or float64 (float16 / bfloat16 are computed in float32), got {v.dtype}"
        )
    dtype, device = v.dtype, v.device
    B, K, M, D = v.shape
    shapes = require_tensor("spatial_shapes", spatial_shapes)
    if shapes.dim() != 2 or shapes.shape[1] != 2 or shapes.shape[0] < 1:
        raise ValueError(f"spatial_shapes: expected shape (num_levels >= 1, 2), got {tuple(shapes.shape)}")
    L = shapes.shape[0]
    starts = require_tensor("level_start_index", level_start_index)
    if tuple(starts.shape) != (L,):
        raise ValueError(
            f"level_start_index: expected shape (num_levels,) = ({L},) like spatial_shapes, got {tuple(starts.shape)}"
        )
    for name, t in (("spatial_shapes", shapes), ("level_start_index", starts)):
        if t.dtype not in _INTEGER:
            raise TypeError(f"{name}: expected an integer tensor (int32 or int64), got {t.dtype}")
        if t.device != device:
            raise ValueError(f"{name}: expected device {device} like value, got {t.device}")
    loc = require_tensor("sampling_locations", sampling_locations)
    if loc.dim() != 6 or loc.shape[0] != B or loc.shape[2] != M or loc.shape[3] != L or loc.shape[5] != 2:
        raise ValueError(
            f"sampling_locations: expected shape (bs={B}, num_queries, num_heads={M}, num_levels={L}, num_points, 2), "
            f"got {tuple(loc.shape)}"
        )
    Q, P = loc.shape[1], loc.shape[4]
    w = require_tensor("attention_weights", attention_weights)
    if tuple(w.shape) != (B, Q, M, L, P):
        raise ValueError(
            "attention_weights: expected shape (bs, num_queries, num_heads, num_levels, num_points) = "
            f"{(B, Q, M, L, P)} like sampling_locations, got {tuple(w.shape)}"
        )
    for name, t in (("sampling_locations", loc), ("attention_weights", w)):
        if t.dtype != dtype:
            raise TypeError(f"{name}: expected dtype {dtype} like value, got {t.dtype}")
        if t.device != device:
            raise ValueError(f"{name}: expected device {device} like value, got {t.device}")
    return MsdaSizes(B, K, M, D, Q, L, P)


def level_layout(spatial_shapes: torch.Tensor, level_start_index: torch.Tensor, K: int) -> list[FlatMap]:
    """The levels, read from the integer tensors and checked to lie inside value's dim 1 (num_keys K)."""
    return [
        checked_map(
            H,
            W,
            start,
            K,
            (f"spatial_shapes[{level}]", f"level_start_index[{level}]"),
            f"value's dim 1 (num_keys = {K})",
            "level",
            "key",
        )
        for level, ((H, W), start) in enumerate(
            zip(spatial_shapes.tolist(), level_start_index.tolist(), strict=True)
        )
    ]
