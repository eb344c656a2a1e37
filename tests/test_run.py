"""Learning runs on cheap envs: what a run leaves in the memory, the policy's choice, VecEnvs,
VecNormalize, SB3 action noise, the trajectory bound and the noise schedule."""

import numpy as np
import pytest
from conftest import SMALL
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

from sb3_anq.common.noise import DecayingGaussianActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_anq import ANQ


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v4"])
def test_learn_short(env_id):
    model = ANQ("MlpPolicy", env_id, seed=0, **SMALL)
    model.learn(1_500)
    assert model.num_timesteps == 1_500
    assert len(model.memory) == 1_500
    assert model.memory is model.replay_buffer
    assert model.memory.is_indexed
    assert model._n_learning_phases == 3
    values = model.logger.name_to_value
    for key in ("train/contrastive_loss", "train/q_iterations", "train/q_max_change", "train/memory_size",
                "train/mean_q", "time/learn_encode_s", "time/learn_index_s", "time/learn_search_s",
                "time/learn_q_iteration_s"):
        assert key in values, key
    mean_reward, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2)
    assert np.isfinite(mean_reward)


def test_deterministic_action_is_a_stored_action():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=1, **SMALL)
    model.learn(1_000)
    obs = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    decision = model.policy.choose(obs)
    scaled, chosen, keys = decision.actions, decision.chosen, decision.keys
    assert decision.rule == "q" and decision.weights is None and decision.correction is None
    rows = model.memory.get(chosen)
    np.testing.assert_array_equal(scaled, rows["action"])  # exactly the stored action
    np.testing.assert_array_equal(model.policy.unscale_action(rows["action"]), actions)
    # the chosen row is the neighbour with the highest q
    neighbour_q = model.memory.get(keys)["q"]
    np.testing.assert_array_equal(rows["q"], neighbour_q.max(axis=1))
    # noise is added once: with sigma 0.1 the noisy action stays close to the deterministic one
    noisy, _ = model.predict(obs, deterministic=False)
    diff = model.policy.scale_action(noisy) - model.policy.scale_action(actions)
    assert 0.03 < np.std(diff) < 0.15


def test_random_actions_before_first_index():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    assert not model.memory.is_indexed
    actions = np.array([model.predict(np.zeros(3, np.float32), deterministic=True)[0] for _ in range(20)])
    assert actions.std() > 0.3  # uniform on [-2, 2]


def test_a_budget_too_short_to_learn_warns_and_so_does_the_random_policy():
    import warnings

    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "train_freq": 2_000})
    with pytest.warns(UserWarning, match=r"will run no learning phase: the budget ends at 1500 env steps, but the "
                                         r"first phase comes after 2000 \(train_freq=2000"):
        model.learn(1_500)
    with pytest.warns(UserWarning, match="acts uniformly at random"):
        model.predict(np.zeros(3, np.float32), deterministic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.predict(np.zeros(3, np.float32), deterministic=True)  # said once
        model.learn(500, reset_num_timesteps=False)  # reaches the phase at 2000: nothing to say
        assert model.memory.is_indexed
        ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).learn(500)
    with pytest.warns(UserWarning, match=r"comes after 1001 .*learning_starts=1000"):
        ANQ("MlpPolicy", "Pendulum-v1", seed=0, learning_starts=1_000, **SMALL).learn(1_000)


def test_learning_leaves_the_global_random_state_alone():
    import torch as th

    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)  # SB3 seeds the global RNGs here, as for SAC
    np.random.seed(123)
    numpy_before, torch_before = np.random.get_state(), th.get_rng_state()
    model.learn(1_000)
    model.predict(np.zeros((4, 3), np.float32), deterministic=False)
    assert np.array_equal(np.random.get_state()[1], numpy_before[1]) and np.random.get_state()[2] == numpy_before[2]
    assert th.equal(th.get_rng_state(), torch_before)


def test_noise_differs_between_envs_and_follows_its_own_stream():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    given = DecayingGaussianActionNoise(np.zeros(1), np.full(1, 0.3), final_sigma=0.1)
    model = ANQ("MlpPolicy", env, seed=0, action_noise=given, **SMALL)
    assert given.rng is None and model.action_noise.rng is model._noise_rng  # ANQ's stream, the user's object untouched
    model.learn(1_000)
    noise = model.action_noise
    assert len(noise.noises) == 2 and noise.noises[0].rng is noise.noises[1].rng
    draws = noise()
    assert not np.array_equal(draws[0], draws[1])  # each env its own draw
    assert np.allclose([n.sigma for n in noise.noises], 0.1, atol=1e-6)  # decayed to the final sigma in every env


