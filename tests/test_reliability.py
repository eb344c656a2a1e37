"""Bad input gets a clear error that names the problem, and no data is lost: unsupported spaces,
wrong observations, NaN or inf from the env, bad hyperparameters. Files and resumption:
``test_save_load.py``. The long soak run is ``benchmarks/soak.py`` and ``test_soak`` below, marked
``slow`` (run with ``pytest -m slow``).
"""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from conftest import TINY, SpacesEnv, assert_same_model
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_anq import ANQ


class BadValueAt(gym.Wrapper):
    """Returns ``value`` (NaN or inf) in the observation or the reward at its ``step``-th step."""

    def __init__(self, env, step, where, value=np.nan):
        super().__init__(env)
        self.count, self.bad_step, self.where, self.value = 0, step, where, value

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.count += 1
        if self.count == self.bad_step:
            if self.where == "observation":
                obs = np.full_like(obs, self.value)
            else:
                reward = self.value
        return obs, reward, terminated, truncated, info


BOX3 = spaces.Box(-1, 1, (3,), np.float32)
BOX1 = spaces.Box(-1, 1, (1,), np.float32)


# ---------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "action_space",
    [spaces.Discrete(3), spaces.MultiDiscrete([2, 3]), spaces.MultiBinary(3), spaces.Dict({"a": BOX1})],
    ids=["Discrete", "MultiDiscrete", "MultiBinary", "Dict"],
)
def test_rejects_non_box_action_spaces_with_a_value_error(action_space):
    # SB3's own check is an AssertionError naming a tuple of classes: ANQ says what to do instead.
    with pytest.raises(ValueError, match=r"needs a gymnasium.spaces.Box action space.*use an algorithm made for them"):
        ANQ("MlpPolicy", SpacesEnv(BOX3, action_space), **TINY)


def test_rejects_a_discrete_env_given_by_name():
    with pytest.raises(ValueError, match=r"Box action space, got Discrete\(2\)"):
        ANQ("MlpPolicy", "CartPole-v1", **TINY)


def test_rejects_unbounded_actions():
    with pytest.raises(ValueError, match="finite action bounds"):
        ANQ("MlpPolicy", SpacesEnv(BOX3, spaces.Box(-np.inf, np.inf, (1,), np.float32)), **TINY)


@pytest.mark.parametrize(
    "observation_space, message",
    [
        (spaces.Box(0, 255, (32, 32, 3), np.uint8), r"does not take image observations \(Box\(0, 255, \(32, 32, 3\)"),
        (spaces.Dict({"a": BOX3}), "FlattenObservation"),
        (spaces.Discrete(4), "one-hot encode"),
    ],
    ids=["image", "Dict", "Discrete"],
)
def test_rejects_unsupported_observation_spaces(observation_space, message):
    with pytest.raises(ValueError, match=message):
        ANQ("MlpPolicy", SpacesEnv(observation_space, BOX1), **TINY)


@pytest.mark.parametrize("policy", ["MultiInputPolicy", "CnnPolicy"])
def test_rejects_sb3_policies_it_does_not_have_and_says_what_to_do(policy):
    with pytest.raises(ValueError, match=rf"ANQ has no policy '{policy}': its one policy is 'MlpPolicy'.*FlattenObservation"):
        ANQ(policy, "Pendulum-v1", **TINY)


def test_set_parameters_warns_that_the_policy_is_the_memory(saved):
    model, _ = saved
    fresh = ANQ("MlpPolicy", "Pendulum-v1", **TINY)
    with pytest.warns(UserWarning, match="ANQ's policy is its memory.*ANQ.load"):
        fresh.set_parameters(model.get_parameters())


def test_load_does_not_warn_of_an_empty_memory(tmp_path):
    """ANQ.load restores the memory after SB3's set_parameters: a file whose memory is full never warns."""
    model = ANQ("MlpPolicy", "Pendulum-v1", **TINY)
    rng = np.random.default_rng(0)
    n = 300
    for _ in range(n):  # one env step at a time, as collecting appends
        model.memory.append(rng.normal(size=(1, 3)), rng.normal(size=(1, 3)), rng.uniform(-1, 1, (1, 1)), rng.normal(size=1),
                            np.zeros(1, dtype=bool), env_indices=np.zeros(1, dtype=int))
    model.save(tmp_path / "filled.zip")  # num_timesteps is 0: rows appended, not collected
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        loaded = ANQ.load(tmp_path / "filled.zip")
    assert len(loaded.memory) == n


def test_predict_and_explain_reject_wrong_observations(saved):
    model, _ = saved
    for call in (model.predict, model.explain):
        with pytest.raises(ValueError, match=r"shape \(4,\) does not fit the observation space"):
            call(np.zeros(4, np.float32))
        with pytest.raises(ValueError, match=r"shape \(2, 4\) does not fit"):
            call(np.zeros((2, 4), np.float32))
        with pytest.raises(ValueError, match="must be numeric, got dtype <U"):
            call(np.array(["a", "b", "c"]))
        with pytest.raises(ValueError, match="must be numeric, got dtype object"):
            call(np.array([None, 1.0, 2.0], dtype=object))
        with pytest.raises(ValueError, match="NaN or inf"):
            call(np.array([0.0, np.inf, 0.0], np.float32))
    # what is accepted: any numeric dtype of the right shape
    assert model.predict(np.zeros(3, np.float64), deterministic=True)[0].shape == (1,)
    assert model.explain(np.zeros((2, 3), np.int64))[1].action.shape == (1,)


