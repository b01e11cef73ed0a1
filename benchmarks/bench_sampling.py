"""Fused `detr3d_ops.feature_sampling` vs the original grid_sample chain, measured side by side in one run.

Every comparison runs the op and the chain (`detr3d_ops.reference`) interleaved, after warm-up, on the same
inputs: the nuScenes camera rig (packaged calibration of log n015), DETR3D's 4 FPN levels of a 928x1600 input,
and reference points drawn uniformly in pc_range like DETR3D's initial queries (about 18% of (query, camera)
pairs visible). It prints ratios, never asserts: speed goals are read off the table.

    python benchmarks/bench_sampling.py              # full suite (a few minutes)
    python benchmarks/bench_sampling.py --quick      # smoke run (about a minute on 2 shared cores)
    python benchmarks/bench_sampling.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

import detr3d_ops
from detr3d.datasets.rig import camera_rig
from detr3d_ops import reference

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
IMAGE_SIZE = (928, 1600)
LEVEL_SIZES = ((116, 200), (58, 100), (29, 50), (15, 25))


@dataclass(frozen=True)
class Config:
    """One benchmark problem: the paper's head configuration unless overridden."""

    queries: int = 900
    points: int = 1
    channels: int = 256
    layout: str = "nchw"  # or "channels_last"
    dtype: str = "float32"
    weights: bool = True


@dataclass
class Problem:
    feats: list[torch.Tensor]
    points: torch.Tensor
    lidar2img: torch.Tensor
    weights: torch.Tensor | None
    visible_fraction: float  # of (query, camera) pairs with at least one valid point
    valid_taps: int  # valid (query, camera, point) projections times levels


def make_problem(cfg: Config, seed: int = 0) -> Problem:
    """Features, points and the real rig for `cfg`; points uniform in pc_range (normalised coordinates)."""
    dtype = getattr(torch, cfg.dtype)
    gen = torch.Generator().manual_seed(seed)
    rig = camera_rig(image_size=(900, 1600))  # 1600x900 images padded to 928x1600
    lidar2img = torch.as_tensor(rig.lidar2img, dtype=dtype)[None]  # (1, 6, 4, 4)
    N = lidar2img.shape[1]
    feats = []
    for h, w in LEVEL_SIZES:
        f = torch.randn(1, N, cfg.channels, h, w, generator=gen, dtype=dtype)
        if cfg.layout == "channels_last":
            f = f.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
        feats.append(f)
    centre = torch.rand(1, cfg.queries, 1, 3, generator=gen, dtype=dtype)
    # Extra points of a query: within about +-1 m of its centre (multi-point sampling).
    spread = torch.tensor([1.0 / 102.4, 1.0 / 102.4, 1.0 / 8.0], dtype=dtype)
    offsets = (torch.rand(1, cfg.queries, cfg.points, 3, generator=gen, dtype=dtype) * 2 - 1) * spread
    offsets[:, :, 0] = 0
    points = (centre + offsets).clamp(0, 1)
    weights = None
    if cfg.weights:
        weights = torch.rand(1, cfg.queries, N, cfg.points, len(LEVEL_SIZES), generator=gen, dtype=dtype)
    _, mask = detr3d_ops.feature_sampling(feats, points, lidar2img, IMAGE_SIZE, PC_RANGE, weights)
    return Problem(
        feats=feats,
        points=points,
        lidar2img=lidar2img,
        weights=weights,
        visible_fraction=mask.any(-1).float().mean().item(),
        valid_taps=int(mask.sum().item()) * len(LEVEL_SIZES),
    )


Sampler = Callable[..., tuple[torch.Tensor, torch.Tensor]]


def forward(fn: Sampler, p: Problem) -> Callable[[], None]:
    def run() -> None:
        with torch.no_grad():
            fn(p.feats, p.points, p.lidar2img, IMAGE_SIZE, PC_RANGE, p.weights)

    return run


def forward_backward(fn: Sampler, p: Problem, feature_grads: bool) -> Callable[[], None]:
    """Forward + backward; with feature_grads=False only points and weights need gradients (frozen features)."""
    feats = [f.detach().requires_grad_(feature_grads) for f in p.feats]
    points = p.points.detach().requires_grad_(True)
    weights = p.weights.detach().requires_grad_(True) if p.weights is not None else None
    inputs = (feats if feature_grads else []) + [points] + ([weights] if weights is not None else [])

    def run() -> None:
        out, _ = fn(feats, points, p.lidar2img, IMAGE_SIZE, PC_RANGE, weights)
        grads = torch.autograd.grad(out, inputs, torch.ones_like(out))
        del grads

    return run


