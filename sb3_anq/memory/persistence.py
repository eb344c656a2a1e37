"""
What every row of the memory obeys, checked wherever rows come in, and the memory's persistence: a
part of ``KeyValueMemory`` (``sb3_anq.memory.storage``) in a file of its own. ``_check_rows`` is
``append``'s checks (one row per env, every value finite); ``state_dict`` gives the live rows, the
bookkeeping and the index as numpy arrays, and ``load_state_dict`` restores them only if they obey
what a trained memory obeys (``check_saved_rows``: the checks ``append`` and ``update`` apply). The
model file's layout of these arrays is ``sb3_anq.memory.codec``'s.
"""

from __future__ import annotations

import math

import numpy as np

from sb3_anq.memory.index import HNSWIndex, RowIndex, check_hnsw_settings

#: Version of the layout written by :meth:`KeyValueMemory.state_dict`.
MEMORY_FORMAT_VERSION = 1


class NonFiniteError(ValueError):
    """``append`` refused rows holding NaN or inf; ``field`` names the column, ``rows`` the rows of the batch."""

    def __init__(self, field: str, rows: list[int]):
        super().__init__(f"append refused: {field} of row(s) {rows} is NaN or infinite; nothing was written.")
        self.field, self.rows = field, rows


class MemoryState:
    """``KeyValueMemory``'s row checks, ``state_dict`` and ``load_state_dict`` (a mixin: its attributes are the memory's)."""

    # The memory's attributes these methods use (set by KeyValueMemory.__init__ and reset).
    capacity: int
    obs_shape: tuple[int, ...]
    action_dim: int
    n_envs: int
    next_key: int
    n_live: int
    keys: np.ndarray
    alive: np.ndarray
    has_embedding: np.ndarray
    embeddings: np.ndarray | None
    sim_states: np.ndarray | None
    hnsw_m: int
    ef_search: int
    ef_construction: int
    _env_episode_ids: np.ndarray
    _env_episode_steps: np.ndarray
    _next_episode_id: int
    _added_timesteps: int
    _index: RowIndex

    def _check_rows(self, obs: np.ndarray, next_obs: np.ndarray, acts: np.ndarray, rews: np.ndarray, envs: np.ndarray) -> None:
        """``append``'s checks: at most one row per env, within the capacity, every value finite."""
        n = len(obs)
        if n == 1:  # one env: the checks in Python scalars (append runs once per env step)
            if not 0 <= int(envs[0]) < self.n_envs:
                raise ValueError(f"env_indices must lie in [0, {self.n_envs}), got {int(envs[0])}.")
        else:
            if envs.min() < 0 or envs.max() >= self.n_envs:
                raise ValueError(f"env_indices must lie in [0, {self.n_envs}), got {envs.min()}..{envs.max()}.")
            if len(np.unique(envs)) != n:
                raise ValueError("append takes at most one row per env in one call (rows of one env step).")
        # A sum is finite only if every term is (NaN and inf propagate); only a sum that is not
        # (or overflowed) needs the column-by-column check, which also names the rows.
        if not math.isfinite(float(obs.sum()) + float(next_obs.sum()) + float(acts.sum()) + float(rews.sum())):
            for name, column in (("observation", obs), ("next observation", next_obs), ("action", acts), ("reward", rews)):
                if not np.isfinite(column).all():
                    bad = np.unique(np.nonzero(~np.isfinite(column.reshape(n, -1)))[0])
                    raise NonFiniteError(name, bad.tolist())
        if n > self.capacity:
            raise ValueError(f"append of {n} rows exceeds the capacity {self.capacity}.")

    def state_dict(self, serialize_index: bool = True) -> dict[str, np.ndarray]:
        """
        The live rows (oldest first), the bookkeeping and the serialised index, as numpy arrays: every
        column whole (the model file stores less: ``save_util``). ``serialize_index=False`` leaves the
        index out (``hnsw_index`` holds it).
        """
        keys = self.live_keys()
        slots = keys % self.capacity
        state: dict[str, np.ndarray] = {
            "format_version": np.array(MEMORY_FORMAT_VERSION),
            "capacity": np.array(self.capacity),
            "obs_shape": np.array(self.obs_shape, dtype=np.int64),
            "action_dim": np.array(self.action_dim),
            "n_envs": np.array(self.n_envs),
            "next_key": np.array(self.next_key),
            "keys": keys,
            **{name: getattr(self, name)[slots] for name in _ROW_STATE},
            "env_episode_ids": self._env_episode_ids,
            "env_episode_steps": self._env_episode_steps,
            "next_episode_id": np.array(self._next_episode_id),
            "added_timesteps": np.array(self._added_timesteps),
            "index_keys": self.index_keys,
            "hnsw": np.array([self.hnsw_m, self.ef_search, self.ef_construction], dtype=np.int64),
        }
        if self.embeddings is not None:
            state["embeddings"] = self.embeddings[slots]
        if self.sim_states is not None:
            state["sim_states"] = self.sim_states[slots]
        if self.hnsw_index is not None and serialize_index:
            state["faiss_index"] = self.hnsw_index.serialize()
        return state

    def load_state_dict(self, state: dict[str, np.ndarray], index: HNSWIndex | None = None) -> None:
        """
        Restore what :meth:`state_dict` wrote, with ``index`` as the index where the state holds none.
        Raises ``ValueError`` if it does not fit this memory.
        """
        version = int(state["format_version"])
        if version != MEMORY_FORMAT_VERSION:
            raise ValueError(f"memory format version {version} is not supported (this sb3-anq reads {MEMORY_FORMAT_VERSION}).")
        if tuple(int(x) for x in state["obs_shape"]) != tuple(self.obs_shape) or int(state["action_dim"]) != self.action_dim:
            raise ValueError(
                f"saved memory holds observations {tuple(state['obs_shape'])} and {int(state['action_dim'])}-d actions, "
                f"this memory expects {self.obs_shape} and {self.action_dim}."
            )
        keys = np.asarray(state["keys"], dtype=np.int64)
        if len(keys) and keys[-1] - keys[0] >= self.capacity:
            raise ValueError(
                f"saved memory spans {keys[-1] - keys[0] + 1} keys, more than this memory's capacity {self.capacity}: "
                "load it with a buffer_size at least as large as when it was saved."
            )
        check_saved_rows(state, keys)
        hnsw_m, ef_search, ef_construction = (int(x) for x in state["hnsw"])
        check_hnsw_settings(hnsw_m, ef_search, ef_construction)
        self.reset()
        slots = keys % self.capacity
        self.keys[slots] = keys
        self.alive[slots] = True
        for name in _ROW_STATE:
            getattr(self, name)[slots] = state[name]
        if "embeddings" in state:
            self.embeddings = np.zeros((self.capacity, state["embeddings"].shape[1]), dtype=np.float32)
            self.embeddings[slots[self.has_embedding[slots]]] = state["embeddings"][self.has_embedding[slots]]
        if self.sim_states is not None and "sim_states" in state:
            self.sim_states[slots] = state["sim_states"]
        self.next_key = int(state["next_key"])
        self.n_live = len(keys)
        self._load_episodes(state)
        self._added_timesteps = int(state["added_timesteps"])
        self.hnsw_m, self.ef_search, self.ef_construction = hnsw_m, ef_search, ef_construction
        if "faiss_index" in state:
            index = HNSWIndex.deserialize(state["faiss_index"], self.ef_search)
        index_keys = np.asarray(state["index_keys"], dtype=np.int64)
        # Only live rows were saved: indexed rows no longer stored and not overwritten (their key
        # not below the oldest slot's) were trimmed or forgotten since the index was built.
        self._index = RowIndex(index, index_keys, kept=self.contains(index_keys) | (index_keys < self.oldest_slot_key))

    def _load_episodes(self, state: dict[str, np.ndarray]) -> None:
        """The episode each env is in, from ``state``; with a different number of envs, every env starts a new one."""
        if int(state["n_envs"]) == self.n_envs:
            self._env_episode_ids = np.array(state["env_episode_ids"], dtype=np.int64)
            self._env_episode_steps = np.array(state["env_episode_steps"], dtype=np.int64)
            self._next_episode_id = int(state["next_episode_id"])
        else:
            start = int(state["next_episode_id"])
            self._env_episode_ids = np.arange(start, start + self.n_envs, dtype=np.int64)
            self._env_episode_steps = np.zeros(self.n_envs, dtype=np.int64)
            self._next_episode_id = start + self.n_envs


