"""
An acting rule under measurement (not a public option; docs/research/learning-redesign.md, issue 35
option 2): the elite rule with the elite ranked by return plus ``offset`` per stored step.

``offset = -1`` on Hopper-v4 ranks by the return without the survival bonus (ARS's ``shift``, the RL
Zoo's ``alive_bonus_offset``); between 0 and -1 part of the bonus is kept. Acting is the entry's
(:class:`~sb3_anq.anq.acting.EliteRule`); only which episodes make the elite changes.

    python -m benchmarks.compare --envs Hopper-v4 --algos anq-offset --variant anq-offset=anq \\
        --hyperparams "anq-offset:policy_kwargs:dict(acting_rule='benchmarks.offset_rule.OffsetElite', \\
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
        assert self.memory is not None
        return self.memory.best_episodes(keys, self.elite_episodes, step_offset=self.offset)
