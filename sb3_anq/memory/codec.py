"""
The memory's arrays in the model file's layout (file format 2, docs/file-format.md): ``encode_memory``
turns a memory's ``state_dict`` into named arrays, each value once (the float columns as byte planes,
the keys as differences, s_t+1 where it is not the next row's s_t, the simulator states XOR the
observation, the embeddings left to the Sim-Encoder where it gives them again, the HNSW graph in the
streams of ``graph_codec``); ``check_arrays`` checks that such arrays fit together and
``decode_memory`` gives the ``state_dict`` and the index again. The zip around them, its bounds and
checksums are ``sb3_anq.common.save_util``'s.
"""

from __future__ import annotations

import concurrent.futures
import warnings
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import faiss
import numpy as np

from sb3_anq.memory.episodes import EpisodeChains
from sb3_anq.memory.graph_codec import decode_neighbors, encode_graph
from sb3_anq.memory.index import HNSWIndex, check_graph, check_hnsw_settings
from sb3_anq.memory.persistence import MEMORY_FORMAT_VERSION, check_saved_keys
from sb3_anq.memory.planes import STORED_SUFFIX, float_column, float_planes
from sb3_anq.memory.storage import KeyValueMemory

#: The Sim-Encoder as the memory sees it: observations in, embeddings out.
Embed = Callable[[np.ndarray], np.ndarray]

#: ``format_version`` of the memory's arrays (``encode_memory``), the first array of ``anq_memory.npz``.
MEMORY_LAYOUT_VERSION = 2
#: Rows the save re-embeds to check that the Sim-Encoder gives the stored embeddings again (spread
#: over the memory; more than ``NUMPY_MAX_BATCH``, so through the same torch path as the load's).
EMBEDDING_CHECK_ROWS = 8192
# Each value once: what can be derived again at load bit for bit is left out.
_ROW_COLUMNS = ("terminated", "truncated", "episode_ids", "episode_steps", "env_indices", "has_embedding")
#: float32 columns, stored as byte planes (``float_planes``).
_FLOAT_COLUMNS = ("observations", "actions", "rewards", "q_values")
_OTHERS = ("capacity", "obs_shape", "action_dim", "n_envs", "next_key", "next_episode_id", "added_timesteps", "hnsw",
           "env_episode_ids", "env_episode_steps")
#: int64 columns that mostly count up by one: stored as the differences of consecutive values, which deflate to little.
_COUNTING_COLUMNS = ("keys", "index_keys", "timesteps")


def encode_memory(memory: KeyValueMemory, embed: Embed | None = None) -> Iterator[tuple[str, np.ndarray]]:
    """
    The memory's arrays in file format 2 (docs/file-format.md), from its ``state_dict``, each
    yielded as soon as it is computed (``memory_to_bytes`` deflates it while the next is computed):

    - the float columns as byte planes (``float_planes``); keys and timesteps as differences;
    - s_t+1 only where it is not s_t of the next row of its episode (``next_observation_derived``);
    - the simulator states XOR the observation columns they repeat;
    - the embeddings, or, where ``embed`` (the Sim-Encoder) gives them again on a sample of
      ``EMBEDDING_CHECK_ROWS`` rows, only their CRC-32 (checked when they are computed at load);
    - the HNSW graph (``encode_neighbors``), over the embeddings and the vectors of the rows no longer
      stored (``index_vectors``).
    """
    state = memory.state_dict(serialize_index=False)
    index = memory.hnsw_index
    graph = None if index is None else _in_thread(encode_graph, index)  # the longest part: beside the others
    yield "format_version", np.array(MEMORY_LAYOUT_VERSION)
    for name in _FLOAT_COLUMNS:
        yield from float_planes(name, state[name])
    yield from ((f"{name}_steps", np.diff(state[name], prepend=0)) for name in _COUNTING_COLUMNS)
    yield from ((name, state[name]) for name in (*_OTHERS, *_ROW_COLUMNS))
    observations = state["observations"]
    derived = EpisodeChains(state["episode_ids"], state["episode_steps"]).next_state_rows(observations, state["next_observations"]) >= 0
    yield "next_observation_derived", derived
    yield from float_planes("next_observations", state["next_observations"][~derived])
    if "sim_states" in state:  # mostly the observation again (MuJoCo's qpos, qvel)
        columns = _repeated_columns(state["sim_states"], _flat(observations))
        yield "sim_state_observation_column", columns
        yield "sim_states_xor_observation", _xor_columns(state["sim_states"], _flat(observations), columns)
    digest = None
    if "embeddings" in state:
        embeddings = _rows(state["embeddings"], np.flatnonzero(state["has_embedding"]))
        yield "embedding_dim", np.array(embeddings.shape[1])
        # No embedded row (the ring turned over since the last phase, or every row forgotten): nothing
        # for the Sim-Encoder to give again, the empty planes are stored.
        if embed is not None and len(embeddings) and _reproduces(embed, observations[state["has_embedding"]], embeddings):
            digest = _in_thread(_checksum, embeddings)  # beside the graph's encoding
        else:
            yield from float_planes("embeddings", embeddings)
    if index is not None:
        vectors = index.vectors()
        # The vector of an indexed row still stored is its embedding (checked): only the others are kept.
        live = np.flatnonzero(memory.contains(state["index_keys"]))
        rows = np.searchsorted(state["keys"], state["index_keys"][live])
        from_row = np.zeros(len(vectors), dtype=bool)
        from_row[live] = state["has_embedding"][rows]
        stored, indexed = _rows(state["embeddings"], rows).view(np.uint32), _rows(vectors, live).view(np.uint32)
        if not np.array_equal(stored, indexed):
            from_row[live] &= (stored == indexed).all(axis=1)
        yield "index_vector_from_row", from_row
        yield from float_planes("index_vectors", vectors[~from_row])
        yield from graph.result().items()
    if digest is not None:
        yield "embeddings_crc32", np.array(digest.result())


