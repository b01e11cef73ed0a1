"""An exported model run by ONNX Runtime or OpenVINO (an ONNX graph) or AOTInductor (a ``.pt2`` package of
`detr3d.export.to_aoti`), on the CPU: `load_runtime` -> a callable on numpy inputs, and `RuntimeModel`, that
callable in the place of the eager model for `detr3d.evaluation.inference`."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from detr3d.export.onnx import INPUT_NAMES, OUTPUT_NAMES

__all__ = ["RUNTIMES", "GraphRunner", "RuntimeModel", "load_runtime"]

RUNTIMES = ("onnxruntime", "openvino", "aoti")

Runner = Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]


class GraphRunner:
    """``run(images, lidar2img) -> {output name: array}`` of a loaded graph, with the graph's fixed input
    shapes (``input_shapes``: {input name: shape}, None for a symbolic dimension), so that callers can fit
    their batches to it."""

    def __init__(self, run: Runner, input_shapes: dict[str, tuple[int | None, ...]]) -> None:
        self._run = run
        self.input_shapes = input_shapes

    def __call__(self, images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        return self._run(images, lidar2img)


def _shape(dims: Sequence[object]) -> tuple[int | None, ...]:
    """A graph input's shape: ints, None for a symbolic dimension (`to_onnx` writes none; other graphs may)."""
    return tuple(d if isinstance(d, int) and d >= 0 else None for d in dims)


def _onnxruntime(path: str, threads: int | None) -> GraphRunner:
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

    return GraphRunner(run, {i.name: _shape(i.shape) for i in session.get_inputs()})


def _openvino(path: str, threads: int | None) -> GraphRunner:
    import openvino as ov

    config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    compiled = ov.Core().compile_model(path, "CPU", config)

    def run(images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        result = compiled(dict(zip(INPUT_NAMES, (images, lidar2img), strict=True)))
        return {name: np.asarray(result[compiled.output(name)]) for name in OUTPUT_NAMES}

    shapes = {}
    for port in compiled.inputs:  # a port has several names (OpenVINO may add aliases): the graph's own first
        names = port.get_names()
        name = next((n for n in INPUT_NAMES if n in names), port.get_any_name())
        shapes[name] = _shape([d.get_length() if d.is_static else None for d in port.get_partial_shape()])
    return GraphRunner(run, shapes)


def _aoti(path: str, threads: int | None) -> GraphRunner:
    """The package's kernels use torch's intra-op threads (``threads`` sets them, for the whole process)."""
    from detr3d.export.aoti import load_package

    if threads:
        torch.set_num_threads(threads)
    package = load_package(path)

    def run(images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        outputs = package(torch.from_numpy(images), torch.from_numpy(lidar2img))
        return {name: t.numpy() for name, t in zip(OUTPUT_NAMES, outputs, strict=True)}

    specs = package.input_specs
    shapes = {name: spec[1] for name, spec in zip(INPUT_NAMES, specs, strict=True)} if specs else {}
    return GraphRunner(run, shapes)


_LOADERS = {"onnxruntime": _onnxruntime, "openvino": _openvino, "aoti": _aoti}


def load_runtime(path: str | os.PathLike, runtime: str = "onnxruntime", threads: int | None = None) -> Runner:
    """The graph at ``path`` (written by `detr3d.export.to_onnx`; for ``aoti`` the package written by
    `detr3d.export.to_aoti`) loaded by ``runtime`` on the CPU -> ``run(images, lidar2img)`` returning
    {output name: array} (a `GraphRunner`: also the graph's ``input_shapes``). A missing runtime package or an op the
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
    the decode, range filter and result dicts are the eager model's own code.

    The graph's batch size is fixed at export (``batch_size``, read from its ``images`` input): a call with
    another batch runs in chunks of it, the last one padded with copies of its last sample, and the padded
    rows are dropped from the outputs. With a symbolic batch dimension (``batch_size`` None) every batch is
    passed through whole; runners without ``input_shapes`` are taken to have batch 1."""

    def __init__(self, path: str | os.PathLike, runtime: str = "onnxruntime", threads: int | None = None):
        self.path, self.runtime = str(path), runtime
        self._run = load_runtime(path, runtime, threads)
        shapes = getattr(self._run, "input_shapes", None) or {}
        self.input_shapes: dict[str, tuple[int | None, ...]] = dict(shapes)
        images = self.input_shapes.get(INPUT_NAMES[0])
        self.batch_size: int | None = images[0] if images else 1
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

    def _check_shapes(self, images: Tensor, lidar2img: Tensor) -> None:
        """Cameras and image size as the graph's (its batch is fitted by chunks and padding)."""
        for name, tensor in zip(INPUT_NAMES, (images, lidar2img), strict=True):
            expected = self.input_shapes.get(name)
            if expected is None:
                continue
            fits = tensor.dim() == len(expected) and all(
                e is None or e == got for e, got in zip(expected[1:], tensor.shape[1:], strict=True)
            )
            if not fits:
                dims = ", ".join("?" if e is None else str(e) for e in expected[1:])
                raise ValueError(
                    f"runtime {self.runtime}: {self.path!r} takes {name} (B, {dims}) "
                    f"(cameras and image size fixed at export), got {tuple(tensor.shape)}"
                )
        if images.dim() == 0 or images.shape[0] == 0:
            raise ValueError(f"images: expected (B, N, 3, H, W) with B >= 1, got {tuple(images.shape)}")
        if images.shape[0] != lidar2img.shape[0]:
            raise ValueError(
                f"images / lidar2img: expected the same batch, got {images.shape[0]} and {lidar2img.shape[0]}"
            )

    def _run_batch(self, images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        try:
            return self._run(images, lidar2img)
        except Exception as err:  # a shape the graph was not exported for, ...
            raise ValueError(
                f"runtime {self.runtime}: {self.path!r} refused images {images.shape} / lidar2img "
                f"{lidar2img.shape} (the graph has a fixed batch, camera count and image size): {err}"
            ) from err

    def __call__(self, images: Tensor, lidar2img: Tensor, image_size=None) -> list[dict[str, Tensor]]:
        self._check_shapes(images, lidar2img)
        images = images.float().contiguous().numpy()
        lidar2img = lidar2img.float().contiguous().numpy()
        size = images.shape[0]
        step = self.batch_size or max(size, 1)
        chunks: list[dict[str, np.ndarray]] = []
        for start in range(0, size, step):
            rows = min(step, size - start)
            pad = [start + rows - 1] * (step - rows)  # copies of the chunk's last sample
            index = np.r_[start : start + rows, pad].astype(np.int64)
            out = self._run_batch(images[index], lidar2img[index])
            chunks.append({key: out[key][:rows] for key in ("cls_logits", "box_codes")})
        return [
            {
                "cls_logits": torch.from_numpy(np.concatenate([c["cls_logits"] for c in chunks])),
                "box_code": torch.from_numpy(np.concatenate([c["box_codes"] for c in chunks])),
            }
        ]