def floor(p: Problem) -> Callable[[], None]:
    """The backward's floor: allocating zero-filled tensors of the feature gradients' shapes."""

    def run() -> None:
        grads = [torch.zeros_like(f) for f in p.feats]
        del grads

    return run


def interleaved(fns: dict[str, Callable[[], None]], reps: int, warmup: int) -> dict[str, dict[str, float]]:
    """Time several functions in alternation; milliseconds (median, min, max) per function."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            samples[name].append((time.perf_counter() - start) * 1e3)
    return {
        name: {"median": statistics.median(v), "min": min(v), "max": max(v)} for name, v in samples.items()
    }


#: The streaming copy's buffer, in bytes: several times any last-level cache here.
COPY_BYTES = 256 * 1024 * 1024


def streaming_copy() -> Callable[[], None]:
    """A copy of COPY_BYTES (read + write): the bandwidth reference, and what the rest of a model does to the
    caches between two calls of an op (the next call then starts with none of its inputs cached)."""
    src = torch.randn(COPY_BYTES // 4)
    dst = torch.empty_like(src)
    return lambda: dst.copy_(src)


def copy_gbs(copy_ms: float) -> float:
    """GB/s (bytes read + written) of a streaming copy that took `copy_ms`."""
    return 2 * COPY_BYTES / (copy_ms / 1e3) / 1e9


def copy_bandwidth(reps: int) -> float:
    """Streaming-copy bandwidth in GB/s (bytes read + written), the median of `reps` copies."""
    return copy_gbs(interleaved({"copy": streaming_copy()}, reps, 1)["copy"]["median"])


#: Repetitions of the warm / cold bandwidth timings (full runs): a cold call's time varies more than a warm
#: one's, so the median needs more samples than the side-by-side tables.
BANDWIDTH_REPS = 40


def forward_bandwidth(
    fn: Callable[[], None], useful_bytes: int, reps: int, warmup: int, label: str
) -> dict[str, dict[str, object]]:
    """Time a forward warm (back-to-back calls) and cold (a timed streaming copy before each call, as the rest
    of a model runs between two calls) and print each as useful bytes per second against the bandwidth of
    those copies: the reference is measured in alternation with the cold calls, so that the machine's
    bandwidth drifting between measurements (on a shared machine, by 10-25% in minutes) does not enter the
    ratio."""
    warm = interleaved({"op": fn}, reps, warmup)["op"]
    cold = interleaved({"copy": streaming_copy(), "op": fn}, reps, warmup)
    reference_gbs = copy_gbs(cold["copy"]["median"])
    out: dict[str, dict[str, object]] = {}
    for cache, t in (("warm", warm), ("cold", cold["op"])):
        achieved = useful_bytes / (t["median"] / 1e3) / 1e9
        print(
            f"  {label:14s} {cache} {useful_bytes / 1e6:6.1f} MB in {t['median']:6.2f} ms = {achieved:5.1f} GB/s"
            f" ({100 * achieved / reference_gbs:.0f}% of copy bandwidth {reference_gbs:.1f} GB/s)"
        )
        out[cache] = {"timings_ms": t, "achieved_gbs": achieved, "copy_gbs": reference_gbs}
    return out


def write_json(path: str, report: dict) -> None:
    """Write a benchmark's results (--json) and say where."""
    with open(path, "w") as fh:
        json.dump(report, fh, indent=1)
    print(f"wrote {path}")


def _memory_probe(which: str, cfg_json: str) -> None:
    """Child-process body of `peak_memory`: one forward+backward, peak RSS growth over the inputs (MB)."""

    def status(key: str) -> float:
        with open("/proc/self/status") as fh:
            return next(float(line.split()[1]) / 1024 for line in fh if line.startswith(key))

    problem = make_problem(Config(**json.loads(cfg_json)))
    fn = detr3d_ops.feature_sampling if which == "op" else reference.feature_sampling
    with open("/proc/self/clear_refs", "w") as fh:  # reset the high-water mark to the current RSS
        fh.write("5")
    base = status("VmRSS:")
    forward_backward(fn, problem, True)()
    peak = status("VmHWM:")
    print(json.dumps({"peak_mb": peak, "growth_mb": peak - base}))


