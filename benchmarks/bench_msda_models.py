"""Whole transformers models on the CPU with and without `detr3d_ops.msda.use_in_transformers` (issue #25, item 5).

Deformable DETR (transformers' ResNet-50 backbone, the paper's config, 800x1333) and RT-DETR (its default
ResNet-50-vd config, 640x640), random weights, batch 1, float32, forward under no_grad. The two paths run
interleaved (pytorch, op, pytorch, op, ...) after one untimed warm-up call each; the time spent inside the MSDA
layers is measured with forward pre-/post-hooks on whichever layer sits at each MSDA position. Medians, ms.

    python benchmarks/bench_msda_models.py --models deformable_detr rt_detr --threads 2 --reps 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import detr3d_ops.msda as msda


def deformable_detr():
    import transformers

    backbone = transformers.ResNetConfig(
        layer_type="bottleneck",
        depths=[3, 4, 6, 3],
        hidden_sizes=[256, 512, 1024, 2048],
        out_features=["stage2", "stage3", "stage4"],
    )
    config = transformers.DeformableDetrConfig(
        backbone_config=backbone, use_timm_backbone=False, use_pretrained_backbone=False
    )
    return transformers.DeformableDetrForObjectDetection(config), (1, 3, 800, 1333)


def rt_detr():
    import transformers

    return transformers.RTDetrForObjectDetection(transformers.RTDetrConfig()), (1, 3, 640, 640)


MODELS = {"deformable_detr": deformable_detr, "rt_detr": rt_detr}


def _layer_names(model) -> list[str]:
    with msda.use_in_transformers(model) as handle:
        return list(handle.layers)


class _LayerTimer:
    """Sums the wall time of the calls of the modules at `names` (whatever module is there when attached)."""

    def __init__(self, model, names: list[str]) -> None:
        self.total = 0.0
        self._hooks = []
        for name in names:
            module = model.get_submodule(name)
            self._hooks.append(module.register_forward_pre_hook(self._start))
            self._hooks.append(module.register_forward_hook(self._stop))

    def _start(self, module, args) -> None:
        self._t0 = time.perf_counter()

    def _stop(self, module, args, output) -> None:
        self.total += time.perf_counter() - self._t0

    def remove(self) -> None:
        for hook in self._hooks:
            hook.remove()


def _forward(model, images, names: list[str], patched: bool) -> tuple[float, float]:
    handle = msda.use_in_transformers(model) if patched else None
    timer = _LayerTimer(model, names)
    try:
        start = time.perf_counter()
        with torch.no_grad():
            model(pixel_values=images)
        return (time.perf_counter() - start) * 1e3, timer.total * 1e3
    finally:
        timer.remove()
        if handle is not None:
            handle.remove()


def bench(name: str, reps: int) -> dict:
    torch.manual_seed(0)
    model, shape = MODELS[name]()
    model.eval()
    images = torch.randn(shape)
    names = _layer_names(model)
    for patched in (False, True):  # warm-up
        _forward(model, images, names, patched)
    runs: dict[str, list[tuple[float, float]]] = {"pytorch": [], "op": []}
    for _ in range(reps):
        for label, patched in (("pytorch", False), ("op", True)):
            runs[label].append(_forward(model, images, names, patched))
    result = {"model": name, "input": list(shape), "msda_layers": len(names), "reps": reps}
    for label, samples in runs.items():
        total = statistics.median(t for t, _ in samples)
        layers = statistics.median(m for _, m in samples)
        result[label] = {"forward_ms": total, "msda_ms": layers, "msda_share": layers / total}
    result["speedup"] = result["pytorch"]["forward_ms"] / result["op"]["forward_ms"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--models", nargs="+", choices=sorted(MODELS), default=sorted(MODELS))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for name in args.models:
        r = bench(name, args.reps)
        results.append(r)
        print(
            f"{name} {tuple(r['input'])}, {r['msda_layers']} MSDA layers, {args.threads} threads, "
            f"median of {args.reps}:"
        )
        for label in ("pytorch", "op"):
            s = r[label]
            print(
                f"  {label:8s} forward {s['forward_ms']:9.1f} ms, MSDA {s['msda_ms']:8.1f} ms "
                f"({100 * s['msda_share']:.1f}%)"
            )
        print(f"  end to end {r['speedup']:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": args.threads, "torch": torch.__version__, "results": results}, f, indent=2)


if __name__ == "__main__":
    main()
