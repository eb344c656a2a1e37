"""The fast paths give the results of the plain ones: numpy encoder, search shortcuts, action scaling."""

import numpy as np
import pytest
from conftest import SMALL
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

from sb3_anq import ANQ
from sb3_anq.anq.policies import NUMPY_MAX_BATCH, SimEncoder
from sb3_anq.memory import ANQMemory



def torch_forward(encoder, obs):
    with th.no_grad():
        return encoder(th.as_tensor(obs)).numpy()


@pytest.mark.parametrize("activation", [th.nn.ReLU, th.nn.Tanh])
@pytest.mark.parametrize("batch", [1, 7, 300])
def test_numpy_forward_equals_torch_forward(activation, batch):
    th.manual_seed(0)
    encoder = SimEncoder(11, 64, activation_fn=activation)
    rng = np.random.default_rng(0)
    encoder.set_input_statistics(rng.normal(size=11) * 3, rng.uniform(0.1, 5, size=11))
    with th.no_grad():  # gains and offsets away from their initial 1 and 0
        for module in encoder.net:
            if isinstance(module, th.nn.LayerNorm):
                module.weight.uniform_(-2, 2)
                module.bias.uniform_(-1, 1)
    obs = (rng.normal(size=(batch, 11)) * 4).astype(np.float32)
    got = encoder.forward_numpy(obs)
    np.testing.assert_allclose(got, torch_forward(encoder, obs), rtol=0, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)


def test_numpy_forward_with_a_zero_gain_and_after_an_update():
    th.manual_seed(1)
    encoder = SimEncoder(5, 8, net_arch=(16, 16, 16))
    obs = np.random.default_rng(1).normal(size=(3, 5)).astype(np.float32)
    encoder.forward_numpy(obs)  # fills the cache of folded weights
    with th.no_grad():
        encoder.net[1].weight[3] = 0.0  # a zero gain cannot be folded into the weights
        encoder.net[0].weight.mul_(1.5)  # an in-place update must invalidate the cache
    for rows in (obs[:1], obs):
        np.testing.assert_allclose(encoder.forward_numpy(rows), torch_forward(encoder, rows), rtol=0, atol=2e-6)


def test_embed_small_and_large_batches_agree():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    obs = np.random.default_rng(0).normal(size=(NUMPY_MAX_BATCH + 50, 3)).astype(np.float32)
    large = model.policy.embed(obs)  # torch
    small = np.concatenate([model.policy.embed(obs[i : i + 1]) for i in range(len(obs))])  # numpy, one by one
    np.testing.assert_allclose(large, small, rtol=0, atol=2e-6)


def test_unscale_action_is_sb3s_bit_for_bit():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    scaled = np.random.default_rng(0).uniform(-1, 1, size=(1000, 1)).astype(np.float32)
    expected = BasePolicy.unscale_action(model.policy, scaled)
    got = model.policy.unscale_action(scaled)
    assert got.dtype == expected.dtype
    np.testing.assert_array_equal(got, expected)


def unit_rows(n, d, seed):
    x = np.random.default_rng(seed).normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def indexed_memory(n=2000, d=8):
    obs = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    memory = ANQMemory(n, obs, spaces.Box(-1.0, 1.0, (1,), np.float32))
    # a smooth trajectory: consecutive rows are near each other, as in an episode
    walk = np.cumsum(np.random.default_rng(0).normal(size=(n, d)) * 0.1, axis=0).astype(np.float32)
    for i in range(n):
        memory.append(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 1)), [0.0], [False])
    keys = memory.live_keys()
    memory.set_embeddings(keys, walk)
    memory.index()
    return memory, keys, memory.get(keys)["embedding"]


def test_search_normalized_queries_equal_the_normalising_path():
    memory, _, _ = indexed_memory()
    queries = unit_rows(50, 8, seed=3)
    keys_a, sims_a = memory.search(queries, 5)
    keys_b, sims_b = memory.search(queries, 5, normalized=True)
    np.testing.assert_array_equal(keys_a, keys_b)
    np.testing.assert_allclose(sims_a, sims_b, atol=1e-6)
    single_keys, _ = memory.search(queries[0], 5, normalized=True)  # a 1-d query
    np.testing.assert_array_equal(single_keys, keys_a[:1])


