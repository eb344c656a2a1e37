"""The acting rules under measurement in ``research/`` do what their pages say."""

import numpy as np

from research.offset_rule import OffsetElite
from sb3_anq.memory import KeyValueMemory


def test_the_offset_ranks_episodes_by_return_plus_offset_per_step():
    memory = KeyValueMemory(100, obs_shape=(1,), action_dim=1)
    # A: 4 steps of 1 (return 4, finished); B: 1 step of 3 (return 3, finished)
    for reward, done in [(1, 0), (1, 0), (1, 0), (1, 1), (3, 1)]:
        memory.append(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.array([reward]), np.array([bool(done)]))
    keys = memory.live_keys()
    rule = OffsetElite(None, None, elite_episodes=1, offset=0.0)
    rule.attach(memory)
    assert rule.rank_episodes(keys)[0].tolist() == memory.best_episodes(keys, 1)[0].tolist() == [0, 1, 2, 3]
    rule.offset = -0.5  # A: 4 - 2 = 2, B: 3 - 0.5 = 2.5
    positions, returns = rule.rank_episodes(keys)
    assert positions.tolist() == [4] and returns.tolist() == [2.5]

