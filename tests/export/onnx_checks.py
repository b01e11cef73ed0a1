"""Shared by the export tests: an exported module run in each runtime, and the equality rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

RUNTIMES = ("onnxruntime", "openvino")


def export_module(module: torch.nn.Module, args: tuple, path, names_in, names_out, translations=None) -> None:
    """``module(*args)`` as an ONNX file through the project's export path (the ops' decompositions)."""
    pytest.importorskip("onnxscript")
    from detr3d.export.onnx import _decomposition_table

    with torch.no_grad():
        program = torch.export.export(module, args, strict=False)
    program = program.run_decompositions(_decomposition_table())
    torch.onnx.export(
        program,
        args,
        str(path),
        input_names=list(names_in),
        output_names=list(names_out),
        opset_version=20,
        dynamo=True,
        external_data=False,
        custom_translation_table=translations,
    )


def run(path, runtime: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The graph at ``path`` on ``inputs`` in ``runtime`` (skips when that runtime is not installed)."""
    pytest.importorskip(runtime)
    if runtime == "onnxruntime":
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = [o.name for o in session.get_outputs()]
        return dict(zip(names, session.run(names, inputs), strict=True))
    import openvino as ov

    compiled = ov.Core().compile_model(str(path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    result = compiled(inputs)
    return {out.get_any_name(): np.asarray(result[out]) for out in compiled.outputs}


def assert_close(name: str, got: np.ndarray, expected: torch.Tensor, rel: float = 1e-4) -> None:
    """Within ``rel`` of the output's largest magnitude (float32 rounding of reordered sums), same shape;
    booleans and integers exactly."""
    expected = expected.detach().numpy()
    assert got.shape == expected.shape, f"{name}: shape {got.shape} != {expected.shape}"
    if expected.dtype == np.bool_ or np.issubdtype(expected.dtype, np.integer):
        assert np.array_equal(got, expected), f"{name}: differs"
        return
    assert np.isfinite(got).all() == np.isfinite(expected).all(), f"{name}: non-finite entries differ"
    scale = max(float(np.abs(expected).max()), 1e-6)
    err = float(np.abs(got - expected).max())
    assert err <= rel * scale, f"{name}: max abs error {err:.3g} > {rel} x {scale:.3g}"