def test_search_from_entry_rows_finds_the_exact_neighbours():
    memory, keys, embeddings = indexed_memory()
    rows = np.arange(0, len(keys), 7)
    queries = embeddings[rows]  # each query is the embedding of an indexed row: its own entry
    found, sims = memory.search(queries, 5, normalized=True, entry_keys=keys[rows])
    assert (found[:, 0] == keys[rows]).all()  # a row is its own nearest neighbour
    np.testing.assert_allclose(sims[:, 0], 1.0, atol=1e-5)
    exact = np.argsort(-(queries @ embeddings.T), axis=1)[:, :5]
    recall = np.mean([len(set(found[i]) & set(keys[exact[i]])) / 5 for i in range(len(rows))])
    assert recall >= 0.95
    assert (np.diff(sims, axis=1) <= 1e-6).all()  # best first
    with pytest.raises(KeyError):
        memory.search(queries[:1], 5, normalized=True, entry_keys=[len(keys) + 10])


def test_search_from_entries_where_given_and_from_the_top_elsewhere():
    memory, keys, embeddings = indexed_memory(n=500)
    rows = np.arange(0, 500, 7)
    queries = embeddings[rows]
    entry_keys = np.where(rows % 2 == 0, keys[rows], -1)  # every other query has no entry node
    found, sims = memory.search(queries, 5, normalized=True, entry_keys=entry_keys)
    plain = entry_keys < 0
    top_found, top_sims = memory.search(queries[plain], 5, normalized=True)
    np.testing.assert_array_equal(found[plain], top_found)  # the same as a plain search, query by query
    np.testing.assert_array_equal(sims[plain], top_sims)
    from_entry = memory.search(queries[~plain], 5, normalized=True, entry_keys=entry_keys[~plain])[0]
    np.testing.assert_array_equal(found[~plain], from_entry)


def test_learning_phase_with_ef_construction():
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, replay_buffer_kwargs=dict(ef_construction=16), **SMALL)
    model.learn(1_000)
    assert model.memory.ef_construction == 16
    assert model.memory.is_indexed and np.isfinite(model.memory.get(model.memory.live_keys())["q"]).all()


def test_terminal_rows_keep_q_equal_reward_without_a_search():
    model = ANQ("MlpPolicy", "InvertedPendulum-v4", seed=0, **SMALL)
    model.learn(1_000)
    rows = model.memory.get(model.memory.live_keys())
    terminal = rows["terminated"]
    assert terminal.any()
    np.testing.assert_allclose(rows["q"][terminal], rows["reward"][terminal], rtol=1e-6)


@pytest.mark.parametrize("forget_one", ["no", "then_index", "since_index"])
def test_search_never_returns_rows_overwritten_since_the_index(forget_one):
    memory, keys, embeddings = indexed_memory(n=500)
    if forget_one != "no":  # then_index: index keys with a gap (the non-contiguous path); since_index: the selector's
        memory.forget(keys[[100]])
        if forget_one == "then_index":
            memory.index()
    for i in range(120):  # overwrite the 120 oldest rows; the index still holds them
        memory.append(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 1)), [0.0], [False])
    for rows in (embeddings[:50], embeddings[:1], embeddings[300:301]):
        found, sims = memory.search(rows, 10, normalized=True)
        valid = found >= 0
        assert (found[valid] >= memory.oldest_slot_key).all()
        assert memory.contains(found[valid]).all()
        assert np.isneginf(sims[~valid]).all()
    found, _ = memory.search(embeddings[:50], 10, normalized=True)
    assert (found == -1).any()  # queries among the overwritten rows lose some neighbours


def test_sorted_positions_equals_searchsorted():
    from sb3_anq.memory import sorted_positions

    rng = np.random.default_rng(0)
    contiguous = np.arange(1000, 6000, dtype=np.int64)
    holes = np.delete(contiguous, rng.choice(len(contiguous), 300, replace=False))
    for sorted_keys in (contiguous, holes):
        queries = rng.choice(sorted_keys, size=(200, 10))
        np.testing.assert_array_equal(sorted_positions(sorted_keys, queries), np.searchsorted(sorted_keys, queries))
