"""research.ars_offset: OffsetARS (the stored actions regressed, pairs with or without noise) and BaseReplayARS (elite_ars)."""

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ
from research.ars_offset import BaseReplayARS, OffsetARS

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
    *_, before_clip = rule._regression(obs, np.repeat(gains[None], len(obs), axis=0))
    stored = memory.actions[rows].reshape(len(rows), -1)
    assert np.allclose(stored, np.clip(before_clip, -1, 1), atol=1e-4), (env, rows[:3])  # float32 against float64 sums


def test_the_offset_arm_regresses_the_stored_actions_themselves(model):
    rule = model.acting_rule
    assert np.abs(rule.taken_with).sum() > 0 and np.array_equal(rule._replayed, model.memory.action_of(rule.elite.keys))


def test_the_base_replay_arm_is_elite_ars():
    kwargs = {**ARS, "elite_episodes": 6, "alive_bonus_offset": -1.0}
    models = [ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **TINY,
                  policy_kwargs=dict(acting_rule=rule, acting_rule_kwargs=extra)) for rule, extra in
              ((BaseReplayARS, {**kwargs, "noise_free_pairs": True}), ("elite_ars", kwargs))]
    for model in models:
        model.learn(2400)
    assert models[0].acting_rule.updates >= 1
    assert np.array_equal(models[0].memory.actions, models[1].memory.actions)
    assert np.array_equal(models[0].acting_rule.correction, models[1].acting_rule.correction)
    with pytest.raises(ValueError, match="noise_free_pairs must be True"):
        BaseReplayARS(None, None, noise_free_pairs=False)


def test_stand_first_takes_the_offset_only_while_the_elite_stands():
    from types import SimpleNamespace

    from research.ars_offset import StandFirstARS
    from sb3_anq.anq.acting.elite import EliteEpisodes

    rule = StandFirstARS(None, None, elite_neighbors=2, alive_bonus_offset=-1.0)
    truncated = np.zeros(10, dtype=bool)
    rule.memory = SimpleNamespace(capacity=10, truncated=truncated, alive=np.ones(10, dtype=bool),
                                  episode_ids=np.array([0] * 4 + [1] * 3 + [2] * 3))
    rule.elite = EliteEpisodes(np.arange(7), np.zeros((7, 1)), np.zeros((7, 1)), np.zeros(7),
                               np.array([0] * 4 + [1] * 3), np.zeros(1), np.ones(1))
    assert not rule.elite_stands()
    truncated[3] = True  # episode 0 reached the time limit: one of the elite's two
    assert rule.elite_stands()
    rule.offset_on = False
    assert rule.score(0, 40.0) == 40.0
    rule.offset_on = True
    assert rule.score(0, 40.0) == 40.0 - 4  # four steps at -1


def test_the_best_correction_is_the_one_whose_batch_had_the_highest_mean_return():
    from research.ars_offset import BestCorrectionARS

    rule = BestCorrectionARS(None, None, elite_neighbors=2, n_directions=1, top_directions=1, step_size=0.5)
    rule.correction, rule.rng = np.zeros((1, 2)), np.random.default_rng(0)
    corrections = []
    for returns in ((10.0, 20.0), (5.0, 7.0), (15.0, 15.0)):  # batch means 15, 6 and 15 (a tie: the later)
        rule._new_batch()
        rule.running = {0: (0, 0), 1: (0, 1)}
        corrections.append(rule.correction.copy())
        rule.episodes_ended(np.array([0, 1]), np.array([0, 1]), np.array(returns))
    assert rule.updates == 3 and rule.best_return == 15.0
    assert not np.array_equal(corrections[0], corrections[2])  # the first two batches moved M
    assert np.array_equal(rule.best_correction, corrections[2])


def test_the_best_correction_acts_deterministically_and_the_last_explores():
    from research.ars_offset import BestCorrectionARS
    from sb3_anq.anq.acting import EliteARS

    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **TINY,
                policy_kwargs=dict(acting_rule=BestCorrectionARS, acting_rule_kwargs=ARS))
    model.learn(3300)
    rule = model.acting_rule
    assert rule.updates >= 2 and rule.best_correction is not None
    assert not np.array_equal(rule.best_correction, rule.correction)
    observations = model.memory.observations[:5].reshape(5, -1)
    last = rule.correction
    decision = rule.act(observations)
    assert rule.correction is last
    rule.correction = rule.best_correction
    expected = EliteARS.act(rule, observations)
    rule.correction = last
    assert np.array_equal(decision.actions, expected.actions) and np.array_equal(decision.correction, expected.correction)
