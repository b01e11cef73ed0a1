"""Multi-scale deformable attention in plain PyTorch: the oracle in tests, the baseline, the op off the CPU.

* `pytorch_path` is what every CPU user runs today: mmcv's `multi_scale_deformable_attn_pytorch` (the same
  computation as Deformable DETR's and transformers' pure path): value split into levels by their H * W, one
  `F.grid_sample` (bilinear, zeros, align_corners=False) per level at 2 * location - 1, the samples stacked and
  weight-summed. Its intermediate is (bs * heads, head_dim, Q, L * P).
* `kernel_rule_path` has the CUDA kernel's semantics (the op's): levels placed by `level_start_index`, and a
  sample that does not count (outside -1 < h < H, -1 < w < W, or NaN) contributes exactly nothing. What the op
  runs off the CPU.

The two agree for finite locations (grid_sample's footprint of a sample that does not count lies outside the
map, or touches it with weight 0). They differ at non-finite ones: grid_sample turns a NaN or infinite location
into NaN (outputs and gradients), the kernel rule into nothing; and a NaN attention weight of a sample that does
not count is multiplied in by the pytorch path (NaN) and never read by the kernel rule.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from detr3d_ops.msda._args import check_msda_args, level_layout

__all__ = ["kernel_rule_path", "pytorch_path"]


def pytorch_path(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor | Sequence[Sequence[int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """mmcv's `multi_scale_deformable_attn_pytorch`: value (bs, num_keys, heads, head_dim) with num_keys the sum of
    the levels' H * W, spatial_shapes (L, 2) (H, W), sampling_locations (bs, Q, heads, L, P, 2), attention_weights
    (bs, Q, heads, L, P); returns (bs, Q, heads * head_dim)."""
    shapes = [(int(h), int(w)) for h, w in spatial_shapes]
    levels = value.split([h * w for h, w in shapes], dim=1)
    return _weighted_samples(levels, shapes, 2 * sampling_locations - 1, attention_weights)


def kernel_rule_path(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    level_start_index: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Same contract as `detr3d_ops.multi_scale_deformable_attention` (float32/float64 inputs)."""
    sizes = check_msda_args(value, spatial_shapes, level_start_index, sampling_locations, attention_weights)
    layout = level_layout(spatial_shapes, level_start_index, sizes.K)
    levels = [value[:, s : s + h * w] for h, w, s in layout]
    shape = sampling_locations.new_tensor([[w, h] for h, w, _ in layout])  # (L, 2) as (W, H)
    pixel = sampling_locations * shape[:, None, :] - 0.5  # (w, h) = (x W - 0.5, y H - 0.5)
    counts = ((pixel > -1) & (pixel < shape[:, None, :])).all(-1)  # (bs, Q, heads, L, P); False for NaN
    # Samples that do not count are moved far outside the map before any arithmetic (all four corners outside:
    # nothing is read, so neither NaN locations nor NaN values reach the output or a gradient).
    grid = torch.where(
        counts[..., None], 2 * sampling_locations - 1, torch.full_like(sampling_locations, -3.0)
    )
    weights = torch.where(counts, attention_weights, torch.zeros_like(attention_weights))
    return _weighted_samples(levels, [(h, w) for h, w, _ in layout], grid, weights)


def _weighted_samples(
    levels: Sequence[torch.Tensor],
    shapes: Sequence[tuple[int, int]],
    grid: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """levels[l] (bs, H_l * W_l, heads, head_dim), grid (bs, Q, heads, L, P, 2) in [-1, 1], weights
    (bs, Q, heads, L, P) -> (bs, Q, heads * head_dim): mmcv's grid_sample chain."""
    bs, _, heads, head_dim = levels[0].shape
    _, Q, _, L, P, _ = grid.shape
    samples = []
    for level, (h, w) in enumerate(shapes):
        # (bs, H*W, heads, head_dim) -> (bs * heads, head_dim, H, W)
        v = levels[level].flatten(2).transpose(1, 2).reshape(bs * heads, head_dim, h, w)
        g = grid[:, :, :, level].transpose(1, 2).flatten(0, 1)  # (bs * heads, Q, P, 2)
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    weights = weights.transpose(1, 2).reshape(bs * heads, 1, Q, L * P)
    out = (torch.stack(samples, dim=-2).flatten(-2) * weights).sum(-1).view(bs, heads * head_dim, Q)
    return out.transpose(1, 2).contiguous()