def check_saved_keys(state: dict[str, np.ndarray], keys: np.ndarray) -> None:
    """The key part of ``check_saved_rows`` (what a decoder needs before it looks rows up by key)."""
    next_key, n_envs = int(state["next_key"]), int(state["n_envs"])
    if n_envs < 1:
        raise ValueError(f"saved memory is inconsistent: it has {n_envs} envs.")
    for name, column in (("keys", keys), ("index_keys", np.asarray(state["index_keys"], dtype=np.int64))):
        bad = np.flatnonzero((column < 0) | (column >= next_key))
        if len(bad):
            raise ValueError(f"saved memory is inconsistent: its {name} hold {column[bad[:5]].tolist()}, outside "
                             f"[0, next_key={next_key}).")
        if (np.diff(column) <= 0).any():
            at = int(np.flatnonzero(np.diff(column) <= 0)[0])
            raise ValueError(f"saved memory is inconsistent: its {name} are not ascending and unique "
                             f"({int(column[at])} then {int(column[at + 1])}).")


def check_saved_rows(state: dict[str, np.ndarray], keys: np.ndarray) -> None:
    """
    That the saved rows obey what ``append``, ``update`` and ``set_embeddings`` make every row obey:
    keys and index keys ascending, none repeated, none negative or from ``next_key`` on; every stored
    float finite (the simulator states, NaN where the env had none, aside); each row's env one of the
    saved ``n_envs``. A ``ValueError`` names the column and the first rows at fault.
    """
    check_saved_keys(state, keys)
    n_envs = int(state["n_envs"])
    columns = [("observations", state["observations"]), ("next_observations", state["next_observations"]),
               ("actions", state["actions"]), ("rewards", state["rewards"]), ("q_values", state["q_values"])]
    if "embeddings" in state:
        columns.append(("embeddings", np.where(np.asarray(state["has_embedding"], dtype=bool).reshape(-1, 1), state["embeddings"], 0)))
    for name, column in columns:
        if not np.isfinite(column).all():  # not empty, then: the rows can be told apart
            bad = np.flatnonzero(~np.isfinite(np.asarray(column).reshape(len(keys), -1)).all(axis=1))
            raise ValueError(f"saved memory is inconsistent: its {name} of key(s) {keys[bad[:5]].tolist()} "
                             f"{'...' if len(bad) > 5 else ''}are NaN or infinite, which append and update refuse.")
    envs = np.asarray(state["env_indices"], dtype=np.int64)
    bad = np.flatnonzero((envs < 0) | (envs >= n_envs))
    if len(bad):
        raise ValueError(f"saved memory is inconsistent: its env_indices of key(s) {keys[bad[:5]].tolist()} are "
                         f"{envs[bad[:5]].tolist()}, outside [0, n_envs={n_envs}).")


#: The row columns of ``state_dict`` besides the keys, the embeddings and the simulator states.
_ROW_STATE = ("observations", "next_observations", "actions", "rewards", "terminated", "truncated", "q_values",
              "episode_ids", "episode_steps", "env_indices", "timesteps", "has_embedding")