#: The shape of each array of ``encode_memory``: numbers, or names of sizes the arrays define (``_sizes``).
_SHAPES: dict[str, tuple[int | str, ...]] = {
    **{name: () for name in ("format_version", "capacity", "action_dim", "n_envs", "next_key", "next_episode_id",
                             "added_timesteps", "embedding_dim", "embeddings_crc32")},
    "obs_shape": ("obs_dims",), "hnsw": (3,), "env_episode_ids": ("n_envs",), "env_episode_steps": ("n_envs",),
    **{name: ("rows",) for name in (*_ROW_COLUMNS, "keys_steps", "timesteps_steps", "next_observation_derived")},
    **{name: ("index_rows",) for name in ("index_keys_steps", "index_vector_from_row", "index_levels", "index_list_lengths")},
    "index_entry": (2,), "index_build": (2,), "index_neighbor_ids": (4, 1, "ids"), "index_neighbor_kinds": ("kinds",),
    "index_neighbor_ranks": ("ranks",), "sim_states_xor_observation": ("rows", "sims"), "sim_state_observation_column": ("sims",),
    **{f"{name}{part}": (width, columns, rows) for name, columns, rows in (
        ("observations", "obs", "rows"), ("actions", "action_dim", "rows"), ("rewards", 1, "rows"), ("q_values", 1, "rows"),
        ("next_observations", "obs", "unlinked"), ("embeddings", "embedding_dim", "embedded"),
        ("index_vectors", "embedding_dim", "unindexed")) for part, width in (("_high_bytes", 1), (STORED_SUFFIX, 3))},
}
_BOOLEAN = ("terminated", "truncated", "has_embedding", "next_observation_derived", "index_vector_from_row")


def check_arrays(arrays: dict[str, np.ndarray]) -> None:
    """
    That ``encode_memory``'s arrays fit together, before they are decoded: each of its kind (byte
    planes bytes, flags booleans, the rest integers) and shape (``_SHAPES``: the rows of every column
    alike, the planes as wide as the observation, action and embedding). A ``ValueError`` names the
    first that does not. Values are not checked beyond that: a file edited with care loads.
    """
    for name, array in arrays.items():
        if name not in _SHAPES:
            raise ValueError(f"it holds an array {name!r} that memory layout {MEMORY_LAYOUT_VERSION} does not have")
        kind = "b" if name in _BOOLEAN else "u" if name.endswith(("_bytes", "neighbor_kinds", "neighbor_ids")) else "iu"
        if array.dtype.kind not in kind or (kind == "u" and array.dtype != np.uint8):
            raise ValueError(f"its array {name} is of type {array.dtype}")
    sizes: dict[str, int] = {}
    for name in ("action_dim", "n_envs", "embedding_dim"):
        if name in arrays and arrays[name].shape == ():
            sizes[name] = int(arrays[name])
    if "obs_shape" in arrays and arrays["obs_shape"].ndim == 1:
        sizes["obs"] = int(np.prod(arrays["obs_shape"], dtype=np.int64))
    for name, size, flags in (("unlinked", "rows", "next_observation_derived"), ("embedded", "rows", "has_embedding"),
                              ("unindexed", "index_rows", "index_vector_from_row")):
        if flags in arrays and arrays[flags].ndim == 1:
            selected = int(arrays[flags].sum())
            sizes[name] = len(arrays[flags]) - selected if name != "embedded" else selected
    for name, array in arrays.items():
        wanted = _SHAPES[name]
        bound = tuple(sizes.setdefault(d, array.shape[i]) if isinstance(d, str) and i < array.ndim else d
                      for i, d in enumerate(wanted))
        if array.shape != bound:
            raise ValueError(f"its array {name} has shape {array.shape}, where the others make it {bound}")
    if "rows" in sizes and "capacity" in arrays and sizes["rows"] > int(arrays["capacity"]):
        raise ValueError(f"it holds {sizes['rows']} rows, more than its capacity {int(arrays['capacity'])}")


