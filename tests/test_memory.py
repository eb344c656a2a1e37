import pickle

import numpy as np
import pytest
from gymnasium import spaces

from sb3_anq.memory import ANQMemory, HNSWIndex
from sb3_anq.memory.codec import decode_memory, encode_memory
from sb3_anq.memory.graph_codec import decode_neighbors, encode_neighbors
from sb3_anq.memory.npz import memory_from_bytes, memory_to_bytes

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)


def make_memory(capacity=10, n_envs=1, **kwargs):
    return ANQMemory(capacity, OBS, ACT, n_envs=n_envs, **kwargs)


def append_rows(memory, n, start=0.0, done_every=None):
    keys = []
    for i in range(n):
        value = start + i
        done = done_every is not None and (i + 1) % done_every == 0
        keys.append(
            memory.append(
                np.full((1, 3), value), np.full((1, 3), value + 1), np.full((1, 2), 0.5), [value], [done], [False]
            )[0]
        )
    return np.array(keys)


def test_append_get_update():
    memory = make_memory()
    keys = append_rows(memory, 4)
    assert keys.tolist() == [0, 1, 2, 3]
    assert len(memory) == 4
    rows = memory.get(keys[[1, 3]])
    np.testing.assert_array_equal(rows["observation"][:, 0], [1.0, 3.0])
    np.testing.assert_array_equal(rows["next_observation"][:, 0], [2.0, 4.0])
    np.testing.assert_array_equal(rows["reward"], [1.0, 3.0])
    np.testing.assert_array_equal(rows["episode_step"], [1, 3])
    memory.update(keys[[1, 3]], [10.0, 30.0])
    np.testing.assert_array_equal(memory.get(keys)["q"], [0.0, 10.0, 2.0, 30.0])


def test_provenance_episodes_and_envs():
    memory = make_memory(capacity=20, n_envs=2)
    for step in range(3):
        memory.append(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 2)), [0, 0], [step == 1, False], [False, False],
                      timesteps=[10 * step + 1, 10 * step + 2])
    rows = memory.get(np.arange(6))
    assert rows["env_index"].tolist() == [0, 1, 0, 1, 0, 1]
    # env 0 ended its episode at step 1: its third row starts a new episode
    assert rows["episode_step"].tolist() == [0, 0, 1, 1, 0, 2]
    ep = rows["episode_id"]
    assert ep[0] == ep[2] != ep[4] and ep[1] == ep[3] == ep[5]
    assert rows["timestep"].tolist() == [1, 2, 11, 12, 21, 22]


def test_trim_at_capacity_keeps_keys_stable():
    memory = make_memory(capacity=5)
    keys = append_rows(memory, 8)
    assert len(memory) == 5
    np.testing.assert_array_equal(memory.live_keys(), keys[3:])
    # a kept row still resolves to its own data under its original key
    assert memory.get([4])["observation"][0, 0] == 4.0
    with pytest.raises(KeyError, match="not in memory"):
        memory.get([2])
    with pytest.raises(KeyError):
        memory.update([0], [1.0])


def test_trim_to_smaller_size_drops_oldest():
    memory = make_memory(capacity=10)
    append_rows(memory, 6)
    dropped = memory.trim(4)
    assert dropped.tolist() == [0, 1]
    assert memory.live_keys().tolist() == [2, 3, 4, 5]
    assert len(memory) == 4
    assert memory.trim().size == 0  # under capacity: nothing to drop


def test_index_and_search_return_only_live_keys():
    memory = make_memory(capacity=6)
    keys = append_rows(memory, 6)
    rng = np.random.default_rng(0)
    embeddings = rng.normal(size=(6, 8)).astype(np.float32)
    memory.set_embeddings(keys, embeddings)
    memory.index()
    found, sims = memory.search(embeddings, 3)
    assert found.shape == sims.shape == (6, 3)
    assert (found[:, 0] == keys).all()  # each row is its own nearest neighbour
    np.testing.assert_allclose(sims[:, 0], 1.0, atol=1e-5)
    assert (np.diff(sims, axis=1) <= 1e-6).all()  # best first
    # two more rows overwrite keys 0 and 1: the stale index must not return them
    append_rows(memory, 2, start=100.0)
    found, sims = memory.search(embeddings, 6)
    assert not np.isin(found, [0, 1]).any()
    assert memory.contains(found[found >= 0]).all()
    assert np.isneginf(sims[found < 0]).all()


def test_search_before_index_and_small_memory():
    memory = make_memory()
    keys, sims = memory.search(np.ones((2, 4)), 3)
    assert (keys == -1).all() and np.isneginf(sims).all()
    append_rows(memory, 2)
    memory.set_embeddings([0, 1], np.eye(2, 4))
    memory.index()
    keys, _ = memory.search(np.eye(2, 4), 5)
    assert sorted(keys[0][keys[0] >= 0].tolist()) == [0, 1]
    assert (keys[:, 2:] == -1).all()


