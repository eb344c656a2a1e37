"""The acting rules under measurement in ``benchmarks/`` (issue 35's options 2 and 3) do what their pages say."""

import numpy as np
from conftest import TINY
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.ars_rule import ARSCorrected
from benchmarks.offset_rule import OffsetElite
from sb3_anq import ANQ
from sb3_anq.anq.acting import EliteRule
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


def test_the_ars_correction_is_updated_from_antithetic_returns_and_acts_on_top_of_the_regression():
    kwargs = dict(elite_episodes=2, elite_neighbors=4, n_directions=2, top_directions=1, step_size=0.05)
    settings = {**TINY, "policy_kwargs": {**TINY["policy_kwargs"], "acting_rule": ARSCorrected, "acting_rule_kwargs": kwargs}}
    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **settings)
    model.learn(2400)  # 12 episodes of 200 steps; 4 a batch
    rule = model.policy.acting_rule
    assert rule.updates >= 1 and np.abs(rule.correction).sum() > 0
    obs = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32)
    decision = rule.act(obs)
    plain = EliteRule.act(rule, obs)
    expected = plain.weighted_sum + rule.elite.standardize(obs) @ rule.correction.T
    assert np.allclose(decision.weighted_sum, expected) and np.array_equal(decision.actions, np.clip(expected, -1, 1).astype(np.float32))
