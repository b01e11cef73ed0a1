"""Per-sample CPU latency of DETR3D: PyTorch eager against ONNX Runtime against OpenVINO, interleaved.

Each model is built from a shipped config with random weights, exported once with `detr3d.export.to_onnx`,
and then run on the same inputs by the three, in rounds (eager, onnxruntime, openvino, eager, ...), all at the
same thread count. The runtimes are set as their documentation recommends for CPU latency (see
`detr3d.export.runtime`): onnxruntime with every graph optimisation and intra-op threads = the thread count,
OpenVINO with the LATENCY performance hint, f32 inference precision and the thread count. With ``--aoti`` the
model is also compiled by AOTInductor (`detr3d.export.to_aoti`, at the same thread count) and run as a fourth
column. Prints, never asserts.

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
from detr3d.export import load_runtime, to_aoti, to_onnx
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


def _seconds(run) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def bench(name: str, threads: int, reps: int, aoti: bool = False) -> None:
    config_name, image_size = MODELS[name]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = build_model(load_config(config_name).model).eval()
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

        def eager() -> None:
            with torch.inference_mode():
                model(images, lidar2img, image_size)

        calls = {"eager": eager}
        for rt in runtimes:
            calls[rt] = lambda run=runners[rt]: run(np_images, np_lidar2img)
        for call in calls.values():  # warm-up (first-call allocations, OpenVINO's and oneDNN's kernel choice)
            call()
        times: dict[str, list[float]] = {k: [] for k in calls}
        for _ in range(reps):  # interleaved rounds
            for key, call in calls.items():
                times[key].append(_seconds(call))
    eager_ms = statistics.median(times["eager"]) * 1e3
    print(f"  {threads} threads, medians of {reps} rounds [min-max], ms per sample:")
    for key, values in times.items():
        ms = [v * 1e3 for v in values]
        med = statistics.median(ms)
        print(f"  {key:12s} {med:9.1f} [{min(ms):.1f}-{max(ms):.1f}]  eager / this: {eager_ms / med:.2f}x")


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
