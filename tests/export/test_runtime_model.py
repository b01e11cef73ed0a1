"""`RuntimeModel` fits any batch to the graph's fixed one: chunks of the graph's batch, the last padded with
copies of its last sample, padded rows dropped. A fake runner stands in for a runtime (no extra needed):
per sample, its outputs are a function of that sample's inputs only, so the expected answer is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import detr3d.export.runtime as runtime
from detr3d.export.runtime import GraphRunner, RuntimeModel

CAMS, H, W, Q = 2, 4, 8, 3


def _per_sample(images: np.ndarray, lidar2img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, Q, 10) logits and codes, each sample's from its own inputs."""
    a = images.reshape(len(images), -1).sum(1)
    b = lidar2img.reshape(len(lidar2img), -1).sum(1)
    grid = np.arange(Q * 10, dtype=np.float32).reshape(Q, 10)
    return a[:, None, None] + grid, b[:, None, None] * grid


def _fake(batch: int | None, calls: list[int]):
    """A runner of a graph with batch ``batch`` (None: symbolic) that records its call batches."""
    shapes = {"images": (batch, CAMS, 3, H, W), "lidar2img": (batch, CAMS, 4, 4)}

    def run(images: np.ndarray, lidar2img: np.ndarray) -> dict[str, np.ndarray]:
        for name, array in (("images", images), ("lidar2img", lidar2img)):  # refused as a real graph would
            assert batch is None or array.shape == shapes[name], (name, array.shape)
        calls.append(len(images))
        logits, codes = _per_sample(images, lidar2img)
        return {"cls_logits": logits, "box_codes": codes}

    return GraphRunner(run, shapes)


@pytest.mark.parametrize(("graph_batch", "batch"), [(1, 3), (2, 1), (2, 3), (2, 4), (3, 7), (None, 3)])
def test_batches_are_chunked_padded_and_trimmed(monkeypatch, graph_batch, batch):
    calls: list[int] = []
    monkeypatch.setattr(runtime, "load_runtime", lambda path, name, threads=None: _fake(graph_batch, calls))
    model = RuntimeModel("fake.onnx", "onnxruntime")
    assert model.batch_size == graph_batch
    gen = torch.Generator().manual_seed(batch)
    images = torch.randn(batch, CAMS, 3, H, W, generator=gen)
    lidar2img = torch.randn(batch, CAMS, 4, 4, generator=gen)
    (out,) = model(images, lidar2img, (H, W))
    logits, codes = _per_sample(images.numpy(), lidar2img.numpy())
    np.testing.assert_array_equal(out["cls_logits"].numpy(), logits)
    np.testing.assert_array_equal(out["box_code"].numpy(), codes)
    if graph_batch is None:  # a symbolic batch: one call with the batch as given
        assert calls == [batch]
    else:  # ceil(batch / graph batch) calls, all full
        assert calls == [graph_batch] * -(-batch // graph_batch)


def test_wrong_cameras_or_image_size_name_the_graph_shape(monkeypatch):
    monkeypatch.setattr(runtime, "load_runtime", lambda path, name, threads=None: _fake(2, []))
    model = RuntimeModel("fake.onnx", "openvino")
    with pytest.raises(ValueError, match=r"takes images \(B, 2, 3, 4, 8\).*got \(1, 2, 3, 4, 16\)"):
        model(torch.zeros(1, CAMS, 3, H, 2 * W), torch.zeros(1, CAMS, 4, 4))
    with pytest.raises(ValueError, match=r"takes lidar2img \(B, 2, 4, 4\).*got \(1, 3, 4, 4\)"):
        model(torch.zeros(1, CAMS, 3, H, W), torch.zeros(1, 3, 4, 4))
    with pytest.raises(ValueError, match="with B >= 1"):
        model(torch.zeros(0, CAMS, 3, H, W), torch.zeros(0, CAMS, 4, 4))
    with pytest.raises(ValueError, match="expected the same batch, got 2 and 1"):
        model(torch.zeros(2, CAMS, 3, H, W), torch.zeros(1, CAMS, 4, 4))
