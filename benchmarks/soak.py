"""Soak run: a long ``learn`` into a memory far smaller than the run, watching resident memory.

    OMP_NUM_THREADS=1 python -m benchmarks.soak                      # 200k steps, 20k-row memory
    OMP_NUM_THREADS=1 python -m benchmarks.soak --n-timesteps 50000 --json soak.json

After every learning phase it records the resident set size (VmRSS from /proc/self/status, else
the peak from ``resource``), the memory's size and the phase's Q iteration. Once the memory is full
every phase holds the same number of rows, so RSS should stay flat from then on: the report gives
its growth from the first phase with a full memory to the last, and checks that every phase due
(one per ``train_freq`` steps) ran. ``tests/test_reliability.py::test_soak`` (marker ``slow``) runs
it and asserts both.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ

#: Small-scale setting: networks and minibatches far below the paper's, learning every 2,000 steps.
SETTING: dict[str, Any] = dict(gradient_steps=20, batch_size=256, n_neighbors=10,
                               policy_kwargs=dict(net_arch=[64, 64, 64], embedding_dim=32))


def rss_mib() -> float:
    """Resident set size of this process in MiB (the peak, where /proc is not there)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024 / (1024 if sys.platform == "darwin" else 1)


class PhaseRecorder(BaseCallback):
    """Records RSS and the phase's figures right after each learning phase (at the next rollout's start)."""

    def __init__(self, verbose: int = 0):
        super().__init__(verbose)
        self.records: list[dict[str, Any]] = []
        self._phases_seen = 0
        self._start = time.perf_counter()

    def _on_rollout_start(self) -> None:
        phases = self.model._n_learning_phases  # type: ignore[attr-defined]
        if phases == self._phases_seen:
            return
        self._phases_seen = phases
        values = self.model.logger.name_to_value
        record = dict(
            phase=phases,
            timestep=self.model.num_timesteps,
            memory_rows=len(self.model.replay_buffer),  # type: ignore[arg-type]
            rss_mib=round(rss_mib(), 1),
            q_iterations=int(values.get("train/q_iterations", -1)),
            q_converged=int(values.get("train/q_converged", -1)),
            seconds=round(time.perf_counter() - self._start, 1),
        )
        self.records.append(record)
        if self.verbose:
            print(json.dumps(record), flush=True)

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self._on_rollout_start()  # the last phase runs after the last rollout


def soak(
    n_timesteps: int = 200_000,
    buffer_size: int = 20_000,
    train_freq: int = 2_000,
    env_id: str = "Pendulum-v1",
    seed: int = 0,
    verbose: int = 0,
) -> dict[str, Any]:
    """Run the soak; returns the per-phase records and the summary figures."""
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    model = ANQ("MlpPolicy", env, buffer_size=buffer_size, train_freq=train_freq, seed=seed, **SETTING)
    recorder = PhaseRecorder(verbose=verbose)
    rss_start = rss_mib()
    tic = time.perf_counter()
    model.learn(n_timesteps, callback=recorder)
    seconds = time.perf_counter() - tic
    records = recorder.records
    full = [r for r in records if r["memory_rows"] >= buffer_size]
    baseline = full[0]["rss_mib"] if full else float("nan")
    return dict(
        env_id=env_id,
        n_timesteps=model.num_timesteps,
        buffer_size=buffer_size,
        train_freq=train_freq,
        learning_phases=model._n_learning_phases,
        expected_learning_phases=n_timesteps // train_freq,
        phases_not_converged=sum(1 for r in records if r["q_converged"] == 0),
        rss_start_mib=round(rss_start, 1),
        rss_first_full_phase_mib=baseline,
        rss_last_mib=records[-1]["rss_mib"] if records else float("nan"),
        rss_max_after_full_mib=max((r["rss_mib"] for r in full), default=float("nan")),
        rss_growth_after_full_mib=round(full[-1]["rss_mib"] - baseline, 1) if full else float("nan"),
        seconds=round(seconds, 1),
        records=records,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-timesteps", type=int, default=200_000)
    parser.add_argument("--buffer-size", type=int, default=20_000)
    parser.add_argument("--train-freq", type=int, default=2_000)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the result to this file")
    args = parser.parse_args()
    result = soak(args.n_timesteps, args.buffer_size, args.train_freq, args.env, args.seed, verbose=1)
    summary = {k: v for k, v in result.items() if k != "records"}
    print(json.dumps(summary, indent=2))
    if args.json:
        with open(args.json, "w") as file:
            json.dump(result, file, indent=2)
    ok = summary["learning_phases"] == summary["expected_learning_phases"]
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
