"""A `Detr3D` as an ONNX graph of standard operators, with fixed input / output names (`to_onnx`).

The graph is the trained model itself: ``torch.export`` traces it (the custom ops appear as single nodes,
through their fake kernels), the ops' decompositions (`detr3d_ops.onnx.decompositions`) replace them by plain
PyTorch operators, DCNv2 becomes ONNX ``DeformConv`` (`detr3d.models.dcn.onnx_translations`), and
``torch.onnx.export`` (the dynamo exporter, which needs onnxscript) writes the rest with its standard
translations. The decode of the last layer (top-K of the sigmoid scores over queries x classes, as
`detr3d.boxes.decode_predictions` before its range filter) is part of the graph.

Graph contract (`INPUT_NAMES`, `OUTPUT_NAMES`), B and N fixed at export:
  images (B, N, 3, H, W) float32, normalised as the checkpoint records (``model.normalization``);
  lidar2img (B, N, 4, 4) float32, into the pixels of the (H, W) image;
  boxes (B, K, 9) the top-K boxes in the LiDAR frame (cx, cy, cz, w, l, h, yaw, vx, vy), scores (B, K)
  descending, labels (B, K) int64, queries (B, K) int64 (the query of each box), and the last decoder layer's
  cls_logits (B, Q, 10) and box_codes (B, Q, 10), Q = learned + proposal queries; K = min(max_num, Q x 10).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from detr3d.boxes import decode_code
from detr3d.models import dcn
from detr3d.models.detector import Detr3D
from detr3d_ops.onnx import decompositions

__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "ExportReport", "GraphModule", "to_onnx"]

INPUT_NAMES = ("images", "lidar2img")
OUTPUT_NAMES = ("boxes", "scores", "labels", "queries", "cls_logits", "box_codes")
#: DeformConv (DCNv2) entered the default ONNX domain in opset 19; GridSample (bilinear) in 16.
MIN_OPSET = 19
DEFAULT_OPSET = 20
#: The largest batch `to_onnx` traces (a sanity bound: each sample is N camera images held at once).
MAX_BATCH = 1024


class GraphModule(nn.Module):
    """What the graph computes: ``(images, lidar2img)`` -> the `OUTPUT_NAMES` tensors, at a fixed image size."""

    def __init__(self, model: Detr3D, image_size: tuple[int, int], max_num: int = 300) -> None:
        super().__init__()
        self.model = model
        self.image_size = image_size
        self.max_num = max_num

    def forward(self, images: Tensor, lidar2img: Tensor) -> tuple[Tensor, ...]:
        last = self.model(images, lidar2img, self.image_size)[-1]
        cls_logits, box_code = last["cls_logits"], last["box_code"]
        B, Q, C = cls_logits.shape
        scores, flat = cls_logits.sigmoid().reshape(B, Q * C).topk(min(self.max_num, Q * C), dim=1)
        queries = flat // C
        codes = box_code.gather(1, queries[..., None].expand(-1, -1, box_code.shape[-1]))
        boxes = decode_code(codes)
        yaw = _atan2(codes[..., 6], codes[..., 7])
        boxes = torch.cat((boxes[..., :6], yaw[..., None], boxes[..., 7:]), -1)
        return boxes, scores, flat % C, queries, cls_logits, box_code


def _atan2(y: Tensor, x: Tensor) -> Tensor:
    """atan2 as Atan and a quadrant correction. The exporter's own translation of atan2 ends in
    ``Where(IsNaN(r), 0, r)``, which OpenVINO 2026.5 (CPU) answers with 0 for finite r in the third quadrant
    (measured: yaw 0.0 for atan2(-0.128, -0.089) = -2.176); this form gives the same answers in both runtimes.
    Equal to torch.atan2 except at y = x = 0 (NaN here, 0 there)."""
    atan = torch.atan(y / x)
    pi = torch.full_like(atan, math.pi)
    correction = torch.where(x < 0, torch.where(y >= 0, pi, -pi), torch.zeros_like(atan))
    return atan + correction


@dataclass(frozen=True)
class ExportReport:
    """What `to_onnx` wrote: the file, its opset and the (domain, op type) counts of its graph."""

    path: Path
    opset: int
    ops: dict[str, int]

    def summary(self) -> str:
        ops = ", ".join(f"{name} x{count}" for name, count in sorted(self.ops.items()))
        return f"{self.path} (ONNX opset {self.opset}, {sum(self.ops.values())} nodes): {ops}"


def _check_image_size(image_size: Sequence[int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in image_size)
        ok = (h, w) == tuple(image_size) and h > 0 and w > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"image_size: expected (H, W), two positive ints, got {image_size!r}")
    return h, w


def _decomposition_table() -> dict:
    """torch.export's core-ATen decompositions and the custom ops' (`detr3d_ops.onnx`)."""
    table = torch.export.default_decompositions()
    table.update(decompositions())
    return table


def _exported_program(module: GraphModule, images: Tensor, lidar2img: Tensor) -> torch.export.ExportedProgram:
    with torch.no_grad():
        program = torch.export.export(module, (images, lidar2img), strict=False)
    return program.run_decompositions(_decomposition_table())


def graph_ops(path: str | os.PathLike) -> dict[str, int]:
    """{op type (``domain::type`` outside the default domain): count} of an ONNX file's main graph."""
    import onnx

    counts: dict[str, int] = {}
    for node in onnx.load(str(path), load_external_data=False).graph.node:
        name = node.op_type if node.domain in ("", "ai.onnx") else f"{node.domain}::{node.op_type}"
        counts[name] = counts.get(name, 0) + 1
    return counts


def to_onnx(
    model: Detr3D,
    path: str | os.PathLike,
    image_size: Sequence[int],
    opset: int = DEFAULT_OPSET,
    batch_size: int = 1,
    max_num: int = 300,
) -> ExportReport:
    """Write ``model`` (eval mode is set) as an ONNX graph of default-domain ops to ``path`` (atomically: a
    temporary file renamed into place) for ``batch_size`` x its cameras x 3 x ``image_size`` (H, W) images
    (the batch is part of the graph's input shapes; `detr3d.export.runtime.RuntimeModel` reads it back).
    Returns the `ExportReport`. Needs the ``export`` extra (onnx, onnxscript)."""
    height, width = _check_image_size(image_size)
    if not isinstance(opset, int) or opset < MIN_OPSET:
        raise ValueError(f"opset: expected an int >= {MIN_OPSET} (DeformConv, GridSample), got {opset!r}")
    if not isinstance(max_num, int) or max_num < 1:
        raise ValueError(f"max_num: expected a positive int, got {max_num!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or not 1 <= batch_size <= MAX_BATCH:
        raise ValueError(f"batch_size: expected an int from 1 to {MAX_BATCH}, got {batch_size!r}")
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as err:
        raise ImportError(
            f"ONNX export needs the export extra (pip install 'detr3d[export]'): {err}"
        ) from err
    model.eval()
    num_cams = model.head.num_cams
    images = torch.zeros(batch_size, num_cams, 3, height, width)
    lidar2img = torch.eye(4).expand(batch_size, num_cams, 4, 4).contiguous()
    program = _exported_program(GraphModule(model, (height, width), max_num), images, lidar2img)
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".onnx", dir=path.parent or ".")
    os.close(fd)
    try:
        torch.onnx.export(
            program,
            (images, lidar2img),
            tmp,
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            opset_version=opset,
            dynamo=True,
            external_data=False,
            custom_translation_table=dcn.onnx_translations(),
        )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return ExportReport(path, opset, graph_ops(path))
