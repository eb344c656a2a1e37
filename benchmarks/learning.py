"""Learning-quality benchmark: train ANQ with a preset, evaluate along the way, print a table.

    python -m benchmarks.learning --env InvertedPendulum-v4 --seeds 0 1 2 --n-timesteps 100000
    python -m benchmarks.learning --env Pendulum-v1 --seeds 0 --n-timesteps 100000

Evaluation: every ``--eval-freq`` env steps, ``--n-eval-episodes`` deterministic episodes on a
separate env seeded apart from the training env. The table gives, per seed, the mean return at each
evaluation, the first step at which ``--target`` was reached, wall-clock and env steps per second
(the time spent in evaluation is excluded from both).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_anq import ANQ

# Small-scale presets: learning phases far more often than the paper's every-40,000 steps, so that a
# 100k-step budget holds many of them. Everything else is the paper's setting. (Standardising the
# encoder's inputs, normalize_observations=True, learnt faster early on InvertedPendulum-v4 seed 0,
# 754 against 142 at 40k steps, but never reached 950 by 100k where the plain setting reached 1000
# at 70k; it is left out.)
PRESETS: dict[str, dict[str, Any]] = {
    "small": dict(buffer_size=100_000, train_freq=2_000, gradient_steps=50, batch_size=512, n_neighbors=10,
                  gamma=0.99),  # and the paper's noise, sigma 0.1 (ANQ's default action_noise)
    "paper": dict(),  # the class defaults are the paper's settings
}


class EvalAlong(BaseCallback):
    def __init__(self, eval_env: gym.Env, eval_freq: int, n_episodes: int):
        super().__init__()
        self.eval_env, self.eval_freq, self.n_episodes = eval_env, eval_freq, n_episodes
        self.results: list[tuple[int, float, float, float]] = []  # (timestep, mean, std, train seconds)
        self.eval_seconds = 0.0
        self.start = 0.0

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            self.evaluate()
        return True

    def evaluate(self) -> None:
        tic = time.perf_counter()
        mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_episodes, deterministic=True)
        self.eval_seconds += time.perf_counter() - tic
        train_seconds = time.perf_counter() - self.start - self.eval_seconds
        self.results.append((self.num_timesteps, float(mean), float(std), train_seconds))
        print(f"  step {self.num_timesteps}: return {mean:.1f} +- {std:.1f} ({train_seconds:.0f} s training)", flush=True)


def run(env_id: str, seed: int, n_timesteps: int, preset: str, eval_freq: int, n_eval_episodes: int,
        overrides: dict[str, Any]) -> dict[str, Any]:
    params = {**PRESETS[preset], **overrides}
    eval_env = Monitor(gym.make(env_id))
    eval_env.reset(seed=10_000 + seed)
    model = ANQ("MlpPolicy", env_id, seed=seed, **params)
    callback = EvalAlong(eval_env, eval_freq, n_eval_episodes)
    model.learn(n_timesteps, callback=callback)
    train_seconds = callback.results[-1][3] if callback.results else float("nan")
    return dict(env=env_id, seed=seed, preset=preset, params=params, results=callback.results,
                train_seconds=train_seconds, steps_per_second=n_timesteps / train_seconds)


def table(runs: list[dict[str, Any]], target: float | None) -> str:
    steps = [r[0] for r in runs[0]["results"]]
    header = "| seed | " + " | ".join(f"{s // 1000}k" for s in steps) + " | best | first >= target | wall-clock s | steps/s |"
    lines = [header, "|" + "---|" * (len(steps) + 5)]
    for run_ in runs:
        returns = [r[1] for r in run_["results"]]
        reached = next((r[0] for r in run_["results"] if target is not None and r[1] >= target), None)
        lines.append(
            f"| {run_['seed']} | " + " | ".join(f"{x:.0f}" for x in returns)
            + f" | {max(returns):.0f} | {reached if reached is not None else '-'} | {run_['train_seconds']:.0f} | {run_['steps_per_second']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="InvertedPendulum-v4")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--n-timesteps", type=int, default=100_000)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--eval-freq", type=int, default=10_000)
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--target", type=float, default=None, help="return to reach (reported per seed)")
    parser.add_argument("--params", type=json.loads, default={}, help='JSON overrides, e.g. \'{"n_neighbors": 5}\'')
    parser.add_argument("--threads", type=int, default=1, help="threads for FAISS and torch (0: their defaults)")
    parser.add_argument("--json-out", default=None, help="also write the raw results here")
    args = parser.parse_args()
    if args.threads:
        # One core per run: benchmarks run side by side, and OpenMP threads that outnumber free
        # cores spin against each other (FAISS reads OMP_NUM_THREADS only at import).
        import faiss
        import torch as th

        faiss.omp_set_num_threads(args.threads)
        th.set_num_threads(args.threads)
    runs = [run(args.env, seed, args.n_timesteps, args.preset, args.eval_freq, args.n_eval_episodes, args.params)
            for seed in args.seeds]
    print(f"\n{args.env}, preset {args.preset!r} {json.dumps(runs[0]['params'])}, {args.n_eval_episodes} deterministic eval episodes")
    print(table(runs, args.target))
    if args.json_out:
        with open(args.json_out, "w") as file:
            json.dump(runs, file, indent=1)


if __name__ == "__main__":
    main()
