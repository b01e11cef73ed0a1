"""`detr3d_ops.deformable_aggregation` vs Sparse4D's pure-PyTorch path, interleaved in one run.

Sparse4D v3's configuration: bs 1, 900 anchors, 13 key points (7 fixed + 6 learnable), 6 cameras, 4 FPN levels
of a 256x704 input (64x176, 32x88, 16x44, 8x22), 8 groups, C 256. The locations are the key points of 900 boxes
projected through the nuScenes rig (the packaged calibration) as Sparse4D's test pipeline sees it: images
resized by 0.44 to 704x396 and cropped to their bottom 256 rows; weights a softmax over (camera, level,
point) per group as in `_get_weights`. The chain is `tests/sparse4d_reference.pytorch_path_aggregation`
(`feature_sampling` + `multi_view_level_fusion` + the sum over points, projection excluded), the code the
op is tested against. The op gets `feature_maps_format`'s output, which Sparse4D computes once per frame
for all six decoder layers (its cost is printed too). Prints ratios, never asserts.

    python benchmarks/bench_deformable_aggregation.py            # a few minutes
    python benchmarks/bench_deformable_aggregation.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

import detr3d_ops
from detr3d.datasets.rig import camera_rig

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bench_sampling import (  # noqa: E402
    BANDWIDTH_REPS,
    copy_bandwidth,
    forward_bandwidth,
    interleaved,
    write_json,
)
from sparse4d_reference import pytorch_path_aggregation  # noqa: E402

IMAGE_WH = (704, 256)
LEVEL_SIZES = ((64, 176), (32, 88), (16, 44), (8, 22))
RESIZE, CROP_TOP = 0.44, 140  # 1600x900 -> 704x396, then the bottom 256 rows
FIX_SCALE = ((0, 0, 0), (0.45, 0, 0), (-0.45, 0, 0), (0, 0.45, 0), (0, -0.45, 0), (0, 0, 0.45), (0, 0, -0.45))
BOX_SIZES = (
    (4.6, 1.9, 1.7),
    (0.7, 0.7, 1.8),
    (7.0, 2.5, 3.0),
    (1.8, 0.6, 1.2),
)  # car, pedestrian, truck, bike


@dataclass
class Problem:
    feature_maps: list[torch.Tensor]  # L x (1, 6, C, H, W)
    formatted: list[torch.Tensor]  # feature_maps_format(feature_maps)
    locations: torch.Tensor  # (1, A, P, 6, 2)
    weights: torch.Tensor  # (1, A, P, 6, L, G)
    counting_fraction: float  # of (anchor, point, camera) locations strictly inside the image
    counting: int  # their number


def key_points(anchors: int, gen: torch.Generator) -> torch.Tensor:
    """(anchors, 13, 3) lidar-frame key points of random boxes (SparseBox3DKeyPointsGenerator's layout)."""
    centre = torch.empty(anchors, 3)
    centre[:, :2] = torch.rand(anchors, 2, generator=gen) * 100 - 50
    centre[:, 2] = torch.rand(anchors, generator=gen) * 3 - 2
    size = torch.tensor(BOX_SIZES)[torch.randint(0, len(BOX_SIZES), (anchors,), generator=gen)]
    yaw = torch.rand(anchors, generator=gen) * 2 * math.pi
    scale = torch.cat(
        [
            torch.tensor(FIX_SCALE, dtype=torch.float32).expand(anchors, -1, -1),
            torch.rand(anchors, 6, 3, generator=gen) - 0.5,
        ],
        dim=1,
    )  # learnable: sigmoid - 0.5
    local = scale * size[:, None]
    cos, sin = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    rotated = torch.stack(
        [cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1], local[..., 2]],
        dim=-1,
    )
    return rotated + centre[:, None]


