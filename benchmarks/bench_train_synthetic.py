"""The demo's training on the embedded dataset: its learning curve, or its throughput in two settings (or two
code states) side by side.

**Learning curve** (the default): train the demo's configuration (detr3d/configs/demo.json, with ``--set``
overrides) for a wall-clock budget, evaluating on the val split every few minutes of training. Prints and
writes (JSON) rows of (minutes of training, samples seen, mAP, NDS, car AP@2m and @4m, mATE, mAOE). The
schedule (cosine over ``total_steps``) is fitted to the whole budget as in ``detr3d demo``, so the
intermediate rows are points of one long run, not short runs of their own. Evaluation time is not counted
as training.

    python benchmarks/bench_train_synthetic.py --minutes 20 --eval-every 4 --out runs/bench

**Throughput** (``--arm``, given twice or more): each arm is ``LABEL=TREE[,SECTION.KEY=VALUE...]``, a source
tree whose ``detr3d`` and ``detr3d_ops`` are imported (``.`` for this one; another checkout needs its
extension built) and overrides of the demo config for that arm only (``--set`` applies to all). Every round
trains each arm in its own process for ``--steps`` steps of the real loop (`detr3d.training.loop.train`,
checkpoints and logging as configured) on the first ``--samples`` training samples, the arms in alternating
order, and reports samples/s over the first pass through the samples ("cold": every sample rendered) and over
the later passes ("warm": what a render cache saves), plus the rate a demo of ``--project-minutes`` on the
700-sample split would train at with those two rates. The ratio of each arm to the first is taken per round
(paired, so that load from other work on the machine cancels as far as it can); the median and the range over
rounds are printed.

    python benchmarks/bench_train_synthetic.py --arm before=/tmp/main --arm after=. --rounds 3
    python benchmarks/bench_train_synthetic.py --arm nocache=.,data.render_cache_mb=0 --arm cache=.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve()


def _parser() -> argparse.ArgumentParser:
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
    g = p.add_argument_group("throughput")
    g.add_argument(
        "--arm",
        action="append",
        default=[],
        metavar="LABEL=TREE[,KEY=VALUE...]",
        help="an arm of the throughput comparison (give two or more); the first is the baseline",
    )
    g.add_argument("--rounds", type=int, default=3, help="rounds of all arms (default 3)")
    g.add_argument("--samples", type=int, default=40, help="training samples each arm cycles through")
    g.add_argument("--steps", type=int, default=120, help="steps per arm and round (batch 1: 3 passes)")
    g.add_argument(
        "--project-minutes", type=float, default=20.0, help="the demo budget of the projected rate"
    )
    g.add_argument("--child", help=argparse.SUPPRESS)  # internal: one arm's run; JSON to this file
    return p


def _positive(args: argparse.Namespace, names: list[str]) -> None:
    for name in names:
        value = getattr(args, name)
        if value <= 0:
            raise SystemExit(f"--{name.replace('_', '-')}: expected a positive number, got {value}")


# -------------------------------------------------------------------------------------- learning curve


def learning_curve(args: argparse.Namespace) -> None:
    from detr3d.config import load_config
    from detr3d.datasets.build import build_dataset
    from detr3d.evaluation.inference import evaluate_model
    from detr3d.models import build_model
    from detr3d.training.budget import seconds_per_step
    from detr3d.training.loop import train

    out = Path(args.out)
    overrides = [
        f"data.val_samples={args.val_samples}",
        f"run.time_budget_s={args.minutes * 60.0}",
        *args.set,
    ]
    if args.no_dense_head:  # neither the auxiliary loss nor its proposals
        overrides += ["model.dense_head=false", "model.num_proposals=0"]
    config = load_config("demo", overrides)
    normalization = config.model.normalization
    train_set = build_dataset(config.data, normalization, seed=config.train.seed)
    val_set = build_dataset(config.data, normalization, val=True, seed=config.train.seed)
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


# ------------------------------------------------------------------------------------------ throughput


def child_run(args: argparse.Namespace) -> None:
    """One arm's run (in its own process, imports from its tree): per-step training times as JSON."""
    import detr3d
    from detr3d.config import load_config
    from detr3d.datasets.build import build_dataset
    from detr3d.models import build_model
    from detr3d.training.loop import train

    torch.set_num_threads(args.threads)
    config = load_config("demo", [f"data.num_samples={args.samples}", *args.set])
    train_set = build_dataset(config.data, config.model.normalization, seed=config.train.seed)
    torch.manual_seed(config.train.seed)
    model = build_model(config.model)
    cfg = dataclasses.replace(config.train, total_steps=args.steps, progress=False)
    seconds: list[float] = []
    losses: list[float] = []

    def callback(info: dict) -> None:
        seconds.append(info["train_s"])
        losses.append(info["loss"])

    with tempfile.TemporaryDirectory() as out:
        train(model, train_set, cfg, out, callback=callback, model_config=config.model)
    per_step = [b - a for a, b in zip([0.0, *seconds[:-1]], seconds, strict=True)]
    payload = {
        "detr3d": str(Path(detr3d.__file__).parent),
        "threads": torch.get_num_threads(),
        "image_size": list(train_set.image_size),
        "batch_size": cfg.batch_size,
        "step_s": per_step,
        "losses": losses,
    }
    Path(args.child).write_text(json.dumps(payload))


