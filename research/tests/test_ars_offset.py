"""OffsetARS (research.ars_offset): ARS's score with a per-step offset, and its pairs run without noise."""

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ
from research.ars_offset import BaseReplayARS, OffsetARS
from sb3_anq.anq.acting import EliteRule

TINY = dict(buffer_size=5000, train_freq=400, gradient_steps=2, batch_size=64, learning_starts=0)
ARS = dict(elite_episodes=2, elite_neighbors=4, n_directions=2, top_directions=1, step_size=0.05)


def offset_model(**kwargs):
    rule = dict(acting_rule=OffsetARS, acting_rule_kwargs={**ARS, **kwargs})
    return ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, policy_kwargs=rule, **TINY)


@pytest.fixture(scope="module")
def model():
    model = offset_model(alive_bonus_offset=-1.0, noise_free_pairs=True)
    model.learn(2300)  # 11.5 episodes of 200 steps (a batch is 4 of them), the last phase at 2000
    return model


def test_an_episode_is_scored_by_its_return_plus_the_offset_per_step(model):
    rule, memory = model.acting_rule, model.memory
    episode = int(memory.episode_ids[memory.alive].min())
    rows = memory.alive & (memory.episode_ids == episode)
    by_hand = sum(float(r) for r in memory.rewards[rows]) - 1.0 * int(rows.sum())
    assert rows.sum() == 200 and rule.score(episode, memory.episode_return(episode)) == pytest.approx(by_hand, abs=1e-9)
    assert rule.updates >= 1


def test_the_pairs_episodes_are_stored_without_noise(model):
    """Each stored action of an episode that ran a side of a pair is the rule's perturbed action, no noise added."""
    rule, memory = model.acting_rule, model.memory
    env, (direction, side) = next(iter(rule.running.items()))
    episode = int(memory.current_episodes()[env])
    rows = np.flatnonzero(memory.alive & (memory.episode_ids == episode))
    assert len(rows) > 0
    obs = memory.observations[rows].reshape(len(rows), -1)
    gains = rule.correction + (1.0, -1.0)[side] * rule.exploration * rule.directions[direction]
    expected = rule._correct(EliteRule.act(rule, obs), obs, np.repeat(gains[None], len(obs), axis=0)).actions
    stored = memory.actions[rows].reshape(len(rows), -1)
    assert np.allclose(stored, expected, atol=1e-4), (env, rows[:3])  # float32 against float64 sums


def test_without_the_option_it_is_the_entrys_rule():
    plain = offset_model()
    plain.learn(1200)
    reference = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0,
                    policy_kwargs=dict(acting_rule="elite_ars", acting_rule_kwargs=ARS), **TINY)
    reference.learn(1200)
    assert np.array_equal(plain.acting_rule.correction, reference.acting_rule.correction)
    assert np.array_equal(plain.memory.actions[:1200], reference.memory.actions[:1200])


def test_the_base_replay_elite_regresses_the_actions_less_their_correction():
    rule = dict(acting_rule=BaseReplayARS, acting_rule_kwargs={**ARS, "elite_episodes": 6, "alive_bonus_offset": -1.0,
                                                               "noise_free_pairs": True})
    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, policy_kwargs=rule, **TINY)
    model.learn(4000)
    rule, memory = model.acting_rule, model.memory
    elite, stored = rule.elite, memory.action_of(rule.elite.keys)
    applied = rule.applied[elite.keys % memory.capacity]
    corrected = np.abs(applied).sum(axis=1) > 0
    assert rule.updates >= 1 and 0 < corrected.sum() < len(corrected)  # rows of pairs and of uncorrected episodes
    assert np.array_equal(elite.actions, stored - applied)
