"""
Cheap per-phase diagnostics of what the memory holds and whether the policy follows stored
trajectories (issue 17). Patched onto the landed ANQ (no change to sb3_anq): call ``install(path)``
before training; one CSV row per learning phase is appended to ``path``.

Columns (stored = the live rows of the memory at the end of the phase):
  timestep, phase, rows, episodes        memory size, number of stored episodes
  longest_ep, best_ep_return             longest stored episode (steps), best undiscounted stored return
  mean_ep_len, n_survived                mean stored episode length, episodes ended by the time limit
  recent_*                               the same over the episodes that ended since the previous phase
  follow_explore, sameep_explore         fraction of exploring steps whose chosen row is the stored
                                         successor of the previous step's chosen row / from the same
                                         stored episode as it (does the policy ride one trajectory?)
  follow_eval, sameep_eval               the same for the deterministic (evaluation) steps since the previous phase
  run_explore, run_eval                  mean length of the runs of consecutive "follow" steps
  mean_q, mean_mc, phase_s               mean q after the phase, mean observed discounted return-to-go
                                         (no bootstrap), seconds of the phase
  extra columns from ``EXTRA`` (a dict a probe may fill in during the phase)
"""
from __future__ import annotations

import csv
import os
import time

import numpy as np

import sb3_anq.anq.anq as anq_module
import sb3_anq.anq.policies as policies
from sb3_anq.common.q_iteration import episode_returns

EXTRA: dict[str, float] = {}
#: The choice the diagnostics watch: the landed ANQPolicy.choose unless a probe replaces it.
LANDED_CHOOSE = policies.ANQPolicy.choose
INNER: dict = {"choose": LANDED_CHOOSE}


class _Follow:
    def __init__(self) -> None:
        self.reset()
        self.prev = -1

    def reset(self) -> None:
        self.n = self.follow = self.same = 0
        self.runs: list[int] = []
        self.run = 0

    def see(self, memory, chosen: int) -> None:
        prev, self.prev = self.prev, chosen
        if prev < 0 or chosen < 0:
            return
        cap = memory.capacity
        ps, cs = prev % cap, chosen % cap
        self.n += 1
        same = memory.episode_ids[ps] == memory.episode_ids[cs] and memory.env_indices[ps] == memory.env_indices[cs]
        self.same += int(same)
        fol = bool(same and memory.episode_steps[cs] == memory.episode_steps[ps] + 1)
        self.follow += int(fol)
        if fol:
            self.run += 1
        elif self.run:
            self.runs.append(self.run)
            self.run = 0

    def summary(self) -> tuple[float, float, float, int]:
        runs = self.runs + ([self.run] if self.run else [])
        n = max(self.n, 1)
        return self.follow / n, self.same / n, float(np.mean(runs)) if runs else 0.0, self.n


def install(path: str) -> None:
    explorer, evaluate = _Follow(), _Follow()
    def choose(self, observations, explore=False):
        out = INNER["choose"](self, observations, explore)
        if len(out[1]) == 1 and self.memory is not None:
            (explorer if explore else evaluate).see(self.memory, int(out[1][0]))
        return out

    policies.ANQPolicy.choose = choose
    orig_train = anq_module.ANQ.train
    state = {"last_key": 0, "header": not os.path.exists(path)}

    def train(self, gradient_steps: int, batch_size: int = 512) -> None:
        tic = time.perf_counter()
        orig_train(self, gradient_steps, batch_size)
        seconds = time.perf_counter() - tic
        memory = self.replay_buffer
        keys = memory.live_keys()
        slots = keys % memory.capacity
        ep = memory.episode_ids[slots] * 1024 + memory.env_indices[slots]
        uniq, inv = np.unique(ep, return_inverse=True)
        lengths = np.bincount(inv)
        returns = np.bincount(inv, weights=memory.rewards[slots].astype(np.float64))
        last_key = np.zeros(len(uniq), dtype=np.int64)
        np.maximum.at(last_key, inv, keys)
        survived = np.zeros(len(uniq), dtype=bool)
        np.logical_or.at(survived, inv, memory.truncated[slots])
        # the running episode (not ended) is excluded from "recent"
        ended = np.zeros(len(uniq), dtype=bool)
        np.logical_or.at(ended, inv, memory.terminated[slots] | memory.truncated[slots])
        recent = ended & (last_key >= state["last_key"])
        state["last_key"] = memory.next_key
        fe, se, re, ne = explorer.summary()
        fv, sv, rv, nv = evaluate.summary()
        explorer.reset()
        evaluate.reset()
        row = {
            "timestep": self.num_timesteps,
            "phase": self._n_learning_phases,
            "rows": len(keys),
            "episodes": len(uniq),
            "longest_ep": int(lengths.max()),
            "best_ep_return": round(float(returns.max()), 1),
            "mean_ep_len": round(float(lengths.mean()), 1),
            "n_survived": int(survived.sum()),
            "recent_n": int(recent.sum()),
            "recent_mean_len": round(float(lengths[recent].mean()), 1) if recent.any() else 0.0,
            "recent_max_len": int(lengths[recent].max()) if recent.any() else 0,
            "recent_best_return": round(float(returns[recent].max()), 1) if recent.any() else 0.0,
            "recent_mean_return": round(float(returns[recent].mean()), 1) if recent.any() else 0.0,
            "follow_explore": round(fe, 3),
            "sameep_explore": round(se, 3),
            "run_explore": round(re, 2),
            "n_explore": ne,
            "follow_eval": round(fv, 3),
            "sameep_eval": round(sv, 3),
            "run_eval": round(rv, 2),
            "n_eval": nv,
            "mean_q": round(float(memory.q_values[slots].mean()), 2),
            # the discounted return-to-go actually observed (no bootstrap): q far above it = optimism
            "mean_mc": round(float(episode_returns(memory.episode_ids[slots], memory.episode_steps[slots],
                                                   memory.rewards[slots], memory.terminated[slots], self.gamma).mean()), 2),
            "phase_s": round(seconds, 1),
        }
        row.update({k: (round(v, 4) if isinstance(v, float) else v) for k, v in EXTRA.items()})
        with open(path, "a", newline="") as f:
            state.setdefault("fields", list(row))  # columns fixed by the first row
            writer = csv.DictWriter(f, fieldnames=state["fields"], extrasaction="ignore", restval="")
            if state["header"]:
                writer.writeheader()
                state["header"] = False
            writer.writerow(row)

    anq_module.ANQ.train = train
