"""detr3d: a thin DETR3D (multi-camera 3D detection with 3D-to-2D queries) on the fused detr3d_ops sampler."""

from detr3d.classes import ATTRIBUTES, CLASSES

__all__ = ["ATTRIBUTES", "CLASSES"]