def _parse_arm(text: str) -> tuple[str, Path, list[str]]:
    label, sep, rest = text.partition("=")
    if not sep or not label or not rest:
        raise SystemExit(f"--arm {text!r}: expected LABEL=TREE[,SECTION.KEY=VALUE...]")
    tree, *overrides = rest.split(",")
    path = Path(tree).resolve()
    if not (path / "detr3d").is_dir():
        raise SystemExit(f"--arm {text!r}: {str(path)!r} holds no detr3d/ package")
    return label, path, overrides


def _run_arm(args: argparse.Namespace, tree: Path, overrides: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        result = Path(tmp) / "arm.json"
        cmd = [sys.executable, str(HERE), "--child", str(result), "--threads", str(args.threads)]
        cmd += ["--samples", str(args.samples), "--steps", str(args.steps)]
        for item in [*args.set, *overrides]:
            cmd += ["--set", item]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]))
        subprocess.run(cmd, check=True, env=env, cwd=tmp)
        return json.loads(result.read_text())


def _rates(run: dict, samples: int, project_s: float, split: int = 700) -> dict[str, float]:
    """samples/s cold (first pass, first step left out: it includes one-off warm-up), warm (later
    passes), and projected over a ``project_s`` demo on a ``split``-sample training set."""
    batch = run["batch_size"]
    steps_per_pass = max(1, samples // batch)
    step_s = run["step_s"]
    cold = step_s[1:steps_per_pass]
    warm = step_s[steps_per_pass:]
    cold_rate = batch * len(cold) / sum(cold)
    warm_rate = batch * len(warm) / sum(warm) if warm else float("nan")
    first_pass_s = split / cold_rate
    if first_pass_s >= project_s or not warm:
        projected = cold_rate
    else:
        projected = (split + (project_s - first_pass_s) * warm_rate) / project_s
    return {"cold": cold_rate, "warm": warm_rate, "projected": projected}


def compare(args: argparse.Namespace) -> None:
    _positive(args, ["rounds", "samples", "steps", "project_minutes"])
    arms = [_parse_arm(a) for a in args.arm]
    if len(arms) < 2:
        raise SystemExit("--arm: give at least two arms to compare")
    if args.steps <= args.samples:
        raise SystemExit(f"--steps: expected more than --samples ({args.samples}) to measure warm passes")
    print(
        f"{len(arms)} arms x {args.rounds} rounds, {args.steps} steps on {args.samples} samples, "
        f"{args.threads} threads; cpu: {_cpu_name()}",
        flush=True,
    )
    results: dict[str, list[dict[str, float]]] = {label: [] for label, _, _ in arms}
    for r in range(args.rounds):
        order = arms if r % 2 == 0 else arms[::-1]
        for label, tree, overrides in order:
            run = _run_arm(args, tree, overrides)
            rates = _rates(run, args.samples, args.project_minutes * 60.0)
            results[label].append(rates)
            print(
                f"round {r + 1} {label:>12s}: cold {rates['cold']:.3f}  warm {rates['warm']:.3f}  "
                f"projected {rates['projected']:.3f} samples/s  (images {run['image_size']}, "
                f"{run['threads']} threads, {run['detr3d']})",
                flush=True,
            )
    base = arms[0][0]
    print(f"\nsamples/s, median [min, max] over {args.rounds} rounds; ratio to {base!r} paired per round")
    for label, _, _ in arms:
        line = f"{label:>12s}:"
        for key in ("cold", "warm", "projected"):
            values = [x[key] for x in results[label]]
            ratios = [x[key] / b[key] for x, b in zip(results[label], results[base], strict=True)]
            line += (
                f"  {key} {statistics.median(values):.3f} [{min(values):.3f}, {max(values):.3f}]"
                f" x{statistics.median(ratios):.2f} [{min(ratios):.2f}, {max(ratios):.2f}]"
            )
        print(line)


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def main() -> None:
    args = _parser().parse_args()
    if args.child:
        child_run(args)
    elif args.arm:
        compare(args)
    else:
        torch.set_num_threads(args.threads)
        learning_curve(args)


if __name__ == "__main__":
    main()
