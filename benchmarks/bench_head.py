"""Step time of the DETR3D head (6 decoder layers + set loss) with the fused op vs the grid_sample chain.

Paper head configuration: 900 queries, 6 layers, 256 channels, 6 cameras of the nuScenes rig, FPN levels of a
928x1600 input in the model's channels-last layout; random features stand in for the backbone. The same head
(same weights) runs with `detr3d_ops.feature_sampling` and with `detr3d_ops.reference.feature_sampling`,
interleaved in one process. Measures, never asserts.

    python benchmarks/bench_head.py [--reps 7] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

import detr3d_ops
from detr3d.models.head import Detr3DHead
from detr3d.models.loss import SetCriterion

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sampling import IMAGE_SIZE, LEVEL_SIZES, interleaved  # noqa: E402

from detr3d.datasets.rig import camera_rig  # noqa: E402


def targets(num_boxes: int, gen: torch.Generator) -> list[dict[str, torch.Tensor]]:
    """Random ground truth inside the detection range (one sample)."""
    centre = (torch.rand(num_boxes, 3, generator=gen) * 2 - 1) * torch.tensor([40.0, 40.0, 1.0])
    size = torch.rand(num_boxes, 3, generator=gen) * 3 + 0.5
    yaw = torch.rand(num_boxes, 1, generator=gen) * 6.28 - 3.14
    velocity = torch.randn(num_boxes, 2, generator=gen)
    boxes = torch.cat([centre, size, yaw, velocity], 1)
    return [{"gt_boxes": boxes, "gt_labels": torch.randint(0, 10, (num_boxes,), generator=gen)}]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--reps", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    lidar2img = torch.as_tensor(camera_rig(image_size=(900, 1600)).lidar2img, dtype=torch.float32)[None]
    feats = [
        torch.randn(1, 6, 256, h, w, generator=gen).permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
        for h, w in LEVEL_SIZES
    ]
    head = Detr3DHead()
    criterion = SetCriterion()
    gt = targets(30, gen)
    samplers = {"fused": detr3d_ops.feature_sampling, "reference": detr3d_ops.reference.feature_sampling}

    def step(sampler, mode: str):
        def run() -> None:
            head.set_sampler(sampler)
            if mode == "eval forward":
                head.eval()
                with torch.no_grad():
                    head(feats, lidar2img, IMAGE_SIZE)
                return
            head.train()
            inputs = [f.detach().requires_grad_(mode == "train step") for f in feats]
            loss = criterion(head(inputs, lidar2img, IMAGE_SIZE), gt)["loss"]
            head.zero_grad(set_to_none=True)
            loss.backward()

        return run

    print(
        f"head: 900 queries, 6 layers, 256 channels, 6 cameras; {args.threads} threads, median of {args.reps}"
    )
    print(f"{'mode':44s} {'fused ms':>10s} {'reference ms':>13s} {'ratio':>7s}")
    for mode in ("eval forward", "train step, frozen features", "train step"):
        t = interleaved({name: step(fn, mode) for name, fn in samplers.items()}, args.reps, warmup=1)
        fused, ref = t["fused"]["median"], t["reference"]["median"]
        label = mode + (" (feature gradients too)" if mode == "train step" else "")
        print(f"{label:44s} {fused:10.1f} {ref:13.1f} {ref / fused:6.2f}x")


if __name__ == "__main__":
    main()
