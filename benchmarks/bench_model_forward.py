"""CPU time of one inference forward of the published models' networks at the full nuScenes size
(6 cameras x 928x1600, 900 queries, 6 layers), per sample: when to reach for ``--device cuda``.

Random weights (the time does not depend on their values); eval mode, no autograd; median of ``--runs``.

    python benchmarks/bench_model_forward.py --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from detr3d.config import load_config
from detr3d.datasets.rig import camera_rig
from detr3d.models import build_model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--configs", nargs="+", default=["detr3d_r101_dcn", "detr3d_vovnet99_trainval"])
    p.add_argument("--size", type=int, nargs=2, default=(928, 1600), metavar=("H", "W"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    size = tuple(args.size)
    lidar2img = torch.tensor(camera_rig(image_size=size).lidar2img, dtype=torch.float32)[None]
    images = torch.randn(1, 6, 3, *size)
    for name in args.configs:
        torch.manual_seed(0)
        model = build_model(load_config(name).model).eval()
        times = []
        with torch.no_grad():
            for _ in range(args.runs + 1):
                t0 = time.perf_counter()
                model(images, lidar2img, size)
                times.append(time.perf_counter() - t0)
        print(
            f"{name}: {statistics.median(times[1:]):.2f} s per sample ({args.threads} threads, {size[0]}x{size[1]})"
        )


if __name__ == "__main__":
    main()