def test_forget_reindexes():
    memory = make_memory()
    keys = append_rows(memory, 5)
    memory.set_embeddings(keys, np.eye(5, 5))
    memory.index()
    memory.forget([2])
    assert len(memory) == 4
    found, _ = memory.search(np.eye(5, 5)[2:3], 5)
    assert 2 not in found
    with pytest.raises(KeyError):
        memory.get([2])


def test_append_refuses_nan_and_writes_nothing():
    memory = make_memory()
    append_rows(memory, 2)
    with pytest.raises(ValueError, match="NaN or infinite"):
        memory.append(np.full((1, 3), np.nan), np.zeros((1, 3)), np.zeros((1, 2)), [0.0], [False])
    with pytest.raises(ValueError, match="reward"):
        memory.append(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)), [np.inf], [False])
    assert len(memory) == 2 and memory.next_key == 2


def test_state_dict_and_pickle_round_trip():
    memory = make_memory(capacity=5)
    keys = append_rows(memory, 7, done_every=3)
    live = memory.live_keys()
    memory.set_embeddings(live, np.random.default_rng(1).normal(size=(5, 4)))
    memory.index()
    memory.update(live, np.arange(5.0))
    for restored in (make_memory(capacity=5), pickle.loads(pickle.dumps(memory))):
        if len(restored) == 0:
            memory_from_bytes(restored, memory_to_bytes(memory))
        assert restored.live_keys().tolist() == live.tolist()
        for field, value in memory.get(live).items():
            np.testing.assert_array_equal(restored.get(live)[field], value)
        query = np.random.default_rng(2).normal(size=(3, 4))
        for a, b in zip(memory.search(query, 3), restored.search(query, 3)):
            np.testing.assert_array_equal(a, b)
        # appending continues with the next key and the same episode bookkeeping
        new = restored.append(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)), [0.0], [False])
        assert new[0] == keys[-1] + 1


def test_file_format_2_stores_each_value_once_and_derives_the_rest():
    """s_t+1 where it is not the next row's s_t; the embeddings where ``embed`` does not give them again; the
    index's vectors of rows no longer stored; the graph delta-coded. Decoded: the same memory, every byte."""
    memory = make_memory(capacity=8)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(12, 3)).astype(np.float32)
    for i in range(8):  # one episode, ended at row 3: its s_t+1 is not row 4's s_t
        memory.append(obs[i], obs[i + 1] if i != 3 else obs[i] + 1, np.zeros(2), [0.0], [i == 3])
    weights = rng.normal(size=(3, 4)).astype(np.float32)

    def embed(observations):
        return observations @ weights

    memory.set_embeddings(memory.live_keys(), embed(memory.get(memory.live_keys())["observation"]))
    memory.index()
    for i in range(8, 10):  # overwrite the two oldest rows: the index still holds them
        memory.append(obs[i], obs[i + 1], np.zeros(2), [0.0], [False])
    arrays = dict(encode_memory(memory, embed))
    assert arrays["next_observation_derived"].tolist() == [True, False, True, True, True, True, True, False]
    assert arrays["next_observations_high_bytes"].shape == (1, 3, 2)  # byte planes of the episode end and the last row
    assert "embeddings_high_bytes" not in arrays and "embeddings_crc32" in arrays and "faiss_index" not in arrays
    assert arrays["index_vectors_low_bytes"].shape == (3, 4, 2) and arrays["index_vector_from_row"].tolist() == [False] * 2 + [True] * 6
    restored = make_memory(capacity=8)
    restored.load_state_dict(*decode_memory(arrays, embed))
    before, after = memory.state_dict(), restored.state_dict()
    assert before.keys() == after.keys()
    for name in before:
        assert before[name].tobytes() == after[name].tobytes(), name  # the serialised index too: graph and vectors
    with pytest.raises(ValueError, match="left to the Sim-Encoder"):
        decode_memory(arrays)

    stored = dict(encode_memory(memory, lambda observations: embed(observations) + 1e-3))  # not the stored embeddings
    assert "embeddings_high_bytes" in stored and "embeddings_crc32" not in stored
    restored.load_state_dict(*decode_memory(stored))
    np.testing.assert_array_equal(restored.get(memory.live_keys())["embedding"], memory.get(memory.live_keys())["embedding"])

    with pytest.warns(UserWarning, match="the embeddings the Sim-Encoder computes here differ from those saved"):
        state, _ = decode_memory(arrays, lambda observations: embed(observations) + 1e-3)
    assert state["observations"].tobytes() == before["observations"].tobytes()  # the rows themselves are as saved


