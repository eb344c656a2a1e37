"""Evaluation curve of one probe run (the zoo's evaluations.npz) and its diagnostics, as markdown.

    python -m benchmarks.probes.summarize RUN_DIR   # RUN_DIR holds logs/anq/<env>_1/evaluations.npz and diag.csv
"""
import csv
import glob
import sys

import numpy as np

run = sys.argv[1]
npz = sorted(glob.glob(f"{run}/logs/anq/*/evaluations.npz"))[-1]
data = np.load(npz)
t, r = data["timesteps"], data["results"]
means, stds = r.mean(1), r.std(1)
lens = data["ep_lengths"].mean(1)
print("| step | " + " | ".join(f"{x // 1000}k" for x in t) + " |")
print("|---|" + "---|" * len(t))
print("| return | " + " | ".join(f"{m:.0f}" for m in means) + " |")
print("| std | " + " | ".join(f"{s:.0f}" for s in stds) + " |")
print("| eval ep len | " + " | ".join(f"{x:.0f}" for x in lens) + " |")
print(f"\nfinal {means[-1]:.0f} +- {stds[-1]:.0f}, best {means.max():.0f} (at {t[means.argmax()] // 1000}k)\n")
rows = list(csv.DictReader(open(f"{run}/diag.csv")))
cols = [c for c in ["timestep", "longest_ep", "best_ep_return", "mean_ep_len", "n_survived", "recent_mean_len", "recent_max_len",
                    "recent_mean_return", "follow_explore", "run_explore", "follow_eval", "run_eval", "mean_q", "mean_mc",
                    "phase_s", "A_switch", "A_dK", "A_sweeps", "A_change"] if c in rows[0]]
print("| " + " | ".join(cols) + " |")
print("|" + "---|" * len(cols))
for row in rows[1::2] + ([rows[-1]] if len(rows) % 2 == 1 else []):
    print("| " + " | ".join(row[c] for c in cols) + " |")
