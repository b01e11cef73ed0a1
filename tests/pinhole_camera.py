"""One hand-made camera for image-space tests (dense-head targets, proposal lifting): a pinhole at the
lidar origin looking along +x, so expected pixels and depths can be computed by hand."""

from __future__ import annotations

import torch

IMAGE = (64, 128)  # H, W of the image the matrix projects into
FEATURE = (8, 16)  # a stride-8 map over it: 8 x 8 image pixels per feature pixel
FOCAL = 100.0


def pinhole_lidar2img() -> torch.Tensor:
    """(B=1, N=1, 4, 4) float64: camera x = -lidar y, camera y = -lidar z, depth = lidar x."""
    to_cam = torch.tensor(
        [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    K = torch.eye(4, dtype=torch.float64)
    K[0, 0] = K[1, 1] = FOCAL
    K[0, 2], K[1, 2] = IMAGE[1] / 2, IMAGE[0] / 2
    return (K @ to_cam)[None, None]
