"""Per-sample CPU latency of DETR3D: PyTorch eager against ONNX Runtime against OpenVINO, interleaved.

Each model is built from a shipped config with random weights, exported once with `detr3d.export.to_onnx`,
and then run on the same inputs by the three, in rounds (eager, onnxruntime, openvino, eager, ...), all at the
same thread count. The runtimes are set as their documentation recommends for CPU latency (see
`detr3d.export.runtime`): onnxruntime with every graph optimisation and intra-op threads = the thread count,
OpenVINO with the LATENCY performance hint, f32 inference precision and the thread count. With ``--aoti`` the
model is also compiled by AOTInductor (`detr3d.export.to_aoti`, at the same thread count) and run as a fourth
column. The random weights are untied as in tests/export: the DCNv2 layers get live offsets and masks
(conv_offset's bias random, its weight zero: fractional offsets, different per tap), so that the runtimes'
DeformConv is exercised, and the zero-initialised last layers of the class branches and the dense head get
random weights, so that scores and heatmap peaks have no exact ties (which each runtime would break in its own
order). Each runtime's outputs of the timed calls are also compared with eager's at the model's full size: the
largest difference of cls_logits / box_codes relative to their largest magnitude, and whether the top-K
(query, label) sets are identical. Prints, never asserts.

    python benchmarks/bench_runtimes.py                                  # the demo model, 2 threads
    python benchmarks/bench_runtimes.py --models r101_dcn_half --reps 3  # R101-DCN at 6 x 448x800
    python benchmarks/bench_runtimes.py --aoti                           # + the AOTInductor package
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from detr3d.config import load_config
from detr3d.datasets.rig import camera_rig
from detr3d.export import OUTPUT_NAMES, GraphModule, load_runtime, to_aoti, to_onnx
from detr3d.models.detector import build_model

#: name -> (config, image size (H, W) padded to 32)
MODELS = {
    "demo": ("demo", (96, 160)),
    "r101_dcn_half": ("detr3d_r101_dcn", (448, 800)),
    "r101_dcn": ("detr3d_r101_dcn", (928, 1600)),
    "vovnet99": ("detr3d_vovnet99_trainval", (928, 1600)),
}


def _inputs(image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    images = torch.randn(1, 6, 3, *image_size, generator=gen)
    lidar2img = torch.tensor(camera_rig(image_size=image_size).lidar2img, dtype=torch.float32)[None]
    return images, lidar2img


def _untie(model: torch.nn.Module) -> None:
    """Random weights where the init is zero or constant: DCNv2 offsets and masks from conv_offset's bias
    only (a zero init makes DCN a plain conv), the class branches' and the dense head's last layers."""
    gen = torch.Generator().manual_seed(1)

    def normal_(tensor: torch.Tensor, std: float) -> None:
        tensor.copy_(torch.randn(tensor.shape, generator=gen) * std)

    with torch.no_grad():
        for branch in model.head.cls_branches:
            normal_(branch[-1].weight, 0.5)
        if model.dense_head is not None:
            normal_(model.dense_head.out.weight, 0.1)
            normal_(model.dense_head.out.bias, 0.5)
        for module in model.modules():
            if hasattr(module, "conv_offset"):
                module.conv_offset.weight.zero_()
                normal_(module.conv_offset.bias, 0.5)


def _timed(run) -> tuple[float, dict]:
    start = time.perf_counter()
    outputs = run()
    return time.perf_counter() - start, outputs


def _agreement(name: str, got: dict, expected: dict) -> str:
    parts = []
    for key in ("cls_logits", "box_codes"):
        scale = float(expected[key].abs().max())
        error = float((torch.as_tensor(got[key]) - expected[key]).abs().max())
        parts.append(f"{key} {error / scale:.1e} of {scale:.3g}")
    pairs = {(int(q), int(c)) for q, c in zip(got["queries"].ravel(), got["labels"].ravel(), strict=True)}
    same = pairs == {
        (int(q), int(c)) for q, c in zip(expected["queries"].ravel(), expected["labels"].ravel(), strict=True)
    }
    return f"  {name:12s} max |diff| / scale: {', '.join(parts)}; top-K (query, label) set identical: {same}"


def bench(name: str, threads: int, reps: int, aoti: bool = False) -> None:
    config_name, image_size = MODELS[name]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = build_model(load_config(config_name).model).eval()
    _untie(model)
    images, lidar2img = _inputs(image_size)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{name}.onnx"
        start = time.perf_counter()
        to_onnx(model, path, image_size=image_size)
        print(f"{name}: exported 6 x {image_size[0]}x{image_size[1]} in {time.perf_counter() - start:.0f} s")
        runtimes = ["onnxruntime", "openvino"]
        if aoti:
            start = time.perf_counter()
            to_aoti(model, path.with_suffix(".pt2"), image_size=image_size)
            print(f"{name}: compiled by AOTInductor in {time.perf_counter() - start:.0f} s")
            runtimes.append("aoti")
        runners = {
            rt: load_runtime(path.with_suffix(".pt2") if rt == "aoti" else path, rt, threads)
            for rt in runtimes
        }
        np_images, np_lidar2img = images.numpy(), lidar2img.numpy()

        graph = GraphModule(model, image_size)  # what the graph computes, decode included

        def eager() -> dict:
            with torch.inference_mode():
                return dict(zip(OUTPUT_NAMES, graph(images, lidar2img), strict=True))

        calls = {"eager": eager}
        for rt in runtimes:
            calls[rt] = lambda run=runners[rt]: run(np_images, np_lidar2img)
        for call in calls.values():  # warm-up (first-call allocations, OpenVINO's and oneDNN's kernel choice)
            call()
        times: dict[str, list[float]] = {k: [] for k in calls}
        outputs: dict[str, dict] = {}
        for _ in range(reps):  # interleaved rounds
            for key, call in calls.items():
                seconds, outputs[key] = _timed(call)
                times[key].append(seconds)
    eager_ms = statistics.median(times["eager"]) * 1e3
    print(f"  {threads} threads, medians of {reps} rounds [min-max], ms per sample:")
    for key, values in times.items():
        ms = [v * 1e3 for v in values]
        med = statistics.median(ms)
        print(f"  {key:12s} {med:9.1f} [{min(ms):.1f}-{max(ms):.1f}]  eager / this: {eager_ms / med:.2f}x")
    for key in runtimes:
        print(_agreement(key, outputs[key], outputs["eager"]))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--models", nargs="+", choices=sorted(MODELS), default=["demo"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--aoti", action="store_true", help="also compile and run an AOTInductor package")
    args = parser.parse_args()
    print(f"torch {torch.__version__}; float32; batch 1")
    for name in args.models:
        bench(name, args.threads, args.reps, args.aoti)


if __name__ == "__main__":
    main()
