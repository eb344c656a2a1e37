import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_anq import ANQ

SMALL = dict(buffer_size=5_000, train_freq=500, gradient_steps=5, batch_size=64,
             policy_kwargs=dict(net_arch=[32, 32, 32], embedding_dim=16))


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
    scaled, chosen, keys, _ = model.policy.choose(obs)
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


def test_learning_phases_fall_on_multiples_of_train_freq():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(700)  # one phase at 500, 200 steps waiting
    assert model._n_learning_phases == 1
    model.learn(300, reset_num_timesteps=False)  # the phase at 1000
    assert model._n_learning_phases == 2 and model.num_timesteps == 1_000


def test_save_load_round_trip(tmp_path):
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(1_000)
    model.save(tmp_path / "anq")
    loaded = ANQ.load(tmp_path / "anq", env=make_vec_env("Pendulum-v1", n_envs=1))
    obs = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert len(loaded.memory) == len(model.memory)
    np.testing.assert_array_equal(loaded.memory.get(model.memory.live_keys())["q"],
                                  model.memory.get(model.memory.live_keys())["q"])
    loaded.learn(500, reset_num_timesteps=False)
    assert loaded.num_timesteps == 1_500 and len(loaded.memory) == 1_500 and loaded._n_learning_phases == 3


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
    assert model.action_noise is noise and model.policy.action_noise is noise
    model.learn(600)


class NaNAfter(gym.Wrapper):
    def __init__(self, env, step):
        super().__init__(env)
        self.count, self.bad_step = 0, step

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.count += 1
        if self.count == self.bad_step:
            obs = obs * np.nan
        return obs, reward, terminated, truncated, info


def test_nan_observation_stops_learning_and_keeps_memory(tmp_path):
    env = DummyVecEnv([lambda: NaNAfter(gym.make("Pendulum-v1"), 300)])
    model = ANQ("MlpPolicy", env, seed=0, **SMALL)
    with pytest.raises(ValueError, match=r"NaN or infinite next observation at timestep 300 \(env index 0\)"):
        model.learn(1_000)
    assert len(model.memory) == 299
    rows = model.memory.get(model.memory.live_keys())
    assert np.isfinite(rows["observation"]).all() and np.isfinite(rows["next_observation"]).all()
    model.save(tmp_path / "after_nan.zip")
    assert len(ANQ.load(tmp_path / "after_nan.zip").memory) == 299


@pytest.mark.parametrize(
    "space, message",
    [
        (spaces.Discrete(3), "Box"),
        (spaces.MultiDiscrete([2, 3]), "Box"),
    ],
)
def test_rejects_non_box_action_spaces(space, message):
    class Env(gym.Env):
        observation_space = spaces.Box(-1, 1, (3,), np.float32)
        action_space = space

    with pytest.raises((ValueError, AssertionError), match=message):
        ANQ("MlpPolicy", Env(), **SMALL)


def test_rejects_image_observations():
    class ImageEnv(gym.Env):
        observation_space = spaces.Box(0, 255, (32, 32, 3), np.uint8)
        action_space = spaces.Box(-1, 1, (1,), np.float32)

    with pytest.raises(ValueError, match="image"):
        ANQ("MlpPolicy", ImageEnv(), **SMALL)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_neighbors=0), "n_neighbors"),
        (dict(n_neighbors=10_000), "n_neighbors"),
        (dict(buffer_size=10, batch_size=64), "buffer_size"),
        (dict(noise_std=-0.1), "noise_std"),
        (dict(q_tolerance=0.0), "q_tolerance"),
        (dict(gamma=1.0), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(q_aggregation="median"), "q_aggregation"),
        (dict(q_lower_bound="mc"), "q_lower_bound"),
        (dict(noise_std_final=-1.0), "noise_std_final"),
        (dict(min_similarity=1.5), "min_similarity"),
        (dict(min_similarity=0.5, unknown_value="zero"), "unknown_value"),
        (dict(unknown_value="max"), "needs min_similarity"),
        (dict(softmax_temperature=0.0), "softmax_temperature"),
        (dict(neighbor_weighting="gaussian"), "neighbor_weighting"),
        (dict(neighbor_weighting="inverse_distance", q_aggregation="max"), "q_aggregation='mean'"),
        (dict(neighbor_weighting="inverse_distance", kernel_delta=0.0), "kernel_delta"),
        (dict(softmax_temperature=-1.0), "softmax_temperature"),
        (dict(noise_std_final=0.0, action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(1), np.ones(1))),
         "noise_std_final"),
    ],
)
def test_rejects_bad_hyperparameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ANQ("MlpPolicy", "Pendulum-v1", **{**SMALL, **kwargs})


