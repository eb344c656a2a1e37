"""The explainable memory module of ANQ (paper section 3.2, Table 1).

A key-value database of transitions ``{k, e_t, s_t, a_t, r_t, s_t+1, q_t}`` with the paper's six
operations: ``append``, ``trim``, ``get``, ``update``, ``search`` and ``index``, ``forget`` (drop
chosen rows), and the few named reads the policy and the learning phase need (``q_of``,
``action_of``, ``sample_keys``, ``successor_positions``, ``best_episodes``). Storage is a set of
preallocated numpy columns used as a ring buffer; the keys are a global row counter, so the key of
a row never changes while the row is kept. Which slot holds a key is this module's business alone
(and ``persistence``'s, the part of the class that checks incoming rows and saves and restores them):
callers speak in keys. The episode chains are ``episodes``', the search index ``index``'s.

It knows nothing of torch or of the training loop: embeddings come in as arrays, the q values are
computed elsewhere (``sb3_anq.common.q_iteration``) and written back with ``update``. SB3's
replay-buffer API is an adapter on top (``sb3_anq.memory.buffer.ANQMemory``).
"""

from __future__ import annotations

import copy
from typing import Any

import faiss
import numpy as np

from sb3_anq.memory.episodes import EpisodeChains, best_episodes, next_state_rows
from sb3_anq.memory.index import HNSWIndex, RowIndex, check_hnsw_settings
from sb3_anq.memory.persistence import MemoryState

#: Columns returned by :meth:`KeyValueMemory.get` (besides ``key``).
ROW_FIELDS = (
    "observation",
    "next_observation",
    "action",
    "reward",
    "terminated",
    "truncated",
    "q",
    "episode_id",
    "episode_step",
    "env_index",
    "timestep",
)

#: Field name of ``get`` -> attribute holding that column.
_COLUMNS = {
    "observation": "observations",
    "next_observation": "next_observations",
    "action": "actions",
    "reward": "rewards",
    "terminated": "terminated",
    "truncated": "truncated",
    "q": "q_values",
    "episode_id": "episode_ids",
    "episode_step": "episode_steps",
    "env_index": "env_indices",
    "timestep": "timesteps",
    "sim_state": "sim_states",
    "embedding": "embeddings",
}


