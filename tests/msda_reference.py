"""Multi-scale deformable attention's CUDA kernel written from its source (open-mmlab/mmcv,
mmcv/ops/csrc/common/cuda/ms_deform_attn_cuda_kernel.cuh: `ms_deformable_im2col_gpu_kernel` and
`ms_deform_attn_im2col_bilinear`; the same kernel as Deformable DETR's), independently of detr3d_ops: the oracle
of the op's semantics in tests/ops/test_msda.py.

One level at a time, vectorised over batch, queries, heads, points and channels. Its gradients come from
autograd, and they are the kernel's (`ms_deform_attn_col2im_bilinear`) because they differentiate the same
bilinear expression with floor() held constant.
"""

from __future__ import annotations

import torch


def cuda_kernel_msda(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    level_start_index: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """(bs, num_queries, num_heads * channels): what the kernel writes into data_col."""
    bs, spatial_size, num_heads, channels = value.shape
    _, num_query, _, num_levels, num_point, _ = sampling_locations.shape
    col = value.new_zeros((bs, num_query, num_heads, channels))
    batch = torch.arange(bs)[:, None, None, None]
    head = torch.arange(num_heads)[None, None, :, None]
    for l_col in range(num_levels):
        level_start_id = int(level_start_index[l_col])
        spatial_h, spatial_w = int(spatial_shapes[l_col, 0]), int(spatial_shapes[l_col, 1])
        loc_w = sampling_locations[:, :, :, l_col, :, 0]  # (bs, Q, heads, P)
        loc_h = sampling_locations[:, :, :, l_col, :, 1]
        weight = attention_weights[:, :, :, l_col]
        h_im = loc_h * spatial_h - 0.5
        w_im = loc_w * spatial_w - 0.5
        inside = (h_im > -1) & (w_im > -1) & (h_im < spatial_h) & (w_im < spatial_w)
        # Samples outside the test are skipped by the kernel: they never enter the arithmetic (nor autograd).
        h_im = torch.where(inside, h_im, torch.zeros_like(h_im))
        w_im = torch.where(inside, w_im, torch.zeros_like(w_im))
        val = _im2col_bilinear(value, level_start_id, spatial_h, spatial_w, h_im, w_im, batch, head)
        contribution = val * weight[..., None]  # (bs, Q, heads, P, channels)
        contribution = torch.where(inside[..., None], contribution, torch.zeros_like(contribution))
        col = col + contribution.sum(dim=3)
    return col.reshape(bs, num_query, num_heads * channels)


def _im2col_bilinear(value, level_start_id, height, width, h, w, batch, head):
    """The four neighbours of (h, w), each read only under the kernel's bounds tests (0 otherwise), weighted
    w1..w4; pixel (y, x) of the level is key level_start_id + y * width + x."""
    h_low = torch.floor(h).detach()
    w_low = torch.floor(w).detach()
    h_high, w_high = h_low + 1, w_low + 1
    lh, lw = h - h_low, w - w_low
    hh, hw = 1 - lh, 1 - lw
    corners = (
        (h_low, w_low, hh * hw, (h_low >= 0) & (w_low >= 0)),
        (h_low, w_high, hh * lw, (h_low >= 0) & (w_high <= width - 1)),
        (h_high, w_low, lh * hw, (h_high <= height - 1) & (w_low >= 0)),
        (h_high, w_high, lh * lw, (h_high <= height - 1) & (w_high <= width - 1)),
    )
    val = 0
    for y, x, weight, read in corners:
        key = (level_start_id + y * width + x).long()
        key = torch.where(
            read, key, torch.full_like(key, level_start_id)
        )  # any key in bounds; not used below
        v = value[batch, key, head]  # (bs, Q, heads, P, channels)
        v = torch.where(read[..., None], v, torch.zeros_like(v))
        val = val + weight[..., None] * v
    return val
