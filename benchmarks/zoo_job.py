"""Run one ``rl_zoo3.train`` job with wall-clock bookkeeping (used by ``benchmarks.compare``).

    python -m benchmarks.zoo_job --timing-file T.csv [--time-budget SECONDS] -- <rl_zoo3.train arguments>

Everything after ``--`` goes unchanged to ``rl_zoo3.train.train()``: the zoo builds the envs, reads
the algorithm's own hyperparameter file, creates its ``EvalCallback`` (separate eval env,
``--eval-episodes`` deterministic episodes every ``--eval-freq`` steps) and trains. This module only
wraps the zoo's ``EvalCallback._on_step`` to

- time every evaluation (and the best-model save that follows it), so that the wall-clock
  reported for training excludes evaluation: every algorithm pays the same protocol, but the
  protocol's cost is not part of any algorithm's speed;
- append one CSV row per evaluation: ``timestep, train_seconds, eval_seconds, mean_return,
  std_return, n_episodes, rss_mib`` (resident memory at that evaluation);
- stop training once the training wall-clock reaches ``--time-budget`` seconds (the equal
  wall-clock comparison), after one last evaluation at the step where it stopped.

At the end it writes ``<timing-file stem>.json`` with the totals (timesteps, seconds, whether the
budget stopped it, peak resident memory).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

FIELDS = ("timestep", "train_seconds", "eval_seconds", "mean_return", "std_return", "n_episodes", "rss_mib")


def rss_mib() -> float:
    """Resident memory of this process now, MiB (Linux /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return float("nan")


def peak_rss_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


class _Clock:
    """Training wall-clock: time since the first callback step minus the time spent evaluating."""

    def __init__(self, timing_file: Path, time_budget: float | None):
        self.timing_file = timing_file
        self.time_budget = time_budget
        self.start: float | None = None
        self.eval_seconds = 0.0
        self.stopped_by_budget = False
        self.timesteps = 0
        timing_file.parent.mkdir(parents=True, exist_ok=True)
        with open(timing_file, "w", newline="") as f:
            csv.writer(f).writerow(FIELDS)

    def train_seconds(self) -> float:
        if self.start is None:
            return 0.0
        return time.perf_counter() - self.start - self.eval_seconds

    def record(self, timestep: int, eval_seconds: float, rewards: list[float]) -> None:
        with open(self.timing_file, "a", newline="") as f:
            csv.writer(f).writerow(
                [timestep, f"{self.train_seconds():.3f}", f"{eval_seconds:.3f}",
                 f"{np.mean(rewards):.4f}", f"{np.std(rewards):.4f}", len(rewards), f"{rss_mib():.1f}"]
            )

    def summary(self) -> dict:
        return {
            "timesteps": self.timesteps,
            "train_seconds": round(self.train_seconds(), 3),
            "eval_seconds": round(self.eval_seconds, 3),
            "time_budget": self.time_budget,
            "stopped_by_budget": self.stopped_by_budget,
            "peak_rss_mib": round(peak_rss_mib(), 1),
        }


def install(clock: _Clock) -> None:
    """Wrap SB3's ``EvalCallback._on_step`` (the zoo's evaluation) with the clock."""
    from stable_baselines3.common import callbacks
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import sync_envs_normalization

    original = callbacks.EvalCallback._on_step

    def _on_step(self) -> bool:
        if clock.start is None:
            clock.start = time.perf_counter()
        clock.timesteps = self.num_timesteps
        n_before = len(self.evaluations_timesteps)
        tic = time.perf_counter()
        keep_going = original(self)
        if len(self.evaluations_timesteps) > n_before:
            spent = time.perf_counter() - tic
            clock.eval_seconds += spent
            clock.record(self.num_timesteps, spent, self.evaluations_results[-1])
        if clock.time_budget is not None and clock.train_seconds() >= clock.time_budget:
            clock.stopped_by_budget = True
            if not self.evaluations_timesteps or self.evaluations_timesteps[-1] != self.num_timesteps:
                # One last evaluation where the budget ran out, same protocol as the zoo's.
                tic = time.perf_counter()
                if self.model.get_vec_normalize_env() is not None:
                    sync_envs_normalization(self.training_env, self.eval_env)
                rewards, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_eval_episodes,
                                             deterministic=self.deterministic, return_episode_rewards=True)
                spent = time.perf_counter() - tic
                clock.eval_seconds += spent
                clock.record(self.num_timesteps, spent, list(rewards))
            return False
        return keep_going

    callbacks.EvalCallback._on_step = _on_step


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit("usage: python -m benchmarks.zoo_job --timing-file T.csv [--time-budget S] -- <zoo args>")
    split = argv.index("--")
    parser = argparse.ArgumentParser(prog="python -m benchmarks.zoo_job")
    parser.add_argument("--timing-file", type=Path, required=True)
    parser.add_argument("--time-budget", type=float, default=None, help="training wall-clock budget in seconds")
    args = parser.parse_args(argv[:split])
    zoo_args = argv[split + 1:]
    if args.time_budget is not None and args.time_budget <= 0:
        raise SystemExit(f"--time-budget must be positive, got {args.time_budget}")
    if "--eval-freq" not in zoo_args:
        raise SystemExit("benchmarks.zoo_job needs the zoo's --eval-freq: the timing is taken at its evaluations")

    clock = _Clock(args.timing_file, args.time_budget)
    install(clock)
    from rl_zoo3.train import train

    sys.argv = ["rl_zoo3.train", *zoo_args]
    train()
    summary_file = args.timing_file.with_suffix(".json")
    tmp = summary_file.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(clock.summary(), indent=1))
    os.replace(tmp, summary_file)


if __name__ == "__main__":
    main()