def decode_memory(arrays: dict[str, np.ndarray], embed: Embed | None = None) -> tuple[dict[str, np.ndarray], HNSWIndex | None]:
    """The memory's ``state_dict`` and its index again, from ``encode_memory``'s arrays (``check_arrays``)."""
    check_arrays(arrays)
    check_hnsw_settings(*(int(x) for x in arrays["hnsw"]))  # before any of them reaches FAISS
    state = {name: arrays[name] for name in (*_OTHERS, *_ROW_COLUMNS)}
    state["format_version"] = np.array(MEMORY_FORMAT_VERSION)
    state.update({name: np.cumsum(arrays[f"{name}_steps"], dtype=np.int64) for name in _COUNTING_COLUMNS})
    obs_shape = tuple(int(x) for x in arrays["obs_shape"])
    state["observations"] = observations = float_column(arrays, "observations", obs_shape)
    state["actions"] = float_column(arrays, "actions", (int(arrays["action_dim"]),))
    state["rewards"], state["q_values"] = float_column(arrays, "rewards", ()), float_column(arrays, "q_values", ())
    derived = np.asarray(arrays["next_observation_derived"], dtype=bool)
    successors = EpisodeChains(arrays["episode_ids"], arrays["episode_steps"]).successors
    if len(derived) != len(observations) or (successors[derived] < 0).any():
        raise ValueError("saved memory is inconsistent: an s_t+1 is left to a next row of its episode that it does not hold.")
    state["next_observations"] = next_observations = np.empty_like(observations)
    next_observations[~derived] = float_column(arrays, "next_observations", obs_shape)
    next_observations[derived] = observations[successors[derived]]
    if "sim_states_xor_observation" in arrays:
        bits = np.asarray(arrays["sim_states_xor_observation"], dtype=np.uint32)
        state["sim_states"] = _xor_columns(bits.view(np.float32), _flat(observations), arrays["sim_state_observation_column"]).view(np.float32)
    has_embedding = np.asarray(arrays["has_embedding"], dtype=bool)
    digest = None
    if "embedding_dim" in arrays:
        dim = int(arrays["embedding_dim"])
        if "embeddings_high_bytes" in arrays:
            embeddings = float_column(arrays, "embeddings", (dim,))
        elif embed is None:
            raise ValueError("the saved memory's embeddings are left to the Sim-Encoder: load it with ANQ.load.")
        else:
            embeddings = _unit_norm(embed(observations[has_embedding]))
            digest = _in_thread(_checksum, embeddings)  # beside the graph's decoding
        state["embeddings"] = np.zeros((len(observations), dim), dtype=np.float32)
        state["embeddings"][has_embedding] = embeddings
    check_saved_keys(state, state["keys"])  # the index's vectors are looked up by key
    index = _decode_index(arrays, state) if "index_neighbor_kinds" in arrays else None
    if digest is not None and digest.result() != int(arrays["embeddings_crc32"]):
        warnings.warn(
            "the embeddings the Sim-Encoder computes here differ from those saved, in some bits (float "
            "rounding of another CPU, thread count or torch version): the memory holds those computed "
            "here, so the policy may differ from the saved one in rare choices, and resumed training is "
            "not bit-exact. The rest of the memory is as saved. To move a model between devices exactly, "
            "save it with ANQ.save(path, store_embeddings=True).",
            stacklevel=5,  # past memory_from_bytes, load_memory and ANQ.load: the user's call
        )
    return state, index


