"""Property-based tests of the memory: random sequences of its operations against a plain-Python model.

The model is an ordered dict of the live rows; after every operation the memory must agree with it:
size within capacity, every live key resolves to its row, every other key raises ``KeyError``,
the oldest rows go first (at capacity and in ``trim``), ``search`` returns only live, indexed keys,
and the persistence round trips (``state_dict``, ``memory_to_bytes``, pickle) preserve everything.
"""

import pickle

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from sb3_anq.memory import ANQMemory
from sb3_anq.memory.npz import memory_from_bytes, memory_to_bytes

OBS = spaces.Box(-np.inf, np.inf, (2,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (1,), np.float32)
EMBEDDING_DIM = 3

values = st.floats(-100, 100, allow_nan=False, width=32)
unit_floats = st.floats(0.125, 1.0, width=32)  # positive: every pair of embeddings is similar


class MemoryMachine(RuleBasedStateMachine):
    @initialize(capacity=st.integers(1, 6), n_envs=st.integers(1, 3))
    def create(self, capacity, n_envs):
        self.memory = ANQMemory(capacity, OBS, ACT, n_envs=n_envs, hnsw_m=4, ef_search=8)
        self.capacity, self.n_envs = capacity, n_envs
        self.rows: dict[int, dict] = {}  # key -> the row's values, oldest first
        self.embedded: set[int] = set()  # live keys that have an embedding
        self.indexed: set[int] = set()  # keys the last index() put in the index
        self.next_key = 0

    # ------------------------------------------------------------------ operations
    @rule(data=st.data())
    def append(self, data):
        n = data.draw(st.integers(1, self.n_envs), label="rows")
        obs = np.array(data.draw(st.lists(values, min_size=2 * n, max_size=2 * n)), np.float32).reshape(n, 2)
        rewards = np.array(data.draw(st.lists(values, min_size=n, max_size=n)), np.float32)
        done = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
        envs = np.array(data.draw(st.permutations(range(self.n_envs)))[:n])
        if n > self.capacity:
            with pytest.raises(ValueError, match="capacity"):
                self.memory.append(obs, obs + 1, np.zeros((n, 1)), rewards, done, env_indices=envs)
            return  # nothing written: the invariants check it
        keys = self.memory.append(obs, obs + 1, np.zeros((n, 1)), rewards, done, env_indices=envs)
        assert keys.tolist() == list(range(self.next_key, self.next_key + n))
        for i, key in enumerate(keys.tolist()):
            self.rows[key] = dict(observation=obs[i], reward=rewards[i], q=rewards[i], env_index=envs[i])
        self.next_key += n
        # At capacity the rows overwritten are the oldest: their keys fall out of the ring.
        for key in [k for k in self.rows if k < self.next_key - self.capacity]:
            self._drop(key)

    @rule(data=st.data())
    def trim(self, data):
        max_rows = data.draw(st.integers(0, self.capacity + 1), label="max_rows")
        dropped = self.memory.trim(max_rows)
        expected = list(self.rows)[: max(0, len(self.rows) - max_rows)]  # the oldest go first
        assert dropped.tolist() == expected
        for key in expected:
            self._drop(key)

    @precondition(lambda self: self.rows)
    @rule(data=st.data())
    def forget(self, data):
        keys = data.draw(st.lists(st.sampled_from(list(self.rows)), min_size=1, max_size=3), label="keys")
        self.memory.forget(keys)
        for key in set(keys):
            self._drop(key)  # the index keeps its graph: searches leave the row out

    @precondition(lambda self: self.rows)
    @rule(data=st.data())
    def update(self, data):
        keys = data.draw(st.lists(st.sampled_from(list(self.rows)), min_size=1, max_size=4, unique=True), label="keys")
        q = np.array(data.draw(st.lists(values, min_size=len(keys), max_size=len(keys))), np.float32)
        self.memory.update(keys, q)
        for key, value in zip(keys, q):
            self.rows[key]["q"] = value

    @precondition(lambda self: self.rows)
    @rule(data=st.data(), seed=st.integers(0, 2**16))
    def set_embeddings(self, data, seed):
        keys = data.draw(st.lists(st.sampled_from(list(self.rows)), min_size=1, max_size=4, unique=True), label="keys")
        self._embed(keys, seed)

    @rule()
    def index(self):
        self.memory.index()
        self.indexed = set(self.embedded)
        assert self.memory.is_indexed == bool(self.indexed)

    @rule(seed=st.integers(0, 2**16))
    def learning_phase(self, seed):
        """What ANQ.train does to the memory: embed every live row, then INDEX."""
        self._embed(list(self.rows), seed)
        self.index()

    def _embed(self, keys, seed):
        if keys:
            vectors = np.random.default_rng(seed).uniform(0.125, 1.0, (len(keys), EMBEDDING_DIM)).astype(np.float32)
            self.memory.set_embeddings(keys, vectors)
            self.embedded.update(keys)

    @rule(data=st.data())
    def search(self, data):
        k = data.draw(st.integers(1, self.capacity + 2), label="k")
        queries = np.array(data.draw(st.lists(st.lists(unit_floats, min_size=EMBEDDING_DIM,
                                                       max_size=EMBEDDING_DIM), min_size=1, max_size=3)), np.float32)
        keys, sims = self.memory.search(queries, k)
        assert keys.shape == sims.shape == (len(queries), k)
        for row_keys, row_sims in zip(keys, sims):
            found = row_keys[row_keys >= 0].tolist()
            assert set(found) <= set(self.rows) & self.indexed, (found, set(self.rows), self.indexed)
            assert len(set(found)) == len(found)
            assert np.all(np.isneginf(row_sims[row_keys < 0]))
            assert np.all(np.diff(row_sims[row_keys >= 0]) <= 1e-6)  # best first
            assert np.all(np.isfinite(row_sims[row_keys >= 0]))

    @rule(how=st.sampled_from(["state_dict", "bytes", "pickle"]))
    def round_trip(self, how):
        """Carry on with a restored memory: later operations must work on it as on the original."""
        self.memory = self._restored(self.memory, how)

    def _restored(self, before, how):
        if how == "pickle":
            after = pickle.loads(pickle.dumps(before))
        else:
            after = ANQMemory(self.capacity, OBS, ACT, n_envs=self.n_envs)
            if how == "state_dict":
                after.load_state_dict(before.state_dict())
            else:
                memory_from_bytes(after, memory_to_bytes(before))
        live = before.live_keys()
        np.testing.assert_array_equal(after.live_keys(), live)
        assert (after.next_key, len(after), after.is_indexed) == (before.next_key, len(before), before.is_indexed)
        rows_after = after.get(live)
        for name, column in before.get(live).items():
            assert np.array_equal(rows_after[name], column), name
        queries = np.random.default_rng(len(live)).uniform(0.1, 1.0, (4, EMBEDDING_DIM)).astype(np.float32)
        # A known limit of the saved state: an indexed row that was trimmed or forgotten and whose slot was
        # then overwritten, before the next index(), is left out of the original's searches but only masked
        # in the restored memory's (its slot reads as overwritten). Searches then agree on live rows only.
        kept = before._index.kept
        dropped_then_overwritten = how != "pickle" and kept is not None and bool(
            ((~kept) & (before.index_keys < before.oldest_slot_key)).any())
        for k in (1, self.capacity + 1):
            got, expected = after.search(queries, k)[0], before.search(queries, k)[0]
            if dropped_then_overwritten:
                assert np.isin(got[got >= 0], live).all(), (k, got)
            else:
                assert np.array_equal(got, expected), (k, got, expected)
                assert np.array_equal(after.search(queries, k)[1], before.search(queries, k)[1])
        return after

    def _drop(self, key):
        del self.rows[key]
        self.embedded.discard(key)

    # ------------------------------------------------------------------ invariants
    @invariant()
    def agrees_with_the_model(self):
        memory = self.memory
        assert len(memory) == len(self.rows) <= self.capacity
        assert int(memory.alive.sum()) == len(memory)
        assert memory.next_key == self.next_key
        live = list(self.rows)
        assert memory.live_keys().tolist() == live  # oldest first
        if live:
            rows = memory.get(live)
            expected = {name: np.array([self.rows[key][name] for key in live]) for name in self.rows[live[0]]}
            assert np.array_equal(rows["observation"], expected["observation"])
            assert np.array_equal(rows["next_observation"], expected["observation"] + 1)
            for name in ("reward", "q", "env_index"):
                assert np.array_equal(rows[name], expected[name]), name
            assert memory.has_embedding[np.array(live) % self.capacity].tolist() == [k in self.embedded for k in live]

    @invariant()
    def restores_exactly(self):
        self._restored(self.memory, "state_dict")  # memory_to_bytes, what ANQ.save writes, wraps it: see round_trip

    @invariant()
    def dead_keys_raise(self):
        dead = [k for k in range(self.next_key + 2) if k not in self.rows]
        assert not self.memory.contains(np.array(dead, dtype=np.int64)).any()
        for key in dead[-3:]:  # trimmed, forgotten, overwritten or never appended
            with pytest.raises(KeyError):
                self.memory.get([key])
            with pytest.raises(KeyError):
                self.memory.update([key], [0.0])


MemoryMachine.TestCase.settings = settings(
    max_examples=100, stateful_step_count=25, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
test_memory_operations = MemoryMachine.TestCase