def make_problem(anchors: int = 900, channels: int = 256, groups: int = 8, seed: int = 0) -> Problem:
    gen = torch.Generator().manual_seed(seed)
    lidar2img = torch.as_tensor(
        camera_rig(image_size=(900, 1600)).lidar2img, dtype=torch.float32
    )  # (6, 4, 4)
    augment = torch.tensor([[RESIZE, 0, 0, 0], [0, RESIZE, 0, -CROP_TOP], [0, 0, 1, 0], [0, 0, 0, 1]])
    projection = augment @ lidar2img
    N, L = projection.shape[0], len(LEVEL_SIZES)
    points = key_points(anchors, gen)  # (A, P, 3)
    homogeneous = torch.cat([points, torch.ones_like(points[..., :1])], -1)
    h = torch.einsum("nij,apj->apni", projection[:, :3], homogeneous)  # (A, P, N, 3)
    uv = h[..., :2] / h[..., 2:3].clamp(min=1e-5)  # DeformableFeatureAggregation.project_points
    locations = (uv / torch.tensor(IMAGE_WH, dtype=torch.float32))[None].contiguous()
    logits = torch.randn(1, anchors, N * L * points.shape[1], groups, generator=gen)
    weights = logits.softmax(dim=-2).reshape(1, anchors, N, L, points.shape[1], groups)  # _get_weights
    weights = weights.permute(0, 1, 4, 2, 3, 5).contiguous()  # the op's layout
    feature_maps = [torch.randn(1, N, channels, hh, ww, generator=gen) for hh, ww in LEVEL_SIZES]
    x, y = locations[..., 0], locations[..., 1]
    counting = (x > 0) & (x < 1) & (y > 0) & (y < 1)
    formatted = detr3d_ops.feature_maps_format(feature_maps)
    return Problem(
        feature_maps, formatted, locations, weights, counting.float().mean().item(), int(counting.sum())
    )


