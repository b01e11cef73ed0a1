"""A `Detr3D` as an AOTInductor package (``.pt2``): the model compiled ahead of time to a C++ shared library
for the CPU (`to_aoti`), loaded in a process that imports only torch and the op library (`load_package`).

The package computes what the ONNX graph computes (`detr3d.export.onnx.GraphModule`, the same input and output
names). The custom ops are handled by the export target, not by a second model definition:

- ``detr3d_ops::feature_sampling`` (C++, ``TORCH_LIBRARY``) stays one node; the compiled code calls it by name
  through AOTInductor's proxy executor, so the loading process must have the library loaded
  (``import detr3d_ops``; `load_package` does it).
- ``detr3d::modulated_deform_conv2d`` (DCNv2) is a Python custom op that exists only while exporting: it is
  decomposed into its eager PyTorch code (`detr3d.models.dcn.aten_decompositions`) and compiled with the rest,
  so the package needs no Python kernel at run time.

Needs a C++ compiler at compile time (not at load time); compiling takes minutes (docs/export.md).
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from detr3d.export.onnx import INPUT_NAMES, OUTPUT_NAMES, GraphModule, _check_image_size
from detr3d.models import dcn
from detr3d.models.detector import Detr3D

__all__ = ["AotiReport", "Package", "aoti_program", "compile_package", "load_package", "to_aoti"]

#: Metadata keys written into the package: the input shapes it was compiled for, and the output names.
_SHAPES_KEY = "detr3d.input_shapes"
_OUTPUTS_KEY = "detr3d.output_names"


@dataclass(frozen=True)
class AotiReport:
    """What `to_aoti` wrote: the package, the seconds its compilation took and the non-ATen ops it calls
    through the proxy executor (they must be loaded, e.g. ``import detr3d_ops``, where it runs)."""

    path: Path
    seconds: float
    custom_ops: tuple[str, ...]

    def summary(self) -> str:
        ops = ", ".join(self.custom_ops) or "none"
        return (
            f"{self.path} (AOTInductor package, CPU, compiled in {self.seconds:.0f} s); "
            f"ops called through the op library (import detr3d_ops before loading): {ops}"
        )


def _decomposition_table() -> dict:
    """The custom ops that AOTInductor cannot call at run time, decomposed into ATen ops."""
    return dict(dcn.aten_decompositions())


def aoti_program(module: nn.Module, inputs: tuple[Tensor, ...]) -> torch.export.ExportedProgram:
    """``module`` traced by torch.export (non-strict, no grad) for AOTInductor: DCNv2's export op decomposed
    into ATen ops, ``detr3d_ops::feature_sampling`` kept as one node."""
    with torch.no_grad():
        program = torch.export.export(module, inputs, strict=False)
        return program.run_decompositions(_decomposition_table())


def _custom_ops(program: torch.export.ExportedProgram) -> tuple[str, ...]:
    names = {
        str(node.target)
        for node in program.graph.nodes
        if node.op == "call_function"
        and isinstance(node.target, torch._ops.OpOverload)
        and node.target.namespace not in ("aten", "prims")
    }
    return tuple(sorted(names))


def compile_package(
    module: nn.Module,
    inputs: tuple[Tensor, ...],
    path: str | os.PathLike,
    metadata: dict[str, str] | None = None,
) -> AotiReport:
    """Compile ``module`` at the shapes of ``inputs`` into an AOTInductor package at ``path``, written
    atomically (a temporary file in the same folder, renamed into place). ``metadata`` (str -> str) is stored
    in the package (`load_package` reads the input shapes from it)."""
    path = Path(path)
    program = aoti_program(module, inputs)
    shapes = ";".join(f"{str(t.dtype).removeprefix('torch.')}:" + ",".join(map(str, t.shape)) for t in inputs)
    configs = {"aot_inductor.metadata": {_SHAPES_KEY: shapes, **(metadata or {})}}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".pt2", dir=path.parent or ".")
    os.close(fd)
    start = time.perf_counter()
    try:
        with torch.no_grad():
            try:
                torch._inductor.aoti_compile_and_package(program, package_path=tmp, inductor_configs=configs)
            except Exception as err:  # inductor's own types (lowering, C++ compiler); say who failed
                raise RuntimeError(
                    f"AOTInductor (torch {torch.__version__}) could not compile the model for {str(path)!r}: "
                    f"{type(err).__name__}: {err}"
                ) from err
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return AotiReport(path, time.perf_counter() - start, _custom_ops(program))


def to_aoti(
    model: Detr3D,
    path: str | os.PathLike,
    image_size: Sequence[int],
    max_num: int = 300,
    batch_size: int = 1,
) -> AotiReport:
    """Compile ``model`` (eval mode is set) with AOTInductor for the CPU into the package ``path`` (``.pt2``,
    written atomically), for ``batch_size`` x its cameras x 3 x ``image_size`` (H, W) images; the package
    maps (images, lidar2img) to the `OUTPUT_NAMES` tensors of `GraphModule`. Returns the `AotiReport`."""
    height, width = _check_image_size(image_size)
    if not isinstance(max_num, int) or max_num < 1:
        raise ValueError(f"max_num: expected a positive int, got {max_num!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive int, got {batch_size!r}")
    model.eval()
    num_cams = model.head.num_cams
    images = torch.zeros(batch_size, num_cams, 3, height, width)
    lidar2img = torch.eye(4).expand(batch_size, num_cams, 4, 4).contiguous()
    module = GraphModule(model, (height, width), max_num)
    return compile_package(module, (images, lidar2img), path, {_OUTPUTS_KEY: ",".join(OUTPUT_NAMES)})


def _input_specs(text: str | None) -> list[tuple[torch.dtype, tuple[int, ...]]] | None:
    """The (dtype, shape) of each input from the package's metadata ("float32:1,6,3,64,96;..."), if any."""
    if not text:
        return None
    specs = []
    for item in text.split(";"):
        dtype, _, shape = item.partition(":")
        specs.append((getattr(torch, dtype), tuple(int(s) for s in shape.split(",") if s)))
    return specs