@pytest.mark.parametrize("where, value", [("reward", np.nan), ("reward", np.inf), ("observation", -np.inf)])
def test_non_finite_values_stop_learning_and_leave_a_loadable_memory(tmp_path, where, value):
    env = DummyVecEnv([lambda: BadValueAt(gym.make("Pendulum-v1"), 250, where, value)])
    model = ANQ("MlpPolicy", env, seed=0, **TINY)
    field = "reward" if where == "reward" else "next observation"
    with pytest.raises(ValueError, match=rf"NaN or infinite {field} at timestep 250 \(env index 0\)"):
        model.learn(400)
    assert len(model.memory) == 249 and model._n_learning_phases == 1  # the phase at 200 ran
    model.save(tmp_path / "after.zip")
    loaded = ANQ.load(tmp_path / "after.zip")
    rows = loaded.memory.get(loaded.memory.live_keys())
    assert len(rows["key"]) == 249
    for name in ("observation", "next_observation", "reward", "q"):
        assert np.isfinite(rows[name]).all(), name
    assert_same_model(model, loaded)


def test_non_finite_value_in_the_second_of_two_envs(tmp_path):
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1"), lambda: BadValueAt(gym.make("Pendulum-v1"), 150, "observation")])
    model = ANQ("MlpPolicy", env, seed=0, **{**TINY, "train_freq": 100})
    # vec step 150 of 2 envs: timesteps 299 (env 0) and 300 (env 1); neither row is written
    with pytest.raises(ValueError, match=r"NaN or infinite next observation at timestep 300 \(env index 1\)"):
        model.learn(600)
    assert len(model.memory) == 2 * 149 and model._n_learning_phases == 1
    rows = model.memory.get(model.memory.live_keys())
    assert np.isfinite(rows["next_observation"]).all() and rows["timestep"].max() == 298
    model.save(tmp_path / "after.zip")
    assert_same_model(model, ANQ.load(tmp_path / "after.zip", env=make_vec_env("Pendulum-v1", n_envs=2)))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_neighbors=0), "n_neighbors must be at least 1"),
        (dict(buffer_size=10, batch_size=32), r"buffer_size \(10\) must be at least batch_size \(32\)"),
        (dict(q_tolerance=-1.0), "q_tolerance must be > 0"),
        (dict(q_tolerance=float("nan")), "q_tolerance must be > 0"),
        (dict(gamma=float("nan")), r"gamma must lie in \[0, 1\)"),
        (dict(action_noise="normal"), "action_noise must be an SB3 ActionNoise"),
        (dict(n_neighbors=10_000), "n_neighbors"),
        (dict(gamma=1.0), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(q_lower_bound="mc"), "q_lower_bound"),
        (dict(max_q_iterations=0), "max_q_iterations"),
        (dict(replay_buffer_kwargs=dict(ef_search=0)), "ef_search"),
    ],
)
def test_hyperparameters_are_checked_at_construction_and_at_load(saved, kwargs, message):
    _, path = saved
    with pytest.raises(ValueError, match=message):
        ANQ("MlpPolicy", "Pendulum-v1", **{**TINY, **kwargs})
    if not {"buffer_size", "action_noise"} & set(kwargs):  # load keeps the saved memory size and noise
        with pytest.raises(ValueError, match=message):
            ANQ.load(path, **kwargs)


def test_n_neighbors_has_one_owner_the_policy(saved):
    """ANQ's n_neighbors goes to the policy (its acting rule and the value estimate read it there); twice is refused."""
    model = ANQ("MlpPolicy", "Pendulum-v1", n_neighbors=7, **{k: v for k, v in TINY.items() if k != "n_neighbors"})
    assert model.n_neighbors == model.policy.n_neighbors == model.acting_rule.n_neighbors == 7
    with pytest.raises(ValueError, match="n_neighbors is given twice"):
        ANQ("MlpPolicy", "Pendulum-v1", **{**TINY, "policy_kwargs": {**TINY["policy_kwargs"], "n_neighbors": 3}})
    _, path = saved
    loaded = ANQ.load(path, n_neighbors=3)
    assert loaded.n_neighbors == loaded.acting_rule.n_neighbors == 3 and "n_neighbors" not in vars(loaded)


# ---------------------------------------------------------------------------------------- files
# ---------------------------------------------------------------------------------------- soak
@pytest.mark.slow
def test_soak():
    """200k steps into a 20k-row memory: resident memory stays flat once full, every phase completes."""
    from benchmarks.soak import soak

    result = soak(n_timesteps=200_000, buffer_size=20_000, train_freq=2_000)
    assert result["learning_phases"] == result["expected_learning_phases"]
    assert result["rss_growth_after_full_mib"] < 50, result