def peak_memory(which: str, cfg: Config) -> dict[str, float]:
    """Peak resident memory (MB) of one forward+backward in a fresh process, and its growth over the inputs."""
    cmd = [sys.executable, __file__, "--memory-probe", which, json.dumps(cfg.__dict__)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


#: Process-wide allocator settings the forward+backward is also measured under (each in a fresh process,
#: they act at start-up). Its floor is page faults of fresh memory: glibc hands blocks above 32 MB back to
#: the kernel on free, so every feature gradient (142 MB for level 0) is faulted in again. Transparent huge
#: pages make the faults 512x rarer; a raised mmap threshold keeps freed blocks in the heap for reuse.
ALLOCATORS: dict[str, dict[str, str]] = {
    "huge pages (THP_MEM_ALLOC_ENABLE=1)": {"THP_MEM_ALLOC_ENABLE": "1"},
    "heap reuse (MALLOC_MMAP_THRESHOLD_=4G, MALLOC_TRIM_THRESHOLD_=16G)": {
        "MALLOC_MMAP_THRESHOLD_": str(4 << 30),
        "MALLOC_TRIM_THRESHOLD_": str(16 << 30),
    },
    # The op maps its large gradients itself (huge pages); with heap reuse it gains by not doing so.
    "heap reuse, op without its own mapping (DETR3D_HUGE_PAGES=0)": {
        "MALLOC_MMAP_THRESHOLD_": str(4 << 30),
        "MALLOC_TRIM_THRESHOLD_": str(16 << 30),
        "DETR3D_HUGE_PAGES": "0",
    },
}


def _allocator_probe(layout: str, reps: int, warmup: int) -> None:
    """Child-process body of `allocator_run`: op, chain and floor of one forward+backward (ms), as JSON."""
    p = make_problem(Config(layout=layout))
    fns = {
        "op": forward_backward(detr3d_ops.feature_sampling, p, True),
        "chain": forward_backward(reference.feature_sampling, p, True),
        "floor": floor(p),
    }
    print(json.dumps(interleaved(fns, reps, warmup)))


def allocator_run(env: dict[str, str], layout: str, threads: int, reps: int, warmup: int) -> dict:
    """`_allocator_probe` in a fresh process with ``env`` added to the environment."""
    cmd = [sys.executable, __file__, "--allocator-probe", layout, str(reps), str(warmup)]
    child_env = {**os.environ, **env, "OMP_NUM_THREADS": str(threads)}
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=child_env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def ratio(chain: dict[str, float], op: dict[str, float]) -> float:
    return chain["median"] / op["median"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="a smoke run of every section (about a minute)")
    parser.add_argument("--json", help="write all measurements to this file")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--memory-probe", nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--allocator-probe", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_probe:
        _memory_probe(*args.memory_probe)
        return
    if args.allocator_probe:
        layout, probe_reps, probe_warmup = args.allocator_probe
        _allocator_probe(layout, int(probe_reps), int(probe_warmup))
        return
    reps, warmup = (3, 1) if args.quick else (15, 3)
    threads = [max(args.threads)] if args.quick else args.threads
    report: dict[str, object] = {"torch": torch.__version__, "reps": reps, "results": []}
    rows = report["results"]

    def record(section: str, cfg: Config, nthreads: int, timings: dict, problem: Problem, **extra) -> None:
        row = {"section": section, "threads": nthreads, **cfg.__dict__, **extra}
        row["visible_fraction"] = problem.visible_fraction
        row["valid_taps"] = problem.valid_taps
        row["timings_ms"] = timings
        rows.append(row)

    print(f"torch {torch.__version__}, threads {threads}, {reps} repetitions (median [min-max] ms)\n")
    layouts = ["nchw", "channels_last"]
    dtypes = ["float32"] if args.quick else ["float32", "float64"]
    header = f"{'case':44s} {'op':>18s} {'chain':>18s} {'ratio':>7s}"
    for nthreads in threads:
        torch.set_num_threads(nthreads)
        print(f"== paper configuration (B=1 N=6 C=256 Q=900 P=1 L=4, weights), {nthreads} thread(s)")
        print(header)
        for dtype in dtypes:
            for layout in layouts:
                cfg = Config(layout=layout, dtype=dtype)
                p = make_problem(cfg)
                cases = {
                    "forward": (
                        forward(detr3d_ops.feature_sampling, p),
                        forward(reference.feature_sampling, p),
                    ),
                    "forward+backward": (
                        forward_backward(detr3d_ops.feature_sampling, p, True),
                        forward_backward(reference.feature_sampling, p, True),
                    ),
                    "forward+backward, frozen features": (
                        forward_backward(detr3d_ops.feature_sampling, p, False),
                        forward_backward(reference.feature_sampling, p, False),
                    ),
                }
                for case, (op_fn, chain_fn) in cases.items():
                    fns = {"op": op_fn, "chain": chain_fn}
                    if case == "forward+backward":
                        fns["floor"] = floor(p)
                    t = interleaved(fns, reps, warmup)
                    name = f"{case} [{layout}, {dtype}]"
                    fmt = lambda m: f"{m['median']:7.2f} [{m['min']:.1f}-{m['max']:.1f}]"  # noqa: E731
                    print(
                        f"{name:44s} {fmt(t['op']):>18s} {fmt(t['chain']):>18s} {ratio(t['chain'], t['op']):6.1f}x"
                    )
                    extra = {"ratio": ratio(t["chain"], t["op"])}
                    if "floor" in t:
                        extra["op_over_floor"] = t["op"]["median"] / t["floor"]["median"]
                        print(
                            f"{'  floor (zeroed feature-gradient tensors)':44s} {fmt(t['floor']):>18s}"
                            f" {'':18s} op/floor {extra['op_over_floor']:.2f}"
                        )
                    record(case, cfg, nthreads, t, p, **extra)
        print(f"   visible (query, camera) pairs: {100 * p.visible_fraction:.1f}%\n")

    nthreads = max(threads)
    torch.set_num_threads(nthreads)
    print(
        f"== bandwidth ({nthreads} threads): forward's useful bytes vs streaming copy; warm = back-to-back"
        " calls, cold = a 256 MB copy before each call (as in a model), that copy the reference"
    )
    bandwidth_reps = reps if args.quick else BANDWIDTH_REPS
    for layout in layouts:
        cfg = Config(layout=layout)
        p = make_problem(cfg)
        # Feature values read (4 taps per valid projection and level, C each) plus the output written.
        useful = (p.valid_taps * 4 * cfg.channels + cfg.queries * cfg.channels) * 4
        fn = forward(detr3d_ops.feature_sampling, p)
        for cache, m in forward_bandwidth(fn, useful, bandwidth_reps, warmup, layout).items():
            record(
                "bandwidth",
                cfg,
                nthreads,
                {"op": m["timings_ms"]},
                p,
                cache=cache,
                useful_bytes=useful,
                achieved_gbs=m["achieved_gbs"],
                copy_gbs=m["copy_gbs"],
            )
    print()

    # One thread: per-tap costs are then not blurred by the thread pool's scheduling on a shared machine.
    torch.set_num_threads(1)
    nthreads = 1
    print("== scaling (1 thread, nchw; f+b with frozen features): time per valid tap")
    queries = [100, 900] if args.quick else [30, 100, 300, 600, 900, 1200, 1500]
    points = [1] if args.quick else [1, 4, 8]
    print(
        f"{'Q':>6s} {'P':>3s} {'taps':>8s} {'op fwd ms':>10s} {'ns/tap':>7s} {'op f+b ms':>10s} {'chain f+b':>10s}"
    )
    for P in points:
        for Q in queries:
            cfg = Config(queries=Q, points=P)
            p = make_problem(cfg)
            t = interleaved(
                {
                    "op_forward": forward(detr3d_ops.feature_sampling, p),
                    "op": forward_backward(detr3d_ops.feature_sampling, p, False),
                    "chain": forward_backward(reference.feature_sampling, p, False),
                },
                reps,
                warmup,
            )
            per_tap = t["op_forward"]["median"] * 1e6 / max(1, p.valid_taps)
            print(
                f"{Q:6d} {P:3d} {p.valid_taps:8d} {t['op_forward']['median']:10.2f} {per_tap:7.1f}"
                f" {t['op']['median']:10.2f} {t['chain']['median']:10.2f}"
            )
            record("scaling (frozen features)", cfg, nthreads, t, p, ns_per_tap_forward=per_tap)
    print()

    nthreads = max(threads)
    print(f"== forward+backward under allocator settings ({nthreads} threads, fresh process each)")
    for name, env in ALLOCATORS.items():
        for layout in layouts[:1] if args.quick else layouts:
            t = allocator_run(env, layout, nthreads, reps, warmup)
            over = t["op"]["median"] / t["floor"]["median"]
            print(
                f"  {name} [{layout}]: op {t['op']['median']:.1f} ms, chain {t['chain']['median']:.1f} ms "
                f"({ratio(t['chain'], t['op']):.1f}x), floor {t['floor']['median']:.1f} ms, op/floor {over:.2f}"
            )
            rows.append(
                {
                    "section": "allocator",
                    "allocator": name,
                    "env": env,
                    "layout": layout,
                    "threads": nthreads,
                    "timings_ms": t,
                    "ratio": ratio(t["chain"], t["op"]),
                    "op_over_floor": over,
                }
            )
    print()

    print("== peak resident memory of one forward+backward (fresh process each)")
    for layout in layouts[:1] if args.quick else layouts:
        cfg = Config(layout=layout)
        mem = {which: peak_memory(which, cfg) for which in ("op", "chain")}
        print(
            f"  {layout:14s} op {mem['op']['peak_mb']:7.0f} MB (+{mem['op']['growth_mb']:.0f} over inputs)"
            f"   chain {mem['chain']['peak_mb']:7.0f} MB (+{mem['chain']['growth_mb']:.0f})"
        )
        rows.append({"section": "peak memory", **cfg.__dict__, "memory": mem})
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