def op_call(p: Problem, feat: torch.Tensor, loc: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return detr3d_ops.deformable_aggregation(feat, p.formatted[1], p.formatted[2], loc, w)


def chain_call(maps: list[torch.Tensor], loc: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return pytorch_path_aggregation(maps, loc, w)


def cases(p: Problem) -> dict[str, dict[str, Callable[[], None]]]:
    def forward(which: str) -> Callable[[], None]:
        def run() -> None:
            with torch.no_grad():
                if which == "op":
                    op_call(p, p.formatted[0], p.locations, p.weights)
                else:
                    chain_call(p.feature_maps, p.locations, p.weights)

        return run

    def forward_backward(which: str, feature_grads: bool) -> Callable[[], None]:
        loc = p.locations.detach().requires_grad_(True)
        w = p.weights.detach().requires_grad_(True)
        if which == "op":
            feats = [p.formatted[0].detach().requires_grad_(feature_grads)]
        else:
            feats = [f.detach().requires_grad_(feature_grads) for f in p.feature_maps]
        inputs = (feats if feature_grads else []) + [loc, w]

        def run() -> None:
            out = op_call(p, feats[0], loc, w) if which == "op" else chain_call(feats, loc, w)
            grads = torch.autograd.grad(out, inputs, torch.ones_like(out))
            del grads

        return run

    def format_levels() -> None:
        detr3d_ops.feature_maps_format(p.feature_maps)

    return {
        "forward": {"op": forward("op"), "chain": forward("chain")},
        "forward+backward, all gradients": {
            "op": forward_backward("op", True),
            "chain": forward_backward("chain", True),
        },
        "forward+backward, frozen features": {
            "op": forward_backward("op", False),
            "chain": forward_backward("chain", False),
        },
        "feature_maps_format (once per frame)": {"op": format_levels},
    }


def six_layers(p: Problem, layers: list[Problem]) -> dict[str, Callable[[], None]]:
    """Sparse4D's six decoder layers sampling one mc_ms_feat (one leaf): autograd sums six dense feature
    gradients (five in-place additions); the frozen-feature run and the buffer costs bound what one shared
    gradient buffer (SharedFeatures-style) could save."""
    feat, shapes, starts = p.formatted

    def run(feature_grads: bool) -> Callable[[], None]:
        def go() -> None:
            f = feat.detach().requires_grad_(feature_grads)
            inputs = [f] if feature_grads else []
            total = 0
            for q in layers:
                loc = q.locations.detach().requires_grad_(True)
                w = q.weights.detach().requires_grad_(True)
                inputs += [loc, w]
                total = total + detr3d_ops.deformable_aggregation(f, shapes, starts, loc, w).sum()
            grads = torch.autograd.grad(total, inputs)
            del grads

        return go

    grads = [torch.ones_like(feat), torch.ones_like(feat)]
    return {
        "6 layers, all gradients": run(True),
        "6 layers, frozen features": run(False),
        "one in-place add of a feature gradient": lambda: grads[0].add_(grads[1]),
        "torch.zeros_like(mc_ms_feat)": lambda: torch.zeros_like(feat),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="few repetitions, one thread count")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args(argv)
    reps, warmup = (2, 1) if args.quick else (5, 1)
    bandwidth_reps = reps if args.quick else BANDWIDTH_REPS // 2  # a forward here takes ~20-40 ms
    threads = [max(args.threads)] if args.quick else args.threads
    p = make_problem()
    layers = [make_problem(seed=seed) for seed in range(1, 7)]  # other boxes, same features
    for q in layers:
        q.feature_maps, q.formatted = p.feature_maps, p.formatted
    print(
        f"torch {torch.__version__}; Sparse4D v3: bs 1, 900 anchors, 13 points, 6 cameras, levels {LEVEL_SIZES}, "
        f"G 8, C 256; {100 * p.counting_fraction:.1f}% of the locations inside their image; "
        f"{reps} repetitions, median [min-max] ms\n"
    )
    # The two compute the same sums once the locations that do not count are dropped (the border band only
    # reads pixels in the chain): a check that the timed inputs are comparable.
    with torch.no_grad():
        x, y = p.locations[..., 0], p.locations[..., 1]
        counting = ((x > 0) & (x < 1) & (y > 0) & (y < 1))[..., None, None]
        chain = chain_call(p.feature_maps, p.locations, torch.where(counting, p.weights, 0.0))
        op = op_call(p, p.formatted[0], p.locations, p.weights)
        print(
            f"max |op - chain| / max |chain| (band excluded): {((op - chain).abs().max() / chain.abs().max()):.1e}\n"
        )
    rows = []
    for nthreads in threads:
        torch.set_num_threads(nthreads)
        bandwidth = copy_bandwidth(reps)
        print(f"== {nthreads} thread(s); streaming copy {bandwidth:.1f} GB/s")
        print(f"{'case':40s} {'op':>20s} {'chain':>20s} {'chain / op':>10s}")
        for case, fns in cases(p).items():
            t = interleaved(fns, reps, warmup)
            fmt = lambda m: f"{m['median']:8.2f} [{m['min']:.1f}-{m['max']:.1f}]"  # noqa: E731
            chain = fmt(t["chain"]) if "chain" in t else ""
            ratio = f"{t['chain']['median'] / t['op']['median']:9.1f}x" if "chain" in t else ""
            print(f"{case:40s} {fmt(t['op']):>20s} {chain:>20s} {ratio:>10s}")
            rows.append({"case": case, "threads": nthreads, "copy_gbs": bandwidth, "timings_ms": t})
        # Feature bytes the forward must read (4 taps of C values per counting location and level) plus the
        # output it writes, per second, against the streaming copy: warm and cold (as in a model).
        channels = p.formatted[0].shape[2]
        useful = (p.counting * len(LEVEL_SIZES) * 4 + p.locations.shape[1]) * channels * 4
        print(f"  op forward bandwidth ({bandwidth_reps} repetitions):")
        forward = cases(p)["forward"]["op"]
        measured = forward_bandwidth(forward, useful, bandwidth_reps, warmup, "forward")
        rows.append(
            {"case": "forward bandwidth", "threads": nthreads, "useful_bytes": useful}
            | {cache: m for cache, m in measured.items()}
        )
        t = interleaved(six_layers(p, layers), reps, warmup)
        for case, m in t.items():
            print(f"  op: {case:36s} {m['median']:8.2f} [{m['min']:.1f}-{m['max']:.1f}]")
        rows.append({"case": "six layers", "threads": nthreads, "timings_ms": t})
        print()
    if args.json:
        write_json(args.json, {"torch": torch.__version__, "reps": reps, "results": rows})


if __name__ == "__main__":
    main()
