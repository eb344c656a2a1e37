"""Curves of several finished comparisons on one plot, from their ``evaluations.csv``.

    python -m benchmarks.overlay --env Hopper-v4 \\
        --runs "300k=results/hopper_300k" "1M=results/hopper_1m" --out logs/overlay

Each ``LABEL=DIR`` reads ``DIR/<env>/evaluations.csv`` (written by ``benchmarks.compare``; with
``LABEL=DIR:ALGO`` only that algo's rows, else all of them under LABEL) and the plot shows its mean ±
std over seeds against env steps and training wall-clock, as compare's own ``curves_*.png``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from benchmarks.compare import plot_curves


def load(env: str, label: str, source: str) -> list[dict]:
    folder, _, algo = source.partition(":")
    path = Path(folder) / env / "evaluations.csv"
    if not path.exists():
        raise SystemExit(f"{label}: no {path} (run benchmarks.compare with --out {folder} first)")
    with path.open() as f:
        rows = [{"env": env, "algo": label, "seed": int(r["seed"]), "timestep": int(r["timestep"]),
                 "train_seconds": float(r["train_seconds"]), "mean_return": float(r["mean_return"])}
                for r in csv.DictReader(f) if not algo or r["algo"] == algo]
    if not rows:
        raise SystemExit(f"{label}: {path} has no rows{f' for algo {algo!r}' if algo else ''}")
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True)
    parser.add_argument("--runs", nargs="+", required=True, metavar="LABEL=DIR[:ALGO]")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--eval-episodes", type=int, default=10, help="for the axis label")
    args = parser.parse_args(argv)
    labels, rows = [], []
    for item in args.runs:
        label, sep, source = item.partition("=")
        if not sep or not label or not source:
            parser.error(f"--runs takes LABEL=DIR[:ALGO], got {item!r}")
        labels.append(label)
        rows += load(args.env, label, source)
    args.out.mkdir(parents=True, exist_ok=True)
    plot_curves(args.env, labels, rows, args.out, args.eval_episodes)
    print(f"wrote {args.out}/curves_steps.png, curves_wallclock.png")


if __name__ == "__main__":
    main()