class KeyValueMemory(MemoryState):
    """
    Key-value memory of ANQ, searched through an HNSW index over L2-normalised embeddings
    (cosine similarity = inner product).

    :param capacity: M, in rows (transitions, all envs together); the oldest rows are dropped
        first. Paper: 500,000.
    :param obs_shape: shape of one observation
    :param action_dim: width of one action (stored scaled to [-1, 1], as SB3 does)
    :param n_envs: number of parallel envs; rows of one ``append`` call are one per env
    :param hnsw_m: HNSW graph degree M (paper: 16)
    :param ef_search: HNSW ``efSearch``, candidates kept during a search (paper "ef": 10)
    :param ef_construction: HNSW ``efConstruction`` used when the index is built (FAISS's default
        is 40; 16 builds about twice as fast at the same recall on learned embeddings)
    :param sim_state_dim: width of an optional per-row simulator state (e.g. MuJoCo qpos, qvel, kept
        as float32: enough to render the state), 0 to keep none
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        action_dim: int,
        n_envs: int = 1,
        hnsw_m: int = 16,
        ef_search: int = 10,
        ef_construction: int = 16,
        sim_state_dim: int = 0,
    ):
        if int(capacity) < 1:
            raise ValueError(f"buffer_size must be at least 1, got {capacity}.")
        check_hnsw_settings(hnsw_m, ef_search, ef_construction)
        self.capacity = int(capacity)
        self.obs_shape = tuple(obs_shape)
        self.action_dim = int(action_dim)
        self.n_envs = int(n_envs)
        self.hnsw_m = int(hnsw_m)
        self.ef_search = int(ef_search)
        self.ef_construction = int(ef_construction)
        self.sim_state_dim = int(sim_state_dim)
        self.reset()

    # ------------------------------------------------------------------ storage
    def reset(self) -> None:
        """Drop every row and the index."""
        cap, obs_shape, act_dim = self.capacity, self.obs_shape, self.action_dim
        self.keys = np.full(cap, -1, dtype=np.int64)
        self.alive = np.zeros(cap, dtype=bool)
        self.observations = np.zeros((cap, *obs_shape), dtype=np.float32)
        self.next_observations = np.zeros((cap, *obs_shape), dtype=np.float32)
        self.actions = np.zeros((cap, act_dim), dtype=np.float32)
        self.rewards = np.zeros(cap, dtype=np.float32)
        self.terminated = np.zeros(cap, dtype=bool)
        self.truncated = np.zeros(cap, dtype=bool)
        self.q_values = np.zeros(cap, dtype=np.float32)
        self.episode_ids = np.zeros(cap, dtype=np.int64)
        self.episode_steps = np.zeros(cap, dtype=np.int64)
        self.env_indices = np.zeros(cap, dtype=np.int32)
        self.timesteps = np.zeros(cap, dtype=np.int64)
        self.has_embedding = np.zeros(cap, dtype=bool)
        self.embeddings: np.ndarray | None = None  # allocated when first set: its width is the encoder's
        self.sim_states = np.zeros((cap, self.sim_state_dim), dtype=np.float32) if self.sim_state_dim else None
        self.next_key = 0
        self.n_live = 0
        # Provenance of the episode each env is in.
        self._env_episode_ids = np.arange(self.n_envs, dtype=np.int64)
        self._env_episode_steps = np.zeros(self.n_envs, dtype=np.int64)
        self._next_episode_id = self.n_envs
        self._added_timesteps = 0
        self._index = RowIndex()

    def __len__(self) -> int:
        return self.n_live

    def size(self) -> int:
        return self.n_live

    @property
    def hnsw_index(self) -> HNSWIndex | None:
        """The search index built by the last ``index()`` (over the rows ``index_keys``), or None."""
        return self._index.hnsw

    @property
    def index_keys(self) -> np.ndarray:
        """The key of each id of ``hnsw_index`` (sorted): the rows indexed by the last ``index()``."""
        return self._index.keys

    @property
    def is_indexed(self) -> bool:
        """Whether ``search`` has an index to search (``index()`` was called on a non-empty memory)."""
        return self._index.searchable

    @property
    def oldest_slot_key(self) -> int:
        """Smallest key that can still be live (rows before it were overwritten)."""
        return max(0, self.next_key - self.capacity)

    def live_keys(self) -> np.ndarray:
        """Keys of all live rows, oldest first."""
        keys = np.arange(self.oldest_slot_key, self.next_key, dtype=np.int64)
        return keys[self.alive[keys % self.capacity]]

    def contains(self, keys: np.ndarray) -> np.ndarray:
        """Boolean mask: which of ``keys`` are live rows."""
        keys = np.asarray(keys, dtype=np.int64)
        inside = (keys >= self.oldest_slot_key) & (keys < self.next_key)
        result = np.zeros(keys.shape, dtype=bool)
        result[inside] = self.alive[keys[inside] % self.capacity]
        return result

    def _slots(self, keys: Any) -> np.ndarray:
        keys = np.asarray(keys, dtype=np.int64)
        live = self.contains(keys)
        if not live.all():
            missing = np.unique(keys[~live])
            shown = ", ".join(str(k) for k in missing[:10]) + (" ..." if len(missing) > 10 else "")
            raise KeyError(
                f"{len(missing)} key(s) are not in memory (trimmed, forgotten or never appended): {shown}. "
                f"Live keys lie in [{self.oldest_slot_key}, {self.next_key})."
            )
        return keys % self.capacity

    # ------------------------------------------------------------------ reads for the policy and the learning phase
    def q_of(self, keys: np.ndarray) -> np.ndarray:
        """q of rows that ``search`` just returned (live by construction: not checked, the per-step path)."""
        return self.q_values[keys % self.capacity]

    def action_of(self, keys: np.ndarray) -> np.ndarray:
        """Stored (scaled) actions of rows that ``search`` just returned (not checked, like ``q_of``)."""
        return self.actions[keys % self.capacity]

    def sample_keys(self, batch_size: int, rng: np.random.Generator | None = None, among: np.ndarray | None = None) -> np.ndarray:
        """
        Keys of ``batch_size`` live rows drawn uniformly with replacement, from ``rng`` (without:
        numpy's global RNG, as SB3). ``among``: the live keys, when the caller has them already
        (a learning phase draws many minibatches from one memory).
        """
        if self.n_live == 0:
            raise ValueError("cannot sample from an empty memory.")
        keys = self.live_keys() if among is None else among
        draw = np.random.randint(0, len(keys), size=batch_size) if rng is None else rng.integers(0, len(keys), size=batch_size)
        return keys[draw]

    def episode_chains(self, keys: np.ndarray) -> EpisodeChains:
        """The episode chains of the rows ``keys`` (live): positions in ``keys``."""
        slots = np.asarray(keys, dtype=np.int64) % self.capacity
        return EpisodeChains(self.episode_ids[slots], self.episode_steps[slots])

    def successor_positions(self, keys: np.ndarray) -> np.ndarray:
        """
        For each of ``keys`` (live, sorted), the position in ``keys`` of the row that follows it in
        its episode (same episode, next step), or -1 (episode end, or the next row not stored).
        """
        return self.episode_chains(keys).successors

    def next_state_positions(self, keys: np.ndarray, successors: np.ndarray | None = None) -> np.ndarray:
        """
        For each of ``keys`` (live, sorted), the position in ``keys`` of the row whose s_t is this
        row's s_t+1 (the next row of its episode, checked equal bit for bit, not assumed), or -1:
        the learning phase reuses that row's embedding and starts the search of s_t+1 from its graph
        node. ``successors``: ``successor_positions(keys)``, when the caller has it already.
        """
        if successors is None:
            successors = self.successor_positions(keys)
        slots = np.asarray(keys, dtype=np.int64) % self.capacity
        return next_state_rows(successors, self.observations, self.next_observations, slots)

    def best_episodes(self, keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """
        The ``n`` finished episodes among the rows ``keys`` (live) with the highest return (the sum
        of their stored rewards): ``(positions in keys of their rows, each row's episode return)``.
        """
        slots = np.asarray(keys, dtype=np.int64) % self.capacity
        return best_episodes(self.episode_ids[slots], self.rewards[slots], self.terminated[slots] | self.truncated[slots], n)

    def steps_into_episode(self) -> np.ndarray:
        """For each env, how many steps of its current episode are stored (0: the episode starts now)."""
        return self._env_episode_steps.copy()

    def current_episodes(self) -> np.ndarray:
        """For each env, the id of its current episode (the ``episode_id`` its next rows get)."""
        return self._env_episode_ids.copy()

    def episode_return(self, episode_id: int) -> float:
        """The sum of the stored rewards of the live rows of episode ``episode_id``."""
        return float(self.rewards[self.alive & (self.episode_ids == int(episode_id))].sum(dtype=np.float64))

    # ------------------------------------------------------------------ the six operations, and forget
    def append(
        self,
        observations: np.ndarray,
        next_observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray | None = None,
        env_indices: np.ndarray | None = None,
        timesteps: np.ndarray | None = None,
        q_values: np.ndarray | None = None,
        sim_states: np.ndarray | None = None,
    ) -> np.ndarray:
        """
        APPEND a batch of rows (batch-first). At capacity the oldest rows are dropped to make room,
        so the memory never holds more than ``buffer_size`` rows. Nothing is written if any value is
        NaN or infinite.

        :param actions: actions scaled to [-1, 1]
        :param env_indices: which env each row came from (default: row i from env ``i % n_envs``)
        :param timesteps: global env step at which each row was collected
        :param q_values: initial q (default: the reward; ``train`` overwrites it)
        :return: the keys of the new rows
        """
        obs = np.asarray(observations, dtype=np.float32).reshape((-1, *self.obs_shape))
        n = len(obs)
        next_obs = np.asarray(next_observations, dtype=np.float32).reshape((n, *self.obs_shape))
        acts = np.asarray(actions, dtype=np.float32).reshape((n, self.action_dim))
        rews = np.asarray(rewards, dtype=np.float32).reshape(n)
        term = np.asarray(terminated, dtype=bool).reshape(n)
        trunc = np.zeros(n, dtype=bool) if truncated is None else np.asarray(truncated, dtype=bool).reshape(n)
        envs = (np.arange(n) % self.n_envs) if env_indices is None else np.asarray(env_indices, dtype=np.int64).reshape(n)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        self._check_rows(obs, next_obs, acts, rews, envs)
        steps = self._added_timesteps + np.arange(1, n + 1) if timesteps is None else np.asarray(timesteps, dtype=np.int64).reshape(n)
        sims: Any = 0.0 if sim_states is None or self.sim_states is None else np.asarray(sim_states, dtype=np.float32).reshape(n, self.sim_state_dim)
        q = rews if q_values is None else np.asarray(q_values, dtype=np.float32).reshape(n)
        keys = np.arange(self.next_key, self.next_key + n, dtype=np.int64)
        start = self.next_key % self.capacity
        # Where the rows go, and which of the batch: one row (an env step of one env, the usual case)
        # in scalar writes, several times cheaper than through a slice; else a slice where the rows
        # do not wrap around the ring (almost always), cheaper than fancy indexing.
        if n == 1:
            where: int | slice | np.ndarray = start
            at: int | slice = 0
        else:
            where, at = slice(start, start + n) if start + n <= self.capacity else keys % self.capacity, slice(None)
        # Rows overwritten here are the oldest ones: this is TRIM at capacity.
        if self.next_key + n > self.capacity:  # not `self.full`: a batch that fills the ring also wraps
            overwritten = self.alive[where]
            self.n_live -= int(overwritten) if n == 1 else int(np.count_nonzero(overwritten))
        env = envs[at]
        self.keys[where] = keys[at]
        self.alive[where] = True
        self.observations[where] = obs[at]
        self.next_observations[where] = next_obs[at]
        self.actions[where] = acts[at]
        self.rewards[where] = rews[at]
        self.terminated[where] = term[at]
        self.truncated[where] = trunc[at] > term[at]  # truncated and not terminated
        self.q_values[where] = q[at]
        self.episode_ids[where] = self._env_episode_ids[env]
        self.episode_steps[where] = self._env_episode_steps[env]
        self.env_indices[where] = env
        self.timesteps[where] = steps[at]
        self.has_embedding[where] = False
        if self.embeddings is not None:  # none until the next learning phase (not the overwritten row's)
            self.embeddings[where] = 0.0
        if self.sim_states is not None:
            self.sim_states[where] = sims if sim_states is None else sims[at]
        self._env_episode_steps[env] += 1
        if (term[0] or trunc[0]) if n == 1 else (term | trunc).any():  # one row: element reads, cheaper than any()
            self._start_episodes(envs[term | trunc])
        self._added_timesteps = int(steps[0]) if n == 1 else int(steps.max())
        self.next_key += n
        self.n_live += n
        return keys

    def _start_episodes(self, envs: np.ndarray) -> None:
        """Episode bookkeeping: the episodes of ``envs`` ended, each env gets a fresh episode id."""
        self._env_episode_ids[envs] = self._next_episode_id + np.arange(len(envs))
        self._next_episode_id += len(envs)
        self._env_episode_steps[envs] = 0

    def trim(self, max_rows: int | None = None) -> np.ndarray:
        """
        TRIM: keep only the most recent ``max_rows`` live rows (default ``buffer_size``).

        :return: the keys that were dropped
        """
        max_rows = self.capacity if max_rows is None else int(max_rows)
        if max_rows < 0:
            raise ValueError(f"max_rows must be >= 0, got {max_rows}.")
        excess = self.n_live - max_rows
        if excess <= 0:
            return np.zeros(0, dtype=np.int64)
        dropped = self.live_keys()[:excess]
        self._drop(dropped)
        return dropped

    def forget(self, keys: Any) -> np.ndarray:
        """
        Drop the rows ``keys`` (all must be live), or, given a boolean mask over ``live_keys()``, the
        rows it marks. Returns the keys dropped. The index keeps its graph: searches leave the rows
        out from now on (as a rebuilt index would not hold them) until the next ``index()`` rebuilds it.
        """
        keys = np.asarray(keys)
        if keys.dtype == bool:
            live = self.live_keys()
            if keys.shape != live.shape:
                raise ValueError(f"a mask for forget must have one entry per live row ({live.shape}), got {keys.shape}.")
            keys = live[keys]
        elif keys.size and not np.issubdtype(keys.dtype, np.integer):
            raise ValueError(f"forget takes integer keys or a boolean mask, got dtype {keys.dtype}.")
        keys = np.unique(keys.astype(np.int64).reshape(-1))
        if len(keys):
            self._slots(keys)  # all live, or a KeyError naming those that are not
            self._drop(keys)
        return keys

    def shadow(self) -> KeyValueMemory:
        """
        A copy that shares the stored rows and the index's graph but has liveness of its own: ``forget``
        on it leaves this memory as it is, for the price of copying one flag per row (the viewer's
        "what if forgotten", at every step of a large memory). Append, trim or index only the original.
        """
        twin = copy.copy(self)
        twin.alive = self.alive.copy()
        twin._index = copy.copy(self._index)
        twin._index.kept = None if self._index.kept is None else self._index.kept.copy()
        twin._index._selector = None
        return twin

    def _drop(self, keys: np.ndarray) -> None:
        """Rows ``keys`` (live, sorted, unique) leave the memory and every later search."""
        self.alive[keys % self.capacity] = False
        self.n_live -= len(keys)
        self._index.drop(keys)

    def get(self, keys: Any, fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """
        GET the rows of ``keys`` (any shape). Raises ``KeyError`` naming the keys that are not live.

        :param fields: the columns to read (default: ``key``, every field of ``ROW_FIELDS``, and
            ``sim_state`` and ``embedding`` when the memory holds them)
        :return: a dict of the fields, each shaped ``keys.shape + field shape``
        """
        keys = np.asarray(keys, dtype=np.int64)
        slots = self._slots(keys)
        if fields is None:
            fields = ("key", *ROW_FIELDS) + (("sim_state",) if self.sim_states is not None else ()) + (
                ("embedding",) if self.embeddings is not None else ())
        rows = {}
        for field in fields:
            if field == "key":
                rows["key"] = keys.copy()
            elif field not in _COLUMNS:
                raise KeyError(f"no field {field!r} in memory rows; the fields are {('key', *_COLUMNS)}.")
            else:
                column = getattr(self, _COLUMNS[field])
                if column is None:
                    raise KeyError(f"this memory keeps no {field!r} column.")
                rows[field] = column[slots]
        return rows

    def update(self, keys: Any, q_values: np.ndarray) -> None:
        """UPDATE the q column of ``keys``."""
        slots = self._slots(keys)
        q = np.asarray(q_values, dtype=np.float32).reshape(slots.shape)
        if not np.isfinite(q).all():
            bad = np.asarray(slots)[~np.isfinite(q)]
            steps = ", ".join(str(t) for t in self.timesteps[bad[:5]]) + (" ..." if len(bad) > 5 else "")
            largest = bad[np.argmax(np.abs(self.rewards[bad]))]
            raise ValueError(
                f"update refused: the q values of {len(bad)} row(s), of env step(s) {steps}, are NaN or infinite; "
                f"nothing was written. The largest reward among them is {float(self.rewards[largest]):.3g}, at env step "
                f"{int(self.timesteps[largest])} (key {int(self.keys[largest])}): a q value sums rewards (eq. 7), and "
                "rewards this large overflow float32; scale them down (e.g. VecNormalize(norm_reward=True))."
            )
        self.q_values[slots] = q

    def set_embeddings(self, keys: Any, embeddings: np.ndarray) -> None:
        """Write the embedding column of ``keys`` (L2-normalised here, so inner product is cosine)."""
        slots = self._slots(keys)
        emb = np.ascontiguousarray(embeddings, dtype=np.float32).reshape(len(slots), -1)
        if self.embeddings is None or self.embeddings.shape[1] != emb.shape[1]:
            self.embeddings = np.zeros((self.capacity, emb.shape[1]), dtype=np.float32)
            self.has_embedding[:] = False
        faiss.normalize_L2(emb)
        self.embeddings[slots] = emb
        self.has_embedding[slots] = True

    def index(self) -> None:
        """
        INDEX: rebuild the HNSW index over the embeddings of the live rows that have one.
        Rows appended later are searchable only after the next ``index()``. The new graph is built
        beside the old one, which searches serve until the new one is complete: a build that does not
        finish (Ctrl-C) leaves the last complete index in place, for the price of both graphs in
        memory during the build.
        """
        keys = self.live_keys()
        keys = keys[self.has_embedding[keys % self.capacity]]
        if len(keys) == 0 or self.embeddings is None:
            self._index = RowIndex()
            return
        hnsw = HNSWIndex(self.embeddings.shape[1], self.hnsw_m, self.ef_search, self.ef_construction)
        hnsw.add(self.embeddings[keys % self.capacity])
        self._index = RowIndex(hnsw, keys)

    def search(
        self, embeddings: np.ndarray, k: int, normalized: bool = False, entry_keys: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        SEARCH the ``k`` nearest live rows of each query embedding (cosine similarity).

        :param embeddings: ``(n, d)`` queries (normalised here, on a copy)
        :param normalized: the queries are unit-norm already (the Sim-Encoder's output): used as
            they are, without a copy (the per-step path)
        :param entry_keys: ``(n,)`` indexed rows whose embeddings lie close to the queries (e.g. the
            row whose s_t is the query's s_t+1), ``-1`` for none: the search of such a query starts
            from that row's node in the graph's bottom level instead of descending from the top,
            which saves most of the search's work. Still an approximate search, with a different
            (in practice as good) recall.
        :return: ``(keys, similarities)``, both ``(n, k)``, best first; ``-1`` / ``-inf`` where
            fewer than ``k`` live rows were found (or rows were overwritten since ``index()``).
        """
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}.")
        if normalized:
            queries = np.ascontiguousarray(embeddings, dtype=np.float32)
            if queries.ndim != 2:
                queries = queries.reshape(-1, queries.shape[-1])
        else:
            queries = np.array(embeddings, dtype=np.float32, ndmin=2, copy=True)
            faiss.normalize_L2(queries)
        index = self._index
        if not index.searchable:
            n = len(queries)
            return np.full((n, k), -1, dtype=np.int64), np.full((n, k), -np.inf, dtype=np.float32)
        if entry_keys is None:
            return index.search(queries, k, self.next_key - self.capacity)
        assert self.embeddings is not None
        embeddings_of = self.embeddings
        return index.search_from(queries, np.asarray(entry_keys, dtype=np.int64).reshape(len(queries)), k,
                                 self.next_key - self.capacity, lambda keys: embeddings_of[keys % self.capacity])
