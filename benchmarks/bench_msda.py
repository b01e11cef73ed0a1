"""`detr3d_ops.multi_scale_deformable_attention` vs the pure-PyTorch path every CPU user runs today (mmcv's
`multi_scale_deformable_attn_pytorch`, `detr3d_ops.msda.reference.pytorch_path`), interleaved, float32.

Three problems, bs 1, heads 8, head_dim 32, 4 levels:
  * Deformable DETR's encoder layer at 800x1333: levels 100x167 / 50x84 / 25x42 / 13x21, Q = num_keys =
    22,223 (every pixel of every level is a query), 4 points. Locations: each query's pixel centre plus offsets
    of a few pixels (the trained offsets' scale), weights a softmax over (level, point) per head.
  * Its decoder: 300 queries at random reference points, the same offsets and weights.
  * BEVFormer-base's spatial cross-attention: 6 cameras x 4 levels of 928x1600 (116x200 / 58x100 / 29x50 /
    15x25), 8 points (4 pillar heights x 2): the 200x200 BEV queries visible in each camera of the nuScenes rig
    (the packaged calibration), rebatched per camera to the largest count, as BEVFormer does.
Reported: forward, forward+backward (all gradients), forward+backward with a frozen value, the peak memory of a
forward+backward (fresh process), and the forward's useful GB/s (value bytes of the four corners of every
sample that counts, locations, weights, output) against a streaming copy of the same run, warm and cold.
Prints, never asserts.

    python benchmarks/bench_msda.py            # about 10 minutes on 2 cores
    python benchmarks/bench_msda.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from detr3d.datasets.rig import camera_rig
from detr3d_ops.msda import multi_scale_deformable_attention, reference

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sampling import BANDWIDTH_REPS, copy_bandwidth, forward_bandwidth, interleaved, write_json  # noqa: E402

HEADS, HEAD_DIM = 8, 32
DETR_LEVELS = ((100, 167), (50, 84), (25, 42), (13, 21))
BEVFORMER_LEVELS = ((116, 200), (58, 100), (29, 50), (15, 25))
BEVFORMER_IMAGE = (928, 1600)  # 900x1600 padded to a multiple of 32
BEV_SIZE, PC_RANGE, PILLAR_HEIGHTS = 200, (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), 4


@dataclass
class Problem:
    name: str
    value: torch.Tensor  # (bs, K, heads, head_dim)
    shapes: torch.Tensor  # (L, 2)
    starts: torch.Tensor  # (L,)
    locations: torch.Tensor  # (bs, Q, heads, L, P, 2)
    weights: torch.Tensor  # (bs, Q, heads, L, P)


def _levels(levels) -> tuple[torch.Tensor, torch.Tensor]:
    shapes = torch.tensor(levels, dtype=torch.int64)
    sizes = shapes[:, 0] * shapes[:, 1]
    return shapes, torch.cumsum(sizes, 0) - sizes


def _offsets_and_weights(shapes, bs, Q, P, gen) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets of ~2 pixels of each level, normalised by its (W, H); softmax weights over (level, point)."""
    L = shapes.shape[0]
    wh = shapes.flip(-1).float()  # (L, 2) as (W, H)
    offsets = torch.randn(bs, Q, HEADS, L, P, 2, generator=gen) * 2.0 / wh[:, None, :]
    weights = torch.randn(bs, Q, HEADS, L * P, generator=gen).softmax(-1).view(bs, Q, HEADS, L, P)
    return offsets, weights


def detr_problem(name: str, queries: int | None, seed: int = 0) -> Problem:
    gen = torch.Generator().manual_seed(seed)
    shapes, starts = _levels(DETR_LEVELS)
    K = int((shapes[:, 0] * shapes[:, 1]).sum())
    if queries is None:  # the encoder: every pixel of every level, at its centre
        refs = []
        for h, w in DETR_LEVELS:
            y, x = torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w, indexing="ij")
            refs.append(torch.stack([x.flatten(), y.flatten()], -1))
        ref = torch.cat(refs)[None]  # (1, K, 2)
    else:
        ref = torch.rand(1, queries, 2, generator=gen)
    Q = ref.shape[1]
    offsets, weights = _offsets_and_weights(shapes, 1, Q, 4, gen)
    locations = ref[:, :, None, None, None, :] + offsets
    value = torch.randn(1, K, HEADS, HEAD_DIM, generator=gen)
    return Problem(name, value, shapes, starts, locations.contiguous(), weights)


