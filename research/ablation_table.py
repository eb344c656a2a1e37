"""One table of the learning-quality ablation over all envs, from the harness's per-env outputs.

    python -m research.ablation_table --results results/ablation --budget 300000

Reads ``<results>/<env>/evaluations.csv`` (written by ``benchmarks.compare``) and prints a markdown
table: one row per column of the ablation, per env the final return (mean ± std [min, max] over
the seeds that finished the budget, and how many), and, where ``--target ENV=R`` is given, the first
evaluation step at which each seed reached R. Seeds that did not finish are left out of the mean and
counted apart, so a partial sweep reads as one.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import numpy as np


def load(path: Path) -> dict[str, dict[int, list[tuple[int, float]]]]:
    runs: dict[str, dict[int, list[tuple[int, float]]]] = defaultdict(lambda: defaultdict(list))
    with path.open() as f:
        for row in csv.DictReader(f):
            runs[row["algo"]][int(row["seed"])].append((int(row["timestep"]), float(row["mean_return"])))
    return runs


def cell(curves: dict[int, list[tuple[int, float]]], budget: int, target: float | None) -> str:
    finished = {seed: sorted(c) for seed, c in curves.items() if c and max(t for t, _ in c) >= budget}
    if not finished:
        return "-"
    finals = np.array([c[-1][1] for c in finished.values()])
    best = np.array([max(r for _, r in c) for c in finished.values()])
    if len(finished) == 1:
        text = f"{finals[0]:.0f} (best {best[0]:.0f})"
    else:
        text = (f"{finals.mean():.0f} ± {finals.std():.0f} [{finals.min():.0f}, {finals.max():.0f}] "
                f"(best {best.mean():.0f}; {len(finished)} seeds)")
    if target is not None:
        firsts = [next((t for t, r in c if r >= target), None) for c in finished.values()]
        hit = [f for f in firsts if f is not None]
        if hit:
            text += f"; >= {target:g} at " + "/".join(f"{f // 1000}k" for f in hit)
            if len(hit) < len(firsts):
                text += f" ({len(firsts) - len(hit)} seeds never)"
        else:
            text += f"; never >= {target:g}"
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=Path("results/ablation"))
    parser.add_argument("--budget", type=int, default=300_000)
    parser.add_argument("--envs", nargs="+", default=["Hopper-v4", "HalfCheetah-v4", "InvertedPendulum-v4"])
    parser.add_argument("--columns", nargs="*", default=None, help="rows in this order (default: paper first)")
    parser.add_argument("--target", nargs="*", default=["InvertedPendulum-v4=950"], metavar="ENV=R")
    args = parser.parse_args()
    targets = {env: float(r) for env, _, r in (t.partition("=") for t in args.target)}
    data = {env: load(args.results / env / "evaluations.csv") for env in args.envs
            if (args.results / env / "evaluations.csv").exists()}
    columns = args.columns or sorted(dict.fromkeys(algo for runs in data.values() for algo in runs),
                                     key=lambda c: (c != "paper", c.startswith("small"), c))
    print(f"Final return at {args.budget} env steps (mean ± std [min, max] over the seeds that finished; best: highest evaluation):\n")
    print("| column | " + " | ".join(data) + " |")
    print("|---|" + "---:|" * len(data))
    for algo in columns:
        cells = [cell(data[env].get(algo, {}), args.budget, targets.get(env)) for env in data]
        print(f"| {algo} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