@pytest.mark.parametrize("n_rows", [0, 1, 300, 3_000])
def test_the_graph_codec_is_exact(n_rows):
    """Neighbour lists delta-coded and back, the same ids in the same order (-1 padding included)."""
    x = np.random.default_rng(n_rows).normal(size=(n_rows, 8)).astype(np.float32)
    index = HNSWIndex(8, 16, 10, 16)
    if n_rows:
        index.add(x / np.linalg.norm(x, axis=1, keepdims=True))
    graph = index.graph()
    planes = encode_neighbors(graph["neighbors"], graph["offsets"])
    assert np.array_equal(decode_neighbors(planes, graph["offsets"]), graph["neighbors"])
    again = HNSWIndex.from_graph(index.vectors(), graph, 10)
    assert again.serialize().tobytes() == index.serialize().tobytes()


def test_few_queries_search_on_one_thread_with_the_same_neighbours(monkeypatch):
    """Acting's searches (fewer than SERIAL_SEARCH_BELOW queries) run on one OpenMP thread, then the setting is back."""
    import faiss
    from sb3_anq.memory import index as index_module

    x = np.random.default_rng(0).normal(size=(2_000, 8)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    index = HNSWIndex(8, 16, 10, 16)
    index.add(x)
    single = [index.search(x[:n].copy(), 10) for n in (1, 100)]
    threads_seen = []
    search_c = index._search_c
    monkeypatch.setattr(index, "_search_c", lambda *args: (threads_seen.append(faiss.omp_get_max_threads()), search_c(*args)))
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(2)
    try:
        several = [index.search(x[:n].copy(), 10) for n in (1, 100)]
        assert threads_seen == [1, 2] and faiss.omp_get_max_threads() == 2  # 100 queries: the threads set
    finally:
        faiss.omp_set_num_threads(before)
    assert index_module.SERIAL_SEARCH_BELOW <= 100
    for (sims, ids), (sims2, ids2) in zip(single, several):
        assert np.array_equal(ids, ids2) and np.array_equal(sims, sims2)


def test_sb3_add_and_sample_api():
    import torch as th

    memory = make_memory(capacity=10, n_envs=2)
    memory.add(np.ones((2, 3)), np.ones((2, 3)), np.zeros((2, 2)), np.array([1.0, 2.0]), np.array([True, True]),
               [{"TimeLimit.truncated": True}, {}])
    rows = memory.get([0, 1])
    assert rows["truncated"].tolist() == [True, False]
    assert rows["terminated"].tolist() == [False, True]
    batch = memory.sample(4)
    assert isinstance(batch.observations, th.Tensor) and batch.observations.shape == (4, 3)


def test_constructor_rejects_bad_arguments():
    with pytest.raises(ValueError, match="buffer_size"):
        ANQMemory(0, OBS, ACT)
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        ANQMemory(10, OBS, ACT, optimize_memory_usage=True)
    with pytest.raises(ValueError, match="hnsw_m"):
        ANQMemory(10, OBS, ACT, hnsw_m=0)


def test_successor_positions_follow_episodes():
    memory = make_memory(capacity=20, n_envs=2)
    for step in range(3):  # env 0 ends an episode at step 1
        memory.append(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 2)), [0, 0], [step == 1, False], [False, False])
    keys = memory.live_keys()
    # rows: 0 (env0 ep a), 1 (env1), 2 (env0 ep a, terminal), 3 (env1), 4 (env0 new ep), 5 (env1)
    assert memory.successor_positions(keys).tolist() == [2, 3, -1, 5, -1, -1]
    assert memory.successor_positions(keys[1:]).tolist() == [2, -1, 4, -1, -1]


def test_search_finds_k_live_neighbours_even_when_k_exceeds_ef_search():
    memory = make_memory(capacity=3_000, ef_search=4)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3_000, 3))
    keys = np.concatenate([memory.append(obs[i], obs[i], np.zeros(2), [0.0], [False]) for i in range(3_000)])
    embeddings = rng.normal(size=(3_000, 8)).astype(np.float32)
    memory.set_embeddings(keys, embeddings)
    memory.index()
    for k in (4, 10, 64):
        found, sims = memory.search(rng.normal(size=(500, 8)), k)
        assert (found >= 0).all() and np.isfinite(sims).all(), k  # exactly k live neighbours, every query
        assert all(len(set(row)) == k for row in found)
        entries = keys[rng.integers(0, 3_000, 200)]
        found = memory.search(embeddings[entries - keys[0]], k, entry_keys=entries)[0]
        assert (found >= 0).all(), k
    assert memory.hnsw_index.faiss_index.hnsw.efSearch == 4  # restored after the wider searches