def test_predict_rejects_wrong_shape():
    model = ANQ("MlpPolicy", "Pendulum-v1", **SMALL)
    with pytest.raises(ValueError, match="shape"):
        model.predict(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="tuple"):
        model.predict((np.zeros(3, np.float32), {}))


def test_save_and_load_replay_buffer_relinks_policy(tmp_path):
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(1_000)
    model.save_replay_buffer(tmp_path / "memory.pkl")
    fresh = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    fresh.load_replay_buffer(tmp_path / "memory.pkl")
    assert fresh.policy.memory is fresh.memory and len(fresh.memory) == 1_000 and fresh.memory.is_indexed


def test_trajectory_bound_and_noise_decay_in_a_run(tmp_path):
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, q_lower_bound="trajectory", noise_std=0.2,
                noise_std_final=0.0, **SMALL)
    model.learn(2_000)
    # noise stepped down at each phase: after the last one (at 2000 of 2000 steps) it is the final value
    assert model._n_learning_phases == 4
    assert np.allclose(model.action_noise._sigma, 0.0, atol=1e-6)
    assert model.policy.action_noise is model.action_noise
    # every q is at least its row's own-trajectory return bootstrapped by the chain end's q
    from sb3_anq.common.q_iteration import trajectory_terms

    memory = model.memory
    keys = memory.live_keys()
    slots = keys % memory.capacity
    partial, discount, end = trajectory_terms(memory.successor_positions(keys), memory.rewards[slots], model.gamma)
    q = memory.q_values[slots]
    has_bound = end != np.arange(len(keys))
    assert has_bound.sum() > len(keys) // 2
    assert (q[has_bound] >= partial[has_bound] + discount[has_bound] * q[end[has_bound]] - 2 * model.q_tolerance).all()
    model.save(tmp_path / "m.zip")
    loaded = ANQ.load(tmp_path / "m.zip")
    assert loaded.q_lower_bound == "trajectory" and loaded.noise_std_final == 0.0
    assert np.allclose(loaded.action_noise._sigma, 0.0, atol=1e-6)


def _pendulum_q_after_1000_steps(**kwargs):
    """A small Pendulum run with these settings: the model, every stored row's q, and its reward."""
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL, **kwargs)
    model.learn(1_000)
    memory = model.memory
    slots = memory.live_keys() % memory.capacity
    return model, memory.q_values[slots].copy(), memory.rewards[slots]


def test_radius_cut_off_in_a_run():
    run = _pendulum_q_after_1000_steps
    base, q_base, _ = run()
    assert base.min_similarity is None and "train/unknown_neighbors" not in base.logger.name_to_value
    # a cut-off every neighbour passes changes nothing
    _, q_all, _ = run(min_similarity=-1.0)
    np.testing.assert_allclose(q_all, q_base, rtol=1e-5, atol=1e-4)
    # min_similarity 1.0: only exact duplicates are known (in practice the row that follows, whose s_t
    # is this s_t+1), about 9 of the 10 neighbours unknown
    ignore, q_ignore, _ = run(min_similarity=1.0, unknown_value="ignore")
    assert 0.8 < ignore.logger.name_to_value["train/unknown_neighbors"] <= 1.0
    # Pendulum's rewards are <= 0: leaving the other neighbours' (negative) q out raises q
    assert q_ignore.mean() > q_base.mean()
    optimistic, q_opt, rewards = run(min_similarity=1.0, unknown_value="max")
    assert 0.8 < optimistic.logger.name_to_value["train/unknown_neighbors"] <= 1.0
    assert q_opt.mean() > q_ignore.mean()  # unknown neighbours at the highest q, not left out
    gamma, tol = optimistic.gamma, optimistic.q_tolerance
    assert (q_opt <= rewards + gamma * q_opt.max() + 2 * tol / (1 - gamma)).all()  # v never above max q


