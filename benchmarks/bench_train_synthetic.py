"""The demo's learning curve: train the CPU configuration on the embedded dataset for a wall-clock budget,
evaluating on the val split every few minutes of training.

Prints and writes (JSON) rows of (minutes of training, samples seen, mAP, NDS, car AP@2m). The schedule
(cosine over ``total_steps``) is fitted to the whole budget as in ``detr3d demo``, so the intermediate
rows are points of one long run, not short runs of their own. Evaluation time is not counted as training.

    python benchmarks/bench_train_synthetic.py --minutes 20 --eval-every 4 --out runs/bench
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import torch

from detr3d.data.synthetic import SyntheticNuScenes
from detr3d.engine import ModelConfig, TrainConfig, build_model, evaluate_model, seconds_per_step, train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=20.0, help="training budget (default 20)")
    p.add_argument("--eval-every", type=float, default=4.0, help="minutes of training between evaluations")
    p.add_argument("--val-samples", type=int, default=150, help="val samples per evaluation (default 150)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the box is shared)")
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--backbone-lr-mult", type=float, default=1.0)
    p.add_argument("--queries", type=int, default=300)
    p.add_argument("--out", default="runs/bench_train_synthetic")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    out = Path(args.out)
    train_set = SyntheticNuScenes("train")
    val_set = SyntheticNuScenes("val", num_samples=args.val_samples)
    model_cfg = ModelConfig.cpu_demo(num_queries=args.queries)
    torch.manual_seed(0)
    model = build_model(model_cfg)
    budget = args.minutes * 60.0
    steps = max(1, int(budget / seconds_per_step(model, train_set)))
    cfg = TrainConfig(
        lr=args.lr,
        backbone_lr_mult=args.backbone_lr_mult,
        total_steps=steps,
        warmup_steps=min(500, max(1, steps // 10)),
        checkpoint_every=max(1, steps // 4),
        progress=False,
    )
    print(f"schedule: {steps} steps for {args.minutes:g} min; evaluating every {args.eval_every:g} min")
    rows: list[dict] = []

    def record(minutes: float, samples_seen: int) -> None:
        t0 = time.perf_counter()
        result = evaluate_model(model, val_set)
        row = {
            "minutes": round(minutes, 2),
            "samples_seen": samples_seen,
            "mAP": result["mAP"],
            "NDS": result["NDS"],
            "car_AP@2m": result["per_class"]["car"]["AP@2.0"],
            "eval_s": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(
            f"{row['minutes']:6.1f} min  {samples_seen:6d} samples  mAP {row['mAP']:.4f}  NDS {row['NDS']:.4f}  "
            f"car AP@2m {row['car_AP@2m']:.4f}",
            flush=True,
        )
        out.mkdir(parents=True, exist_ok=True)
        payload = {"model_config": asdict(model_cfg), "train_config": asdict(cfg), "rows": rows}
        (out / "learning_curve.json").write_text(json.dumps(payload, indent=1))

    next_eval = args.eval_every * 60.0

    def callback(info: dict) -> None:
        nonlocal next_eval
        if info["train_s"] >= next_eval:
            record(info["train_s"] / 60.0, info["samples_seen"])
            next_eval += args.eval_every * 60.0

    summary = train(
        model, train_set, cfg, out, time_budget_s=budget, callback=callback, model_config=model_cfg
    )
    if not rows or rows[-1]["samples_seen"] != summary["samples_seen"]:
        record(summary["train_s"] / 60.0, summary["samples_seen"])
    print(f"{summary['samples_per_s']:.2f} samples/s over {summary['step']} steps; curve in {out}")


if __name__ == "__main__":
    main()
