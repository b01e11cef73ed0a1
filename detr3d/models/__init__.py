"""The DETR3D network: backbone -> neck -> head (plus the optional dense head and its proposals)."""

from detr3d.models.detector import Detr3D, build_model

__all__ = ["Detr3D", "build_model"]