def test_distance_weighted_policy_evaluation_in_a_run(tmp_path):
    run = _pendulum_q_after_1000_steps
    base, q_base, _ = run()
    # a huge delta makes every weight about 1 / delta: the plain mean of eq. (6)
    _, q_flat, _ = run(neighbor_weighting="inverse_distance", kernel_delta=1e9)
    np.testing.assert_allclose(q_flat, q_base, rtol=1e-4, atol=1e-3)
    model, q_idw, _ = run(neighbor_weighting="inverse_distance", kernel_delta=1e-4)
    assert not np.allclose(q_idw, q_base, atol=1e-2)
    # every row's q is r + gamma * the kernel-weighted mean of its s_t+1's neighbours' q in memory
    memory = model.memory
    keys = memory.live_keys()
    slots = keys % memory.capacity
    embeddings = model.policy.embed(memory.next_observations[slots])
    nb_keys, nb_sims = memory.search(embeddings, model.n_neighbors, normalized=True)
    w = np.where(nb_keys >= 0, 1.0 / (2.0 - 2.0 * nb_sims + 1e-4), 0.0)
    v = (memory.q_values[np.maximum(nb_keys, 0) % memory.capacity] * w).sum(axis=1) / w.sum(axis=1)
    target = memory.rewards[slots] + model.gamma * np.where(memory.terminated[slots], 0.0, v)
    close = np.isclose(memory.q_values[slots], target, atol=0.05 * np.abs(target).max())
    assert close.mean() > 0.9  # not all: the phase searched from the successor's node (approximate)
    model.save(tmp_path / "m.zip")
    loaded = ANQ.load(tmp_path / "m.zip")
    assert loaded.neighbor_weighting == "inverse_distance" and loaded.kernel_delta == 1e-4


def test_softmax_exploration_draws_stored_actions_by_q(tmp_path):
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, softmax_temperature=1.0, noise_std=0.0, **SMALL)
    model.learn(1_000)
    policy, memory = model.policy, model.memory
    obs = np.repeat(np.random.default_rng(0).normal(size=(1, 3)).astype(np.float32), 4000, axis=0)
    scaled, chosen, keys, _ = policy.choose(obs, explore=True)
    # every exploring action is exactly a stored neighbour's (no noise here)
    np.testing.assert_array_equal(scaled, memory.get(chosen)["action"])
    assert (chosen[:, None] == keys).any(axis=1).all()
    # drawn with frequency exp(q / T) / sum: compare with the softmax of the neighbours' q
    q = memory.get(keys[0])["q"].astype(np.float64)
    expected = np.exp(q - q.max()) / np.exp(q - q.max()).sum()
    frequency = (chosen[:, None] == keys[0][None, :]).mean(axis=0)
    np.testing.assert_allclose(frequency, expected, atol=0.03)
    # deterministic predict and the default choose keep the argmax of eq. (9)
    _, best, _, _ = policy.choose(obs[:1])
    assert memory.get(best)["q"][0] == q.max()
    deterministic, _ = model.predict(obs[:5], deterministic=True)
    np.testing.assert_array_equal(policy.scale_action(deterministic), np.repeat(memory.get(best)["action"], 5, axis=0))
    # a very low temperature is the argmax again; a very high one nearly uniform
    policy.softmax_temperature = 1e-6
    assert (policy.choose(obs[:200], explore=True)[1] == best[0]).all()
    policy.softmax_temperature = 1e6
    frequency = (policy.choose(obs, explore=True)[1][:, None] == keys[0][None, :]).mean(axis=0)
    np.testing.assert_allclose(frequency, 1 / keys.shape[1], atol=0.03)
    # saved and restored with the model, and used by learn() while collecting
    model.save(tmp_path / "m.zip")
    loaded = ANQ.load(tmp_path / "m.zip")
    assert loaded.softmax_temperature == 1.0 and loaded.policy.softmax_temperature == 1.0


