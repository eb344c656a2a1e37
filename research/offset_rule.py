"""
An acting rule under measurement (not a public option; docs/research/learning-redesign.md, option 2): the elite rule with the elite ranked by return plus ``offset`` per stored step.

``offset = -1`` on Hopper-v4 ranks by the return without the survival bonus (ARS's ``shift``, the RL
Zoo's ``alive_bonus_offset``); between 0 and -1 part of the bonus is kept. Acting is the entry's
(:class:`~sb3_anq.anq.acting.EliteRule`); only which episodes make the elite changes.

    python -m benchmarks.compare --envs Hopper-v4 --algos anq-offset --variant anq-offset=anq \\
        --hyperparams "anq-offset:policy_kwargs:dict(acting_rule='research.offset_rule.OffsetElite', \\
        acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, offset=-0.25))" ...
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_anq.anq.acting import EliteRule, Embed


class OffsetElite(EliteRule):
    """:param offset: added to every stored reward for the ranking (the elite's returns are the ranked ones)"""

    def __init__(self, action_space: Any, embed: Embed, n_neighbors: int = 10, offset: float = 0.0, **elite_kwargs: Any):
        super().__init__(action_space, embed, n_neighbors, **elite_kwargs)
        self.offset = float(offset)

    def rank_episodes(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``KeyValueMemory.best_episodes``'s ranking, each episode's return plus ``offset`` per stored row."""
        assert self.memory is not None
        rows = self.memory.get(keys, fields=("episode_id", "reward", "terminated", "truncated"))
        episodes, order = np.unique(rows["episode_id"], return_inverse=True)
        totals = np.bincount(order, weights=np.asarray(rows["reward"], dtype=np.float64), minlength=len(episodes))
        if self.offset:
            totals = totals + self.offset * np.bincount(order, minlength=len(episodes))
        ended = np.zeros(len(episodes), dtype=bool)
        np.logical_or.at(ended, order, rows["terminated"] | rows["truncated"])
        ranked = np.flatnonzero(ended)[np.argsort(-totals[ended], kind="stable")][: self.elite_episodes]
        positions = np.flatnonzero(np.isin(order, ranked))
        return positions, totals[order[positions]]
