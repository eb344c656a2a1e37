"""
Faults injected into training, saving, loading and acting (issue 43): states that are legal but
rare (no embedded row, a phase interrupted by Ctrl-C, every neighbour found overwritten), model
files whose values were edited with their checksums recomputed (a graph FAISS would crash on, values
that do not fit together) and odd paths to save to or load from. Each is refused with a clear error
naming the problem, or handled with no data lost; none takes the process down.
"""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest
from conftest import TINY, assert_same_model
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ


def tiny(**kwargs) -> ANQ:
    return ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **{**TINY, **kwargs})


def round_trip(model: ANQ, path) -> ANQ:
    model.save(path)
    loaded = ANQ.load(path, env=model.env)
    assert_same_model(model, loaded)
    return loaded


# ---------------------------------------------------------------------------------------- 1. no embedded row
def test_save_with_no_embedded_row_after_the_ring_turned_over(tmp_path):
    # buffer_size < train_freq: 200 steps after the first phase every row it embedded is overwritten.
    model = tiny(buffer_size=150, train_freq=200)
    model.learn(350)
    assert model._n_learning_phases == 1 and not model.memory.has_embedding.any()
    loaded = round_trip(model, tmp_path / "wrapped.zip")
    loaded.learn(200, reset_num_timesteps=False)  # and it trains on
    assert loaded._n_learning_phases == 2


def test_save_after_every_row_is_forgotten(tmp_path):
    model = tiny()
    model.learn(250)
    model.forget(model.memory.live_keys())
    loaded = round_trip(model, tmp_path / "forgotten.zip")
    assert len(loaded.memory) == 0 and loaded.memory.next_key == 250


# ---------------------------------------------------------------------------------------- 2. Ctrl-C in INDEX
def test_ctrl_c_during_the_index_build_keeps_the_last_complete_index(tmp_path, monkeypatch):
    from sb3_anq.memory.index import HNSWIndex

    model = tiny()
    model.learn(400)  # two phases
    memory = model.memory
    index, index_keys, q = memory.hnsw_index, memory.index_keys.copy(), memory.q_values.copy()
    vectors = index.vectors()

    def interrupted(self, vectors):
        raise KeyboardInterrupt

    monkeypatch.setattr(HNSWIndex, "add", interrupted)
    with pytest.raises(KeyboardInterrupt):
        model.learn(200, reset_num_timesteps=False)
    monkeypatch.undo()
    assert memory.hnsw_index is index and np.array_equal(memory.index_keys, index_keys)
    assert np.array_equal(memory.hnsw_index.vectors(), vectors)
    indexed = index_keys[memory.contains(index_keys)]
    assert len(indexed) and np.array_equal(memory.q_of(indexed), q[indexed % memory.capacity])  # UPDATE comes after
    observations = memory.get(memory.live_keys()[:64])["observation"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        decision = model.policy.choose(observations)
        actions = model.predict(observations, deterministic=True)[0]
    assert (decision.chosen >= 0).all() and not [w for w in caught if "uniformly at random" in str(w.message)]
    assert np.array_equal(model.predict(observations, deterministic=True)[0], actions)
    loaded = round_trip(model, tmp_path / "interrupted.zip")
    assert np.array_equal(loaded.predict(observations, deterministic=True)[0], actions)


def test_the_random_action_warning_says_why():
    model = tiny()
    with pytest.warns(UserWarning, match="no learning phase has completed yet"):
        model.predict(np.zeros((1, 3), np.float32), deterministic=True)
    model.learn(200)
    model.forget(model.memory.live_keys())
    with pytest.warns(UserWarning, match="every row of the memory's index was overwritten or forgotten"):
        model.predict(np.zeros((1, 3), np.float32), deterministic=True)


# ---------------------------------------------------------------------------------------- 3. overwritten neighbours
def test_the_deterministic_policy_is_a_function_of_the_observation_when_its_neighbours_were_overwritten():
    # The case: the ring turns over between phases, and for some states every neighbour found
    # was overwritten; they are searched again among the live rows instead of acting at random.
    model = tiny(buffer_size=600, train_freq=200, n_neighbors=5)
    model.learn(1100)
    memory = model.memory
    assert memory.oldest_slot_key > memory.index_keys[0]  # rows indexed at the last phase were overwritten
    observations = memory.get(memory.live_keys())["observation"]
    index = memory._index
    plain = index._live_results(*index.hnsw.search(np.ascontiguousarray(model.policy.embed(observations)), 5),
                                memory.oldest_slot_key)[0]
    assert ((plain < 0).all(axis=1)).any(), "no state has all its neighbours overwritten: the test tests nothing"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no random action, so no warning
        first = model.predict(observations, deterministic=True)[0]
        decision = model.policy.choose(observations)
        second = model.predict(observations, deterministic=True)[0]
    assert np.array_equal(first, second)
    assert (decision.chosen >= 0).all() and memory.contains(decision.chosen).all()
    assert memory.contains(decision.keys[decision.keys >= 0]).all()