def bevformer_problem(seed: int = 0) -> Problem:
    """Spatial cross-attention: per camera, the BEV pillars with an anchor in its image (bev_mask), rebatched to
    the largest count (padded queries have reference points 0, as BEVFormer's zero-filled rebatch)."""
    gen = torch.Generator().manual_seed(seed)
    rig = camera_rig(image_size=(900, 1600))
    H_img, W_img = BEVFORMER_IMAGE
    x0, y0, z0, x1, y1, z1 = PC_RANGE
    centres = (np.arange(BEV_SIZE) + 0.5) / BEV_SIZE
    zs = (np.arange(PILLAR_HEIGHTS) + 0.5) / PILLAR_HEIGHTS
    gy, gx, gz = np.meshgrid(centres, centres, zs, indexing="ij")
    points = np.stack([gx * (x1 - x0) + x0, gy * (y1 - y0) + y0, gz * (z1 - z0) + z0, np.ones_like(gx)], -1)
    points = points.reshape(-1, PILLAR_HEIGHTS, 4)  # (BEV queries, anchors, 4)
    cams = []
    for n in range(6):
        h = points @ rig.lidar2img[n].T  # (Q, anchors, 4)
        depth = h[..., 2]
        uv = h[..., :2] / np.maximum(depth, 1e-5)[..., None] / np.array([W_img, H_img])
        visible = (depth > 1e-5) & (uv > 0).all(-1) & (uv < 1).all(-1)
        cams.append(uv[visible.any(-1)])  # (visible queries, anchors, 2)
    max_len = max(len(c) for c in cams)
    ref = torch.zeros(6, max_len, PILLAR_HEIGHTS, 2)
    for n, c in enumerate(cams):
        ref[n, : len(c)] = torch.from_numpy(c).float()
    shapes, starts = _levels(BEVFORMER_LEVELS)
    K = int((shapes[:, 0] * shapes[:, 1]).sum())
    P = 8
    offsets, weights = _offsets_and_weights(shapes, 6, max_len, P, gen)
    # MSDeformableAttention3D: P / anchors offsets around each anchor's projection
    anchors = ref[:, :, None, None, None, :, :]  # (6, Q, 1, 1, 1, anchors, 2)
    offsets = offsets.view(6, max_len, HEADS, 4, P // PILLAR_HEIGHTS, PILLAR_HEIGHTS, 2)
    locations = (anchors + offsets).flatten(4, 5)
    value = torch.randn(6, K, HEADS, HEAD_DIM, generator=gen)
    counts = [len(c) for c in cams]
    return Problem(
        f"BEVFormer-base SCA (visible queries per camera {counts})",
        value,
        shapes,
        starts,
        locations.contiguous(),
        weights,
    )


def op_call(p: Problem, value, loc, w) -> torch.Tensor:
    return multi_scale_deformable_attention(value, p.shapes, p.starts, loc, w)


def path_call(p: Problem, value, loc, w) -> torch.Tensor:
    return reference.pytorch_path(value, p.shapes, loc, w)


CALLS = {"op": op_call, "pytorch path": path_call}


def forward(p: Problem, which: str) -> Callable[[], None]:
    def run() -> None:
        with torch.no_grad():
            CALLS[which](p, p.value, p.locations, p.weights)

    return run


def forward_backward(p: Problem, which: str, value_grad: bool) -> Callable[[], None]:
    value = p.value.detach().requires_grad_(value_grad)
    loc = p.locations.detach().requires_grad_(True)
    w = p.weights.detach().requires_grad_(True)
    inputs = ([value] if value_grad else []) + [loc, w]

    def run() -> None:
        out = CALLS[which](p, value, loc, w)
        grads = torch.autograd.grad(out, inputs, torch.ones_like(out))
        del grads

    return run


def useful_bytes(p: Problem) -> int:
    """Bytes the forward must move: 4 corners x head_dim values per counting sample, locations, weights, output."""
    hw = p.shapes.flip(-1).float()
    pixel = p.locations * hw[:, None, :] - 0.5
    counting = int(((pixel > -1) & (pixel < hw[:, None, :])).all(-1).sum())
    out = p.locations.shape[0] * p.locations.shape[1] * HEADS * HEAD_DIM
    return 4 * (counting * 4 * HEAD_DIM + p.locations.numel() + p.weights.numel() + out)


PROBLEMS = {
    "encoder": lambda: detr_problem("Deformable DETR encoder layer (Q = num_keys = 22,223)", None),
    "decoder": lambda: detr_problem("Deformable DETR decoder layer (Q = 300)", 300),
    "bevformer": bevformer_problem,
}


def _memory_probe(problem: str, which: str) -> None:
    """Child-process body of `peak_memory`: one forward+backward, peak RSS growth over the inputs (MB)."""

    def status(key: str) -> float:
        with open("/proc/self/status") as fh:
            return next(float(line.split()[1]) / 1024 for line in fh if line.startswith(key))

    p = PROBLEMS[problem]()
    run = forward_backward(p, which, True)
    with open("/proc/self/clear_refs", "w") as fh:  # reset the high-water mark to the current RSS
        fh.write("5")
    base = status("VmRSS:")
    run()
    print(json.dumps({"growth_mb": status("VmHWM:") - base}))


def peak_memory(problem: str, which: str) -> float:
    cmd = [sys.executable, __file__, "--memory-probe", problem, which]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["growth_mb"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="few repetitions, one thread count, no memory probe"
    )
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    parser.add_argument("--reps", type=int, default=5, help="timed repetitions of each case (full runs)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory probes")
    parser.add_argument("--json", help="write the results to this file")
    parser.add_argument("--memory-probe", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_probe:
        _memory_probe(*args.memory_probe)
        return
    reps, warmup = (2, 1) if args.quick else (args.reps, 1)
    bandwidth_reps = reps if args.quick else BANDWIDTH_REPS // 2
    threads = [max(args.threads)] if args.quick else args.threads
    print(f"torch {torch.__version__}; float32; {reps} repetitions, median [min-max] ms\n")
    rows = []
    for key in args.problems:
        p = PROBLEMS[key]()
        with torch.no_grad():  # the two agree on these finite locations: the timed inputs are comparable
            a = op_call(p, p.value, p.locations, p.weights)
            b = path_call(p, p.value, p.locations, p.weights)
        Q, L, P = p.locations.shape[1], p.locations.shape[3], p.locations.shape[4]
        print(f"=== {p.name}: bs {p.value.shape[0]}, Q {Q}, num_keys {p.value.shape[1]}, L {L}, P {P}")
        print(f"max |op - pytorch path| / max |pytorch path|: {((a - b).abs().max() / b.abs().max()):.1e}")
        if not (args.quick or args.no_memory):
            memory = {which: peak_memory(key, which) for which in CALLS}
            print(
                f"peak memory of a forward+backward (growth over the inputs): op {memory['op']:.0f} MB, "
                f"pytorch path {memory['pytorch path']:.0f} MB ({memory['pytorch path'] / memory['op']:.1f}x)"
            )
            rows.append({"problem": key, "case": "peak memory", "growth_mb": memory})
        for nthreads in threads:
            torch.set_num_threads(nthreads)
            bandwidth = copy_bandwidth(reps)
            print(f"-- {nthreads} thread(s); streaming copy {bandwidth:.1f} GB/s")
            print(f"{'case':34s} {'op':>22s} {'pytorch path':>22s} {'path / op':>10s}")
            cases = {
                "forward": {w: forward(p, w) for w in CALLS},
                "forward+backward, all gradients": {w: forward_backward(p, w, True) for w in CALLS},
                "forward+backward, frozen value": {w: forward_backward(p, w, False) for w in CALLS},
            }
            for case, fns in cases.items():
                t = interleaved(fns, reps, warmup)
                fmt = lambda m: f"{m['median']:8.2f} [{m['min']:.1f}-{m['max']:.1f}]"  # noqa: E731
                ratio = t["pytorch path"]["median"] / t["op"]["median"]
                print(f"{case:34s} {fmt(t['op']):>22s} {fmt(t['pytorch path']):>22s} {ratio:9.1f}x")
                rows.append(
                    {
                        "problem": key,
                        "case": case,
                        "threads": nthreads,
                        "copy_gbs": bandwidth,
                        "timings_ms": t,
                    }
                )
            measured = forward_bandwidth(
                forward(p, "op"), useful_bytes(p), bandwidth_reps, warmup, "op forward"
            )
            rows.append({"problem": key, "case": "forward bandwidth", "threads": nthreads} | measured)
        print()
    if args.json:
        write_json(args.json, {"torch": torch.__version__, "reps": reps, "results": rows})


if __name__ == "__main__":
    main()
