"""The demo's learning curve: train the demo's configuration (detr3d/configs/demo.json, with ``--set``
overrides) on the embedded dataset for a wall-clock budget, evaluating on the val split every few minutes
of training.

Prints and writes (JSON) rows of (minutes of training, samples seen, mAP, NDS, car AP@2m and @4m, mATE,
mAOE). The schedule (cosine over ``total_steps``) is fitted to the whole budget as in ``detr3d demo``, so
the intermediate rows are points of one long run, not short runs of their own. Evaluation time is not
counted as training.

    python benchmarks/bench_train_synthetic.py --minutes 20 --eval-every 4 --out runs/bench
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from detr3d.config import load_config
from detr3d.datasets.build import build_dataset
from detr3d.evaluation.inference import evaluate_model
from detr3d.models import build_model
from detr3d.training.budget import seconds_per_step
from detr3d.training.loop import train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=20.0, help="training budget (default 20)")
    p.add_argument("--eval-every", type=float, default=4.0, help="minutes of training between evaluations")
    p.add_argument("--val-samples", type=int, default=150, help="val samples per evaluation (default 150)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a key of the demo config, e.g. train.precision=bfloat16 data.image_scale=0.2",
    )
    p.add_argument(
        "--no-dense-head",
        action="store_true",
        help="without the auxiliary centre-heatmap loss and its proposals",
    )
    p.add_argument("--out", default="runs/bench_train_synthetic")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    out = Path(args.out)
    overrides = [
        f"data.val_samples={args.val_samples}",
        f"run.time_budget_s={args.minutes * 60.0}",
        *args.set,
    ]
    if args.no_dense_head:  # neither the auxiliary loss nor its proposals
        overrides += ["model.dense_head=false", "model.num_proposals=0"]
    config = load_config("demo", overrides)
    train_set = build_dataset(config.data, seed=config.train.seed)
    val_set = build_dataset(config.data, val=True, seed=config.train.seed)
    torch.manual_seed(config.train.seed)
    model = build_model(config.model)
    budget = config.run.time_budget_s
    per_step = seconds_per_step(model, train_set, precision=config.train.precision)
    cfg = dataclasses.replace(config.train, total_steps=max(1, int(budget / per_step)), progress=False)
    print(
        f"images {train_set.image_size}, {cfg.precision}; schedule: ~{cfg.total_steps} steps for "
        f"{args.minutes:g} min (refitted as it runs); evaluating every {args.eval_every:g} min"
    )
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
            "car_AP@4m": result["per_class"]["car"]["AP@4.0"],
            "mATE": result["mATE"],
            "mAOE": result["mAOE"],
            "eval_s": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(
            f"{row['minutes']:6.1f} min  {samples_seen:6d} samples  mAP {row['mAP']:.4f}  NDS {row['NDS']:.4f}  "
            f"car AP@2m {row['car_AP@2m']:.3f} @4m {row['car_AP@4m']:.3f}  mATE {row['mATE']:.3f}  "
            f"mAOE {row['mAOE']:.3f}",
            flush=True,
        )
        out.mkdir(parents=True, exist_ok=True)
        payload = {
            "config": dataclasses.replace(config, train=cfg).to_dict(),
            "rows": rows,
        }
        (out / "learning_curve.json").write_text(json.dumps(payload, indent=1))

    next_eval = args.eval_every * 60.0

    def callback(info: dict) -> None:
        nonlocal next_eval
        if info["train_s"] >= next_eval:
            record(info["train_s"] / 60.0, info["samples_seen"])
            next_eval += args.eval_every * 60.0

    summary = train(
        model,
        train_set,
        cfg,
        out,
        time_budget_s=budget,
        callback=callback,
        model_config=config.model,
        fit_schedule_to_budget=True,
    )
    if not rows or rows[-1]["samples_seen"] != summary["samples_seen"]:
        record(summary["train_s"] / 60.0, summary["samples_seen"])
    print(f"{summary['samples_per_s']:.2f} samples/s over {summary['step']} steps; curve in {out}")


if __name__ == "__main__":
    main()
