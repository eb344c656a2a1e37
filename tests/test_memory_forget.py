"""FORGET without an index rebuild: forgotten rows never come back from a search, the next-best row decides,
and the per-step path with nothing forgotten is FAISS's plain search."""

import copy
import pickle

import numpy as np
import pytest
from conftest import SMALL
from gymnasium import spaces

from sb3_anq import ANQ
from sb3_anq.memory import ANQMemory

OBS = spaces.Box(-np.inf, np.inf, (2,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (1,), np.float32)


def indexed_memory(n=3_000, dim=8, seed=0, **kwargs):
    rng = np.random.default_rng(seed)
    memory = ANQMemory(n, OBS, ACT, n_envs=n, **kwargs)
    memory.append(rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), rng.uniform(-1, 1, (n, 1)), rng.normal(size=n),
                  np.zeros(n, dtype=bool), env_indices=np.arange(n))
    embeddings = rng.normal(size=(n, dim)).astype(np.float32)
    embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)
    memory.set_embeddings(memory.live_keys(), embeddings.copy())
    memory.index()
    memory.update(memory.live_keys(), rng.normal(size=n))
    return memory, embeddings


def test_forgotten_rows_never_come_back_and_the_graph_is_kept():
    memory, embeddings = indexed_memory()
    graph = memory.hnsw_index
    queries = embeddings[:200]  # each query's nearest row is the row itself: forget exactly those
    nearest = memory.search(queries, 1, normalized=True)[0][:, 0]
    np.testing.assert_array_equal(nearest, np.arange(200))
    before = memory.search(queries, 10, normalized=True)[0]
    memory.forget(nearest)
    assert memory.hnsw_index is graph and graph.ntotal == 3_000  # no rebuild
    for k in (1, 10, 40):  # 40 > ef_search: FAISS's efSearch follows k through the search parameters
        found, sims = memory.search(queries, k, normalized=True)
        assert not np.isin(found, nearest).any()
        assert (found >= 0).all() and np.isfinite(sims).all()  # still k live rows, as a rebuilt index gives
        assert memory.contains(found).all()
    # the same neighbours less the forgotten ones (the graph is walked as before, the rows left out of the results)
    found = memory.search(queries, 10, normalized=True)[0]
    assert np.mean([set(b) - set(nearest.tolist()) <= set(f) for b, f in zip(before.tolist(), found.tolist())]) > 0.95
    # searches that start from given rows (the learning phase's) leave them out too
    entries = np.arange(200, 400)
    assert not np.isin(memory.search(queries, 10, normalized=True, entry_keys=entries)[0], nearest).any()
    # copies (the viewer's deepcopy, SB3's pickled replay buffer) keep what was forgotten
    for restored in (copy.deepcopy(memory), pickle.loads(pickle.dumps(memory))):
        for a, b in zip(memory.search(queries, 10, normalized=True), restored.search(queries, 10, normalized=True)):
            np.testing.assert_array_equal(a, b)
    memory.index()  # the next learning phase rebuilds the graph without them
    assert memory.hnsw_index is not graph and memory.hnsw_index.ntotal == 2_800


def test_nothing_forgotten_is_the_plain_search():
    memory, embeddings = indexed_memory()
    queries = embeddings[:50]
    sims, ids = memory.hnsw_index.search(np.ascontiguousarray(queries), 10)
    keys, found_sims = memory.search(queries, 10, normalized=True)
    np.testing.assert_array_equal(keys, memory.index_keys[ids])
    np.testing.assert_array_equal(found_sims, sims)
    memory.forget([2_999])
    memory.index()
    assert memory._index.kept is None  # rebuilt: the plain search again


def test_a_forget_after_rows_were_overwritten_keeps_both_out():
    memory, embeddings = indexed_memory(n=1_000)
    memory.forget(np.arange(500, 520))
    for _ in range(30):  # overwrite the 30 oldest rows; the index still holds them
        memory.append(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)), [0.0], [False], env_indices=[0])
    found = memory.search(embeddings[:600], 10, normalized=True)[0]
    valid = found >= 0
    assert not np.isin(found, np.arange(500, 520)).any()
    assert (found[valid] >= memory.oldest_slot_key).all() and memory.contains(found[valid]).all()


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    model = ANQ("MlpPolicy", "InvertedPendulum-v4", seed=0, **SMALL)
    model.learn(1_500)
    path = tmp_path_factory.mktemp("agent") / "anq.zip"
    model.save(path)
    return path


def test_after_forget_the_next_best_neighbour_decides(agent, tmp_path):
    model = ANQ.load(agent)
    rng = np.random.default_rng(0)
    stored = model.memory.get(model.memory.live_keys())["observation"]
    observations = (stored[rng.integers(0, len(stored), 40)] + rng.normal(scale=0.05, size=(40, stored.shape[1]))).astype(np.float32)
    kept_out = 0
    for observation in observations:
        before = model.explain(observation)
        chosen = before.chosen.key
        others = {row.key: row.q for row in before.evidence if row.key != chosen}
        shadow = copy.deepcopy(model)
        shadow.forget([chosen])
        after = shadow.explain(observation)
        keys = [row.key for row in after.evidence]
        assert chosen not in keys and len(keys) == len(before.evidence)
        np.testing.assert_array_equal(after.action, shadow.predict(observation, deterministic=True)[0])
        assert after.chosen.q == max(row.q for row in after.evidence)  # eq. (9) over what is left
        if set(others) <= set(keys):  # the other rows still found: the best of them, or a better newcomer, decides
            best_other = max(others, key=others.get)
            assert after.chosen.key == best_other or after.chosen.q >= others[best_other]
            kept_out += 1
    assert kept_out >= 0.9 * len(observations)
    # saved and loaded after a forget: the same choices
    model.forget([model.explain(observations[0]).chosen.key])
    model.save(tmp_path / "forgot.zip")
    loaded = ANQ.load(tmp_path / "forgot.zip")
    np.testing.assert_array_equal(loaded.predict(observations, deterministic=True)[0], model.predict(observations, deterministic=True)[0])


def test_a_shadow_forgets_without_touching_the_memory():
    """``shadow()`` (the viewer's "what if forgotten"): forget on it answers as forget on a full copy."""
    memory, embeddings = indexed_memory()
    before = memory.search(embeddings[:50], 10, normalized=True)
    forgotten = before[0][:, 0]
    twin, full = memory.shadow(), copy.deepcopy(memory)
    twin.forget(np.unique(forgotten))
    full.forget(np.unique(forgotten))
    np.testing.assert_array_equal(twin.search(embeddings[:50], 10, normalized=True)[0],
                                  full.search(embeddings[:50], 10, normalized=True)[0])
    assert not np.isin(forgotten, twin.search(embeddings[:50], 10, normalized=True)[0]).any()
    after = memory.search(embeddings[:50], 10, normalized=True)
    np.testing.assert_array_equal(after[0], before[0])
    assert len(memory) == len(full) + len(np.unique(forgotten))
