"""Deployment: a `Detr3D` as an ONNX graph of standard ops (`to_onnx`), run by ONNX Runtime or OpenVINO, or as
an AOTInductor package (`to_aoti`), each run through `load_runtime`. The contract of the graph is in
`detr3d.export.onnx`; docs/export.md has the commands."""

from detr3d.export.aoti import AotiReport, load_package, to_aoti
from detr3d.export.onnx import INPUT_NAMES, OUTPUT_NAMES, ExportReport, GraphModule, graph_ops, to_onnx
from detr3d.export.runtime import RUNTIMES, load_runtime

__all__ = [
    "AotiReport",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "RUNTIMES",
    "ExportReport",
    "GraphModule",
    "graph_ops",
    "load_package",
    "load_runtime",
    "to_aoti",
    "to_onnx",
]