class Package:
    """A loaded AOTInductor package: ``package(*inputs)`` -> its output tensors; ``input_specs`` the (dtype,
    shape) of each input it was compiled for (None for a package without that metadata)."""

    def __init__(self, compiled: Callable[..., Sequence[Tensor]], input_specs) -> None:
        self._compiled = compiled
        self.input_specs: list[tuple[torch.dtype, tuple[int, ...]]] | None = input_specs

    def __call__(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        specs = self.input_specs
        if specs is not None:
            if len(inputs) != len(specs):
                raise ValueError(f"inputs: expected {len(specs)} tensors, got {len(inputs)}")
            names = (
                INPUT_NAMES if len(specs) == len(INPUT_NAMES) else [f"inputs[{i}]" for i in range(len(specs))]
            )
            for name, t, (dtype, shape) in zip(names, inputs, specs, strict=True):
                if not isinstance(t, Tensor) or tuple(t.shape) != shape or t.dtype != dtype:
                    got = f"{t.dtype} {tuple(t.shape)}" if isinstance(t, Tensor) else type(t).__name__
                    raise ValueError(
                        f"{name}: the package was compiled for a {dtype} {shape} tensor, got {got}"
                    )
        with torch.no_grad():
            outputs = self._compiled(*(t.contiguous() for t in inputs))
        return (outputs,) if isinstance(outputs, Tensor) else tuple(outputs)  # a single output comes bare


def load_package(path: str | os.PathLike) -> Package:
    """The AOTInductor package at ``path`` (written by `to_aoti` / `compile_package`), loaded for the CPU with
    the op library. Inputs whose shapes differ from the compiled ones are refused with a ValueError naming the
    input (the compiled code does not check them)."""
    import detr3d_ops  # noqa: F401  (registers detr3d_ops::feature_sampling, which the package calls by name)

    if not Path(path).is_file():
        raise FileNotFoundError(f"package: {str(path)!r} does not exist")
    try:
        compiled = torch._inductor.aoti_load_package(str(path))
    except Exception as err:  # a file that is not a package, a package for another device or torch
        raise ValueError(
            f"package: {str(path)!r} is not an AOTInductor package loadable here (torch {torch.__version__}, "
            f"CPU): {err}"
        ) from err
    return Package(compiled, _input_specs(compiled.get_metadata().get(_SHAPES_KEY)))
