"""DCNv2 (`detr3d.models.dcn`) vs a plain ``F.conv2d`` of the same shape, measured side by side in one run.

Shapes are the DCN convs of DETR3D's R101 (``stage_with_dcn = (F, F, T, T)``) on the 6 cameras of a 928x1600
input: layer3 ``conv2`` (256 -> 256, 58x100), layer4 ``conv2`` (512 -> 512, 29x50), and the strided first
block of a pytorch-style stage (the published caffe-style model strides in ``conv1`` instead, so its DCN
convs are all stride 1). The DCN layer runs with random non-zero ``conv_offset`` parameters (offsets of a few
pixels, masks in (0, 1)), including its ``conv_offset`` conv; ``op`` is `modulated_deform_conv2d` alone, given
the offsets and masks. Forward runs under ``no_grad``; forward+backward asks for the gradients of the input
and of every parameter. Functions alternate after warm-up; medians (min-max) in ms. It measures, never asserts.

    python benchmarks/bench_dcn.py                # the R101 shapes (a few minutes on 2 cores)
    python benchmarks/bench_dcn.py --quick        # small shapes, < 30 s
    python benchmarks/bench_dcn.py --threads 1 2 --json out.json
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from detr3d.models.dcn import ModulatedDeformConv2dPack, modulated_deform_conv2d

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sampling import interleaved, write_json  # noqa: E402


@dataclass(frozen=True)
class Shape:
    name: str
    batch: int
    channels: int
    height: int  # input size
    width: int
    stride: int = 1


FULL = [
    Shape("layer3 conv2", 6, 256, 58, 100),
    Shape("layer3.0 conv2, stride 2 (pytorch style)", 6, 256, 116, 200, 2),
    Shape("layer4 conv2", 6, 512, 29, 50),
]
QUICK = [
    Shape("small (layer3-like)", 1, 64, 29, 50),
    Shape("small, stride 2", 1, 64, 58, 100, 2),
    Shape("small (layer4-like)", 1, 128, 15, 25),
]


def make_case(shape: Shape, dtype: torch.dtype, seed: int = 0) -> dict[str, Callable[[], None]]:
    gen = torch.Generator().manual_seed(seed)
    C = shape.channels
    dcn = ModulatedDeformConv2dPack(C, C, 3, stride=shape.stride, padding=1, bias=False).to(dtype)
    with torch.no_grad():
        # offsets ~ N(0, 2^2) pixels, mask logits ~ N(0, 1): a trained-looking, non-degenerate field
        fan_in = C * 9
        dcn.conv_offset.weight.copy_(torch.randn(dcn.conv_offset.weight.shape, generator=gen) / fan_in**0.5)
        dcn.conv_offset.bias.copy_(torch.randn(27, generator=gen) * 2)
    weight = dcn.weight.detach().clone().requires_grad_()
    x = torch.randn(shape.batch, C, shape.height, shape.width, generator=gen, dtype=dtype)
    with torch.no_grad():
        offset, mask = dcn.offsets_and_mask(x)
    xg = x.clone().requires_grad_()

    def conv_fwd() -> None:
        with torch.no_grad():
            F.conv2d(x, weight, None, shape.stride, 1)

    def dcn_fwd() -> None:
        with torch.no_grad():
            dcn(x)

    def op_fwd() -> None:
        with torch.no_grad():
            modulated_deform_conv2d(x, offset, mask, weight, None, shape.stride, 1)

    def conv_fb() -> None:
        out = F.conv2d(xg, weight, None, shape.stride, 1)
        torch.autograd.grad(out, (xg, weight), torch.ones_like(out))

    params = [xg, *dcn.parameters()]

    def dcn_fb() -> None:
        out = dcn(xg)
        torch.autograd.grad(out, params, torch.ones_like(out))

    return {
        "conv fwd": conv_fwd,
        "dcn fwd": dcn_fwd,
        "op fwd": op_fwd,
        "conv f+b": conv_fb,
        "dcn f+b": dcn_fb,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="small shapes, a smoke run (< 30 s)")
    parser.add_argument("--threads", type=int, nargs="+", default=[2])
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--reps", type=int, help="timed repetitions (default 5, quick 3)")
    parser.add_argument("--json", help="write all measurements to this file")
    args = parser.parse_args(argv)
    shapes = QUICK if args.quick else FULL
    reps = args.reps or (3 if args.quick else 5)
    warmup = 1
    dtype = getattr(torch, args.dtype)
    rows = []
    print(
        f"torch {torch.__version__}, {args.dtype}, {reps} repetitions after {warmup} warm-up, median [min-max] ms"
    )
    for nthreads in args.threads:
        torch.set_num_threads(nthreads)
        print(f"\n== {nthreads} thread(s)")
        print(
            f"{'shape':44s} {'case':8s} {'plain conv':>20s} {'DCN layer':>20s} {'ratio':>6s} {'op alone':>9s}"
        )
        for shape in shapes:
            t = interleaved(make_case(shape, dtype), reps, warmup)
            label = f"{shape.name} {shape.batch}x{shape.channels}x{shape.height}x{shape.width}" + (
                f" /{shape.stride}" if shape.stride > 1 else ""
            )
            fmt = lambda m: f"{m['median']:8.1f} [{m['min']:.0f}-{m['max']:.0f}]"  # noqa: E731
            for case in ("fwd", "f+b"):
                conv, dcn = t[f"conv {case}"], t[f"dcn {case}"]
                op = f"{t['op fwd']['median']:9.1f}" if case == "fwd" else ""
                ratio = dcn["median"] / conv["median"]
                print(f"{label:44s} {case:8s} {fmt(conv):>20s} {fmt(dcn):>20s} {ratio:5.2f}x {op}")
                label = ""
            rows.append({"shape": shape.__dict__, "threads": nthreads, "dtype": args.dtype, "timings_ms": t})
    if args.json:
        write_json(args.json, {"torch": torch.__version__, "reps": reps, "results": rows})


if __name__ == "__main__":
    main()
