"""An exported model run by ONNX Runtime or OpenVINO (an ONNX graph) or AOTInductor (a ``.pt2`` package of
`detr3d.export.to_aoti`), on the CPU: `load_runtime` -> a callable on numpy inputs."""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from detr3d.export.onnx import INPUT_NAMES, OUTPUT_NAMES

__all__ = ["RUNTIMES", "RuntimeModel", "load_runtime"]

RUNTIMES = ("onnxruntime", "openvino", "aoti")

Runner = Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]


def _onnxruntime(path: str, threads: int | None) -> Runner:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])

    def run(images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        outputs = session.run(list(OUTPUT_NAMES), dict(zip(INPUT_NAMES, (images, lidar2img), strict=True)))
        return dict(zip(OUTPUT_NAMES, outputs, strict=True))

    return run


def _openvino(path: str, threads: int | None) -> Runner:
    import openvino as ov

    config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    compiled = ov.Core().compile_model(path, "CPU", config)

    def run(images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        result = compiled(dict(zip(INPUT_NAMES, (images, lidar2img), strict=True)))
        return {name: np.asarray(result[compiled.output(name)]) for name in OUTPUT_NAMES}

    return run


def _aoti(path: str, threads: int | None) -> Runner:
    """The package's kernels use torch's intra-op threads (``threads`` sets them, for the whole process)."""
    from detr3d.export.aoti import load_package

    if threads:
        torch.set_num_threads(threads)
    package = load_package(path)

    def run(images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        outputs = package(torch.from_numpy(images), torch.from_numpy(lidar2img))
        return {name: t.numpy() for name, t in zip(OUTPUT_NAMES, outputs, strict=True)}

    return run


_LOADERS = {"onnxruntime": _onnxruntime, "openvino": _openvino, "aoti": _aoti}


def load_runtime(path: str | os.PathLike, runtime: str = "onnxruntime", threads: int | None = None) -> Runner:
    """The graph at ``path`` (written by `detr3d.export.to_onnx`; for ``aoti`` the package written by
    `detr3d.export.to_aoti`) loaded by ``runtime`` on the CPU ->
    ``run(images, lidar2img)`` returning {output name: array}. A missing runtime package or an op the
    runtime cannot load is one error naming the runtime (and the runtime's own words on the op)."""
    if runtime not in _LOADERS:
        raise ValueError(f"runtime: expected one of {RUNTIMES}, got {runtime!r}")
    try:
        return _LOADERS[runtime](str(path), threads)
    except ImportError as err:
        raise ImportError(f"runtime {runtime}: not installed (pip install 'detr3d[export]'): {err}") from err
    except Exception as err:  # the runtimes raise their own types; the message names the op
        raise ValueError(f"runtime {runtime}: cannot load {str(path)!r}: {err}") from err


class RuntimeModel:
    """An exported graph in a runtime, called like the model by `detr3d.evaluation.inference`:
    ``model(images, lidar2img, image_size)`` -> ``[{"cls_logits", "box_code"}]`` (the last layer only), so
    the decode, range filter and result dicts are the eager model's own code."""

    def __init__(self, path: str | os.PathLike, runtime: str = "onnxruntime", threads: int | None = None):
        self.path, self.runtime = str(path), runtime
        self._run = load_runtime(path, runtime, threads)
        self._param = torch.nn.Parameter(torch.zeros(()), requires_grad=False)
        self.training = False

    def eval(self) -> RuntimeModel:
        return self

    def train(self, mode: bool = True) -> RuntimeModel:
        if mode:
            raise ValueError(f"runtime {self.runtime}: an exported graph cannot train")
        return self

    def parameters(self):
        yield self._param

    def __call__(self, images: Tensor, lidar2img: Tensor, image_size=None) -> list[dict[str, Tensor]]:
        try:
            out = self._run(images.float().contiguous().numpy(), lidar2img.float().contiguous().numpy())
        except Exception as err:  # a shape the graph was not exported for, ...
            raise ValueError(
                f"runtime {self.runtime}: {self.path!r} refused images {tuple(images.shape)} / lidar2img "
                f"{tuple(lidar2img.shape)} (the graph has a fixed batch, camera count and image size): {err}"
            ) from err
        return [
            {
                "cls_logits": torch.from_numpy(out["cls_logits"]),
                "box_code": torch.from_numpy(out["box_codes"]),
            }
        ]
