"""
An acting rule under measurement (not a public option; docs/research/learning-redesign.md, option 1): advantage-weighted regression over stored rows, a nonparametric AWR (Peng et al. 2019).

At a state s the action is ``clip(sum_j w_j a_j)`` over the ``n_neighbors`` nearest rows j of the
whole memory (the paper's SEARCH on the Sim-Encoder's embeddings), with
``w_j proportional to exp(min(A_j / beta, log(max_weight)))``, ``A_j = G_j - V(s_j)``: ``G_j`` the row's
discounted Monte-Carlo return-to-go along its stored episode, ``V(s_j)`` the mean of ``G`` over the
``n_neighbors`` nearest rows of ``s_j`` (the kernel is uniform over the nearest rows), ``beta`` the std
of ``A`` over the memory times ``temperature``. ``refresh`` (Algorithm 1's last step) computes ``A``
for every live row. Every action is a stated combination of stored rows (``Decision.weights``).

    python -m benchmarks.compare --envs Hopper-v4 --algos anq-awr --variant anq-awr=anq \\
        --hyperparams "anq-awr:policy_kwargs:dict(acting_rule='research.awr_rule.AdvantageWeighted')" ...
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_anq.anq.acting import ActingRule, BestQ, Decision, Embed


class AdvantageWeighted(ActingRule):
    """:param gamma: discount of the returns-to-go; :param temperature: beta in units of std(A);
    :param max_weight: AWR's weight clip (20 in Peng et al.)"""

    def __init__(self, action_space: Any, embed: Embed, n_neighbors: int = 10, gamma: float = 0.99,
                 temperature: float = 1.0, max_weight: float = 20.0):
        super().__init__(action_space, embed, n_neighbors)
        self.gamma, self.temperature, self.max_weight = float(gamma), float(temperature), float(max_weight)
        self.paper = BestQ(action_space, embed, n_neighbors)
        self.advantage_keys: np.ndarray | None = None  # sorted live keys at the last refresh
        self.scaled_advantages: np.ndarray | None = None  # min(A / beta, log max_weight), aligned

    name = "advantage-weighted"

    def attach(self, memory: Any, rng: np.random.Generator | None = None) -> None:
        super().attach(memory, rng)
        self.paper.attach(memory, rng)

    def refresh(self, keys: np.ndarray, rows: dict[str, np.ndarray], observations: np.ndarray) -> dict[str, float]:
        from sb3_anq.memory import episode_returns

        returns = episode_returns(rows["episode_id"], rows["episode_step"], rows["reward"], rows["terminated"], self.gamma)
        embeddings = self.memory.get(keys, fields=("embedding",))["embedding"]
        near, _ = self.memory.search(embeddings, self.n_neighbors, normalized=True)
        positions = np.searchsorted(keys, np.where(near >= 0, near, keys[0]))
        found = near >= 0
        baseline = np.where(found, returns[positions], 0.0).sum(axis=1) / np.maximum(found.sum(axis=1), 1)
        advantages = returns - baseline
        beta = max(float(advantages.std()) * self.temperature, 1e-8)
        self.advantage_keys = np.asarray(keys, dtype=np.int64)
        self.scaled_advantages = np.minimum(advantages / beta, np.log(self.max_weight))
        return {"awr_beta": beta, "awr_advantage_mean": float(advantages.mean())}

    def act(self, observations: np.ndarray) -> Decision:
        if self.scaled_advantages is None:
            return self.paper.act(observations)
        keys, sims = self.paper.neighbors(observations)
        found = keys >= 0
        positions = np.searchsorted(self.advantage_keys, np.where(found, keys, 0))
        positions = np.minimum(positions, len(self.advantage_keys) - 1)
        known = found & (self.advantage_keys[positions] == keys)  # rows appended since the refresh: no weight
        if not known.any(axis=1).all():
            return self.paper.act(observations)
        scores = np.where(known, self.scaled_advantages[positions], -np.inf)
        weights = np.exp(scores - scores.max(axis=1, keepdims=True))
        weights /= weights.sum(axis=1, keepdims=True)
        stored = self.memory.action_of(np.where(found, keys, keys[:, :1]))
        weighted_sum = np.einsum("nk,nka->na", weights, stored)
        actions = np.clip(weighted_sum, -1.0, 1.0).astype(np.float32)
        chosen = keys[np.arange(len(keys)), weights.argmax(axis=1)]
        return Decision(actions, chosen, keys, sims, self.name, weights.astype(np.float32), weighted_sum)

    def state_dict(self) -> dict[str, Any]:
        return {"advantage_keys": self.advantage_keys, "scaled_advantages": self.scaled_advantages}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.advantage_keys, self.scaled_advantages = state["advantage_keys"], state["scaled_advantages"]
