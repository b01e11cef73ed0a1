"""detr3d: DETR3D (multi-camera 3D detection with 3D-to-2D queries) on the fused detr3d_ops sampler.

Rooms: `detr3d.models` (the network), `detr3d.datasets` (samples), `detr3d.training`, `detr3d.evaluation`,
`detr3d.config` (every setting), `detr3d.cli` (the command).
"""

from detr3d.classes import ATTRIBUTES, CLASSES
from detr3d.training.checkpoint import load_model

__all__ = ["ATTRIBUTES", "CLASSES", "load_model"]