def _decode_index(arrays: dict[str, np.ndarray], state: dict[str, np.ndarray]) -> HNSWIndex:
    """The HNSW index of ``encode_memory``'s arrays, over the embeddings of ``state`` (decoded) and the stored vectors."""
    index_keys = state["index_keys"]
    from_row = np.asarray(arrays["index_vector_from_row"], dtype=bool)
    if len(from_row) != len(index_keys) or (from_row.any() and "embeddings" not in state):
        raise ValueError(f"saved memory is inconsistent: {len(index_keys)} index keys, {len(from_row)} index rows.")
    dim = int(arrays["embedding_dim"]) if "embedding_dim" in arrays else arrays["index_vectors_high_bytes"].shape[1]
    vectors = np.empty((len(index_keys), dim), dtype=np.float32)
    vectors[~from_row] = float_column(arrays, "index_vectors", (dim,))
    rows = np.searchsorted(state["keys"], index_keys[from_row])
    if len(rows) and (rows.max() >= len(state["keys"]) or (state["keys"][rows] != index_keys[from_row]).any()):
        raise ValueError("saved memory is inconsistent: an index vector is left to a row it does not hold")
    vectors[from_row] = state["embeddings"][rows]
    if not np.isfinite(vectors).all():
        bad = np.flatnonzero(~np.isfinite(vectors).all(axis=1))
        raise ValueError(f"saved memory is inconsistent: its index vectors of key(s) {index_keys[bad[:5]].tolist()} are NaN or infinite")
    offsets = np.concatenate([[0], np.cumsum(arrays["index_list_lengths"], dtype=np.int64)]).astype(np.uint64)
    graph = {"levels": np.asarray(arrays["index_levels"], dtype=np.int32), "offsets": offsets,
             "entry": arrays["index_entry"], "build": arrays["index_build"]}
    if int(graph["build"][0]) != int(arrays["hnsw"][0]):
        raise ValueError(f"its graph was built with M={int(graph['build'][0])}, the memory's hnsw_m is {int(arrays['hnsw'][0])}")
    check_graph(graph, len(vectors))  # the lists' lengths before they are decoded: FAISS trusts them all
    streams = {name: arrays[f"index_neighbor_{name}"] for name in ("kinds", "ids", "ranks")}
    graph["neighbors"] = decode_neighbors(streams, offsets)
    return HNSWIndex.from_graph(vectors, graph, int(arrays["hnsw"][1]))


def _rows(array: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``array[positions]``: a view, not a copy, where the positions are consecutive (no row forgotten)."""
    if len(positions) and positions[-1] - positions[0] + 1 == len(positions):
        return array[positions[0] : positions[-1] + 1]
    return array[positions]


def _in_thread(function: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
    """``function(*args)`` in a thread of its own: hashlib and zlib let it run beside numpy's work."""
    pool = concurrent.futures.ThreadPoolExecutor(1)
    future = pool.submit(function, *args)
    pool.shutdown(wait=False)
    return future


def _reproduces(embed: Embed, observations: np.ndarray, embeddings: np.ndarray) -> bool:
    """Whether ``embed`` gives ``embeddings`` again bit for bit on ``EMBEDDING_CHECK_ROWS`` rows spread over them."""
    sample = np.unique(np.linspace(0, len(observations) - 1, min(len(observations), EMBEDDING_CHECK_ROWS)).astype(np.int64))
    return np.array_equal(_unit_norm(embed(observations[sample])).view(np.uint32), embeddings[sample].view(np.uint32))


def _unit_norm(embeddings: np.ndarray) -> np.ndarray:
    """L2-normalised as ``set_embeddings`` stores them (FAISS's normalisation, the same rounding)."""
    embeddings = np.ascontiguousarray(embeddings, dtype=np.float32)
    faiss.normalize_L2(embeddings)
    return embeddings


def _flat(observations: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(observations, dtype=np.float32).reshape(len(observations), int(np.prod(observations.shape[1:])))


def _repeated_columns(sim_states: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """For each simulator-state column, the observation column it equals in most rows (of the first 1,000), or -1."""
    sims, obs = sim_states[:1000], observations[:1000]
    if len(sims) == 0:
        return np.full(sim_states.shape[1], -1, dtype=np.int64)
    equal = (sims[:, :, None] == obs[:, None, :]).mean(axis=0)
    best = equal.argmax(axis=1)
    return np.where(equal[np.arange(len(best)), best] > 0.5, best, -1)


def _xor_columns(sim_states: np.ndarray, observations: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """
    The bits of ``sim_states``, XOR those of observation column ``columns[j]`` where that is >= 0: zeros
    where the state repeats the observation, which deflate stores in next to nothing. Its own inverse.
    """
    bits = np.array(sim_states, dtype=np.float32).view(np.uint32)
    mapped = np.flatnonzero(columns >= 0)
    bits[:, mapped] ^= observations.view(np.uint32)[:, columns[mapped]]
    return bits


def _checksum(array: np.ndarray) -> int:
    """CRC-32 of the array's bytes: it says whether the embeddings computed at load are the saved ones
    (a check of float rounding: the SHA-256 of the whole memory is the check against damage), 8x faster
    than a SHA-256 over 128 MB."""
    return zlib.crc32(np.ascontiguousarray(array).data)