def test_learning_phases_fall_on_multiples_of_train_freq():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(700)  # one phase at 500, 200 steps waiting
    assert model._n_learning_phases == 1
    model.learn(300, reset_num_timesteps=False)  # the phase at 1000
    assert model._n_learning_phases == 2 and model.num_timesteps == 1_000


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
def test_two_envs(vec_env_cls):
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0, vec_env_cls=vec_env_cls)
    model = ANQ("MlpPolicy", env, seed=0, **SMALL)
    model.learn(2_000)
    env.close()
    assert len(model.memory) == 2_000
    rows = model.memory.get(model.memory.live_keys())
    assert set(rows["env_index"].tolist()) == {0, 1}
    # each env's rows chain: the next observation of a row is the observation of that env's next row
    for env_index in (0, 1):
        mine = rows["env_index"] == env_index
        obs, next_obs, steps = rows["observation"][mine], rows["next_observation"][mine], rows["episode_step"][mine]
        same_episode = steps[1:] == steps[:-1] + 1
        np.testing.assert_allclose(next_obs[:-1][same_episode], obs[1:][same_episode])


def test_vec_normalize_stores_raw_observations():
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model = ANQ("MlpPolicy", env, seed=0, **SMALL)
    model.learn(1_000)
    rows = model.memory.get(model.memory.live_keys())
    # raw Pendulum observations: cos, sin in [-1, 1], angular velocity in [-8, 8]
    assert np.abs(rows["observation"][:, :2]).max() <= 1.0 + 1e-6
    assert np.abs(rows["observation"][:, 2]).max() > 1.5
    mean_reward, _ = evaluate_policy(model, env, n_eval_episodes=1)
    assert np.isfinite(mean_reward)


def test_sb3_action_noise_object_is_used():
    noise = OrnsteinUhlenbeckActionNoise(mean=np.zeros(1), sigma=0.2 * np.ones(1))
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, action_noise=noise, **SMALL)
    assert model.action_noise is noise and not hasattr(model.policy, "action_noise")  # one owner: the algorithm
    model.learn(600)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    deterministic = model.predict(obs, deterministic=True)[0]
    assert not np.array_equal(model.predict(obs)[0], deterministic)  # the algorithm's noise, drawn once
    assert np.array_equal(model.policy.predict(obs)[0], deterministic)  # the policy alone has none


def test_trajectory_bound_and_noise_decay_in_a_run():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, q_lower_bound="trajectory",
                action_noise=DecayingGaussianActionNoise(np.zeros(1), np.full(1, 0.2), final_sigma=0.0), **SMALL)
    model.learn(2_000)
    # noise stepped down at each phase: after the last one (at 2000 of 2000 steps) it is the final value
    assert model._n_learning_phases == 4
    assert np.allclose(model.action_noise.sigma, 0.0, atol=1e-6) and model.logger.name_to_value["train/noise_std"] == 0.0
    # every q is at least its row's own-trajectory return bootstrapped by the chain end's q
    from sb3_anq.memory import trajectory_terms

    memory = model.memory
    keys = memory.live_keys()
    rows = memory.get(keys)
    partial, discount, end = trajectory_terms(memory.successor_positions(keys), rows["reward"], model.gamma)
    q = rows["q"]
    has_bound = end != np.arange(len(keys))
    assert has_bound.sum() > len(keys) // 2
    assert (q[has_bound] >= partial[has_bound] + discount[has_bound] * q[end[has_bound]] - 2 * model.q_tolerance).all()


def test_the_acting_rule_is_told_of_each_episode_end_with_its_return():
    """``learn`` calls the rule's ``episodes_ended`` at the step that ended episodes (rows APPENDed), and only then."""
    from sb3_anq.anq.acting import BestQ

    calls = []

    class Listening(BestQ):
        def episodes_ended(self, envs, episodes, returns):
            calls.append((envs.copy(), episodes.copy(), returns.copy(), self.memory.steps_into_episode()[envs].copy()))

    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), seed=0,
                **{**SMALL, "train_freq": 200, "policy_kwargs": {**SMALL["policy_kwargs"], "acting_rule": Listening}})
    model.learn(900)  # 450 steps per env: each env's episodes end (time limit, 200 steps) at its steps 200 and 400
    assert len(calls) == 2
    rows = model.memory.get(model.memory.live_keys())
    for envs, episodes, returns, steps in calls:
        assert envs.tolist() == [0, 1] and steps.tolist() == [0, 0]  # the envs' next steps begin new episodes
        for episode, episode_return in zip(episodes, returns):
            in_episode = rows["episode_id"] == episode
            assert in_episode.sum() == 200 and rows["truncated"][in_episode].sum() == 1
            assert episode_return == rows["reward"][in_episode].sum(dtype=np.float64)