def test_softmax_exploration_is_used_while_collecting(monkeypatch):
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, softmax_temperature=2.0, **SMALL)
    calls = []
    original = model.policy.choose
    monkeypatch.setattr(model.policy, "choose", lambda obs, explore=False: calls.append(explore) or original(obs, explore))
    model.learn(700)  # random actions until the first phase at 500, then the policy's exploring choice
    assert len(calls) == 200 and all(calls)


def _episode_rows(memory, key):
    """Keys of the stored rows of the episode of row ``key``, in step order."""
    keys = memory.live_keys()
    slots = keys % memory.capacity
    mine = memory.episode_ids[slots] == memory.episode_ids[key % memory.capacity]
    return keys[mine]


def test_online_writes_index_each_finished_episode_with_its_return():
    # Pendulum episodes last 200 steps (time-limit truncations): a phase at 400, episodes end at 600, 800
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, online_writes=True, buffer_size=5_000, train_freq=400,
                gradient_steps=5, batch_size=64)
    model.learn(600)
    memory = model.memory
    assert model._n_learning_phases == 1
    # the episode that ended at step 600 is searchable before the next phase, the running one is not
    assert memory.index_keys[-1] == 599 and len(memory.index_keys) == 600
    episode = _episode_rows(memory, 599)
    assert len(episode) == 200 and memory.truncated[599 % memory.capacity]
    # its q: the discounted return, bootstrapped at the truncation by the mean q of the final state's
    # neighbours (searched before these rows were indexed: a mean of q values stored then)
    slots = episode % memory.capacity
    q, r = memory.q_values[slots].astype(np.float64), memory.rewards[slots].astype(np.float64)
    np.testing.assert_allclose(q[:-1], r[:-1] + model.gamma * q[1:], rtol=1e-5, atol=1e-3)
    tail = (q[-1] - r[-1]) / model.gamma
    older = memory.q_values[np.arange(400) % memory.capacity]
    assert older.min() - 1e-3 <= tail <= older.max() + 1e-3
    np.testing.assert_allclose(memory.embeddings[slots], model.policy.embed(memory.observations[slots]), atol=1e-5)
    # a new row can be the chosen neighbour: the action is exactly its stored action
    obs = memory.observations[slots[50]]
    action, _ = model.predict(obs, deterministic=True)
    chosen = model.policy.choose(obs[None])[1][0]
    assert chosen in set(memory.index_keys.tolist())
    np.testing.assert_allclose(model.policy.scale_action(action), memory.actions[chosen % memory.capacity], atol=1e-6)
    # the next phase rebuilds the index over every row, as without online writes
    model.learn(200, reset_num_timesteps=False)
    assert model._n_learning_phases == 2 and len(memory.index_keys) == 800


def test_online_writes_with_two_envs_keep_index_keys_sorted():
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = ANQ("MlpPolicy", env, seed=0, online_writes=True, buffer_size=5_000, train_freq=200,
                gradient_steps=2, batch_size=64)
    model.learn(1_000)
    keys = model.memory.index_keys
    assert (np.diff(keys) > 0).all() and model.memory._index.ntotal == len(keys)
    assert model.memory.contains(keys).all()


def test_extend_index_adds_only_new_embedded_live_rows():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, buffer_size=1_000, train_freq=300, gradient_steps=1, batch_size=64)
    model.learn(300)
    memory = model.memory
    n = len(memory.index_keys)
    assert len(memory.extend_index(np.arange(0, 10))) == 0  # already indexed
    model.learn(50, reset_num_timesteps=False)
    assert len(memory.extend_index(np.arange(300, 350))) == 0  # no embeddings yet
    memory.set_embeddings(np.arange(300, 320), model.policy.embed(memory.observations[300:320]))
    added = memory.extend_index(np.arange(300, 350))
    np.testing.assert_array_equal(added, np.arange(300, 320))
    assert len(memory.index_keys) == n + 20 == memory._index.ntotal
    found = memory.search(memory.embeddings[305:306], 1, normalized=True)[0]
    assert found[0, 0] == 305
